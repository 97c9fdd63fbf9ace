//! `ckm fit-rois --model spline` end to end: ROI pairs drawn (Poisson) from the demo profile's own joint
//! model at known parameters, fitted by the binary; the CLI must read the pair format, place the windows
//! by `--corners`, and return unbiased fits whose spread matches the reported CRLB.

mod common;

use std::path::Path;
use std::process::Output;

use ckm::localize::fit::spline_mle::{JointFitter, MleOptions};
use ndarray::Array2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Poisson};

use common::{ckm, demo_dir as demo};

const SIDE: usize = 31;
const OFFSET_ADU: f64 = 100.0;
const E_PER_ADU: f64 = 0.5;

/// Writes `rois.tif` + `corners.csv` for `n` pairs at each depth; returns the truths `[x, y, z]`.
fn write_pairs(dir: &Path, depths: &[f64], n: usize, seed: u64) -> Vec<[f64; 3]> {
    let profile = ckm::profile::Profile::load(&demo()).unwrap();
    let opts = MleOptions {
        window_px: SIDE,
        ..MleOptions::default()
    };
    let fitter = JointFitter::for_profile(&profile, &opts, None).unwrap();
    let mut s = fitter.scratch();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let jitter = rand_distr::Uniform::new(-0.5, 0.5);
    let (mut pages, mut truth) = (Vec::new(), Vec::new());
    let mut csv = String::from("col_1,row_1,col_2,row_2,x_px,y_px,z_nm\n");
    let mut mu = [Vec::new(), Vec::new()];
    for &z in depths {
        for _ in 0..n {
            let (x, y) = (
                60.0 + jitter.sample(&mut rng),
                64.0 + jitter.sample(&mut rng),
            );
            let corner = [0, 1].map(|c| fitter.window_corner(c, x, y, z, 128, 128).unwrap());
            // 4,000 photons in the PSF windows, 3 e⁻/px background.
            let p = [x, y, z, 4000.0, 3.0, 3.0];
            fitter.expected(&p, corner, SIDE, &mut mu, &mut s);
            for m in &mu {
                pages.push(Array2::from_shape_fn((SIDE, SIDE), |(r, q)| {
                    let e: f64 = Poisson::new(m[r * SIDE + q].max(1e-9))
                        .unwrap()
                        .sample(&mut rng);
                    (e / E_PER_ADU + OFFSET_ADU).round() as u16
                }));
            }
            // Start as the Gaussian pipeline would: 0.3 px and 150 nm off.
            csv.push_str(&format!(
                "{},{},{},{},{},{},{}\n",
                corner[0].0,
                corner[0].1,
                corner[1].0,
                corner[1].1,
                x + 0.3,
                y - 0.3,
                z + 150.0
            ));
            truth.push([x, y, z]);
        }
    }
    ckm::io::tiff::write_stack_u16(&dir.join("rois.tif"), &pages).unwrap();
    std::fs::write(dir.join("corners.csv"), csv).unwrap();
    truth
}

fn run(dir: &Path, extra: &[&str]) -> Output {
    let tif = dir.join("rois.tif");
    let cor = dir.join("corners.csv");
    let out = dir.join("fits.csv");
    let cal = demo();
    let mut args = vec![
        "fit-rois",
        tif.to_str().unwrap(),
        "--offset-adu",
        "100",
        "--sensitivity-e-per-adu",
        "0.5",
        "--model",
        "spline",
        "--calibration",
        cal.to_str().unwrap(),
        "--corners",
        cor.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    ckm(&args)
}

#[test]
fn spline_fit_rois_is_unbiased_and_reports_its_spread() {
    let dir = tempfile::tempdir().unwrap();
    let depths = [-3000.0, 0.0, 3000.0];
    let n = 120;
    let truth = write_pairs(dir.path(), &depths, n, 7);
    let o = run(dir.path(), &["--threads", "2"]);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("joint fits/s"), "{err}");
    let text = std::fs::read_to_string(dir.path().join("fits.csv")).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "x_px,y_px,z_nm,photons,background_1,background_2,crlb_x_px,crlb_y_px,crlb_z_nm,\
         log_likelihood,gof_z,status,iterations,shape_z"
    );
    let rows: Vec<Vec<f64>> = lines
        .map(|l| l.split(',').map(|v| v.parse().unwrap()).collect())
        .collect();
    assert_eq!(rows.len(), truth.len());
    // The PSF-scale score of the converged fits is ≈ N(0, 1): the data come from the calibrated optics.
    let sz: Vec<f64> = rows
        .iter()
        .filter(|r| r[11] == 0.0)
        .map(|r| r[13])
        .collect();
    let m = sz.len() as f64;
    let mean = sz.iter().sum::<f64>() / m;
    let sd = (sz.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (m - 1.0)).sqrt();
    eprintln!("shape_z over {m} fits: mean {mean:+.2}, sd {sd:.2}");
    assert!(
        mean.abs() < 0.5 && (0.7..1.4).contains(&sd),
        "shape_z mean {mean:.2}, sd {sd:.2}"
    );
    for (d, &z) in depths.iter().enumerate() {
        let sl = &rows[d * n..(d + 1) * n];
        let tr = &truth[d * n..(d + 1) * n];
        let ok = sl.iter().filter(|r| r[11] == 0.0).count();
        assert!(ok * 100 >= 95 * n, "z {z}: {ok}/{n} converged");
        for (k, name) in [(0usize, "x"), (1, "y"), (2, "z")] {
            let e: Vec<f64> = sl
                .iter()
                .zip(tr)
                .filter(|(r, _)| r[11] == 0.0)
                .map(|(r, t)| r[k] - t[k])
                .collect();
            let u: Vec<f64> = sl
                .iter()
                .filter(|r| r[11] == 0.0)
                .map(|r| r[6 + k])
                .collect();
            let m = e.len() as f64;
            let mean = e.iter().sum::<f64>() / m;
            let sd = (e.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (m - 1.0)).sqrt();
            let ubar = u.iter().sum::<f64>() / m;
            let ratio = sd / ubar;
            assert!(
                (0.8..1.25).contains(&ratio),
                "z {z} {name}: std {sd:.4} vs mean CRLB {ubar:.4} (ratio {ratio:.2})"
            );
            assert!(
                mean.abs() < 4.0 * sd / m.sqrt() + 0.05 * sd,
                "z {z} {name}: bias {mean:.4} (std {sd:.4})"
            );
        }
        // Photons: the data hold 4,000 in the PSF windows.
        let nbar = sl.iter().map(|r| r[3]).sum::<f64>() / n as f64;
        assert!(
            (nbar / 4000.0 - 1.0).abs() < 0.03,
            "z {z}: photons {nbar:.0}"
        );
    }
}

#[test]
fn spline_fit_rois_rejects_bad_inputs() {
    let dir = tempfile::tempdir().unwrap();
    write_pairs(dir.path(), &[0.0], 3, 1);
    // Missing --corners.
    let o = ckm(&[
        "fit-rois",
        dir.path().join("rois.tif").to_str().unwrap(),
        "--offset-adu",
        "100",
        "--sensitivity-e-per-adu",
        "0.5",
        "--model",
        "spline",
        "--calibration",
        demo().to_str().unwrap(),
        "--out",
        dir.path().join("f.csv").to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("--corners"));
    // A corners file with the wrong header, then with too few rows.
    let cor = dir.path().join("corners.csv");
    let good = std::fs::read_to_string(&cor).unwrap();
    std::fs::write(&cor, good.replacen("col_1", "c1", 1)).unwrap();
    let o = run(dir.path(), &[]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("header must be exactly"));
    let two: String = good.lines().take(3).map(|l| format!("{l}\n")).collect();
    std::fs::write(&cor, two).unwrap();
    let o = run(dir.path(), &[]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("more ROI pairs than rows"), "{e}");
    // An odd number of pages.
    std::fs::write(&cor, &good).unwrap();
    let pages = ckm::io::tiff::read_stack(&dir.path().join("rois.tif")).unwrap();
    let u16s: Vec<Array2<u16>> = pages[..5].iter().map(|p| p.mapv(|v| v as u16)).collect();
    ckm::io::tiff::write_stack_u16(&dir.path().join("rois.tif"), &u16s).unwrap();
    let o = run(dir.path(), &[]);
    assert!(!o.status.success());
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(e.contains("pairs"), "{e}");
}
