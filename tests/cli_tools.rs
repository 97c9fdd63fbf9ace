//! End-to-end runs of the `ckm` binary's tools on small generated inputs: `fit-rois`, `precision`,
//! `calibration plots`, and their error paths.

mod common;

use std::path::Path;
use std::process::Output;

use ndarray::Array2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson};

use common::ckm;

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn p(path: &Path) -> &str {
    path.to_str().expect("utf-8 path")
}

/// Square ROIs of a point-sampled symmetric Gaussian (σ = 1.3 px, 5000 e⁻, 10 e⁻/px) with Poisson noise,
/// in ADU (offset 100, 0.5 e⁻/ADU); returns the pages and the true centres (px, first pixel centre 0.5).
fn gaussian_rois(n: usize, side: usize, seed: u64) -> (Vec<Array2<u16>>, Vec<(f64, f64)>) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let jitter = rand_distr::Uniform::new(-1.0, 1.0);
    let (sigma, photons, bg) = (1.3f64, 5000.0f64, 10.0f64);
    let amp = photons / (2.0 * std::f64::consts::PI * sigma * sigma);
    let mut pages = Vec::new();
    let mut truth = Vec::new();
    for _ in 0..n {
        let c = side as f64 / 2.0;
        let (x0, y0) = (c + jitter.sample(&mut rng), c + jitter.sample(&mut rng));
        let page = Array2::from_shape_fn((side, side), |(r, col)| {
            let (dx, dy) = (col as f64 + 0.5 - x0, r as f64 + 0.5 - y0);
            let mu = amp * (-(dx * dx + dy * dy) / (2.0 * sigma * sigma)).exp() + bg;
            let e: f64 = Poisson::new(mu).expect("mu > 0").sample(&mut rng);
            (e / 0.5 + 100.0).round() as u16
        });
        pages.push(page);
        truth.push((x0, y0));
    }
    (pages, truth)
}

#[test]
fn fit_rois_recovers_positions_and_writes_the_header() {
    let dir = tempfile::tempdir().unwrap();
    let tif = dir.path().join("rois.tif");
    let out = dir.path().join("fits.csv");
    let (pages, truth) = gaussian_rois(300, 11, 42);
    ckm::io::tiff::write_stack_u16(&tif, &pages).unwrap();
    for (model, objective) in [("gauss-symmetric", "mle"), ("gauss-elliptical", "ls")] {
        let o = ckm(&[
            "fit-rois",
            p(&tif),
            "--offset-adu",
            "100",
            "--sensitivity-e-per-adu",
            "0.5",
            "--model",
            model,
            "--objective",
            objective,
            "--threads",
            "2",
            "--out",
            p(&out),
        ]);
        assert!(o.status.success(), "{model}: {}", stderr(&o));
        assert!(stderr(&o).contains("fits/s"), "{}", stderr(&o));
        let text = std::fs::read_to_string(&out).unwrap();
        let mut lines = text.lines();
        assert_eq!(
            lines.next(),
            Some("x_px,y_px,sigma_x_px,sigma_y_px,photons,background,status,iterations")
        );
        let rows: Vec<Vec<f64>> = lines
            .map(|l| l.split(',').map(|v| v.parse::<f64>().unwrap()).collect())
            .collect();
        assert_eq!(rows.len(), truth.len());
        let (mut ex, mut ey, mut sum_err) = (0.0, 0.0, 0.0);
        let mut photons = 0.0;
        let mut converged = 0;
        for (r, t) in rows.iter().zip(&truth) {
            assert_eq!(r.len(), 8);
            ex += r[0] - t.0;
            ey += r[1] - t.1;
            sum_err += ((r[0] - t.0).powi(2) + (r[1] - t.1).powi(2)).sqrt();
            photons += r[4];
            if r[6] == 0.0 {
                converged += 1;
            }
        }
        let n = rows.len() as f64;
        let mean_err = sum_err / n;
        // CRLB ≈ σ/√N·(1 + background term) ≈ 1.3/√5000 ≈ 0.02 px per axis: mean |error| ~ 0.03 px.
        eprintln!(
            "{model}/{objective}: mean |error| {mean_err:.4} px, bias ({:.4}, {:.4}) px, mean photons {:.0}",
            ex / n,
            ey / n,
            photons / n
        );
        assert!(mean_err < 0.05, "{model}: mean error {mean_err} px");
        assert!((ex / n).abs() < 0.01 && (ey / n).abs() < 0.01, "bias");
        assert!(converged as f64 > 0.98 * n, "{converged} converged");
        // Integrated Gaussian ≈ the simulated 5000 e⁻ (within 3 %).
        assert!(
            ((photons / n) / 5000.0 - 1.0).abs() < 0.03,
            "photons {}",
            photons / n
        );
    }
}

#[test]
fn fit_rois_rejects_bad_inputs() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("fits.csv");
    // Missing file.
    let missing = dir.path().join("nope.tif");
    let o = ckm(&[
        "fit-rois",
        p(&missing),
        "--offset-adu",
        "100",
        "--sensitivity-e-per-adu",
        "0.5",
        "--out",
        p(&out),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("nope.tif"), "{}", stderr(&o));
    // Non-square pages.
    let rect = dir.path().join("rect.tif");
    ckm::io::tiff::write_stack_u16(&rect, &[Array2::<u16>::from_elem((9, 11), 100)]).unwrap();
    let o = ckm(&[
        "fit-rois",
        p(&rect),
        "--offset-adu",
        "100",
        "--sensitivity-e-per-adu",
        "0.5",
        "--out",
        p(&out),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("square"), "{}", stderr(&o));
    // Mixed page sizes.
    let mixed = dir.path().join("mixed.tif");
    {
        let (mut pages, _) = gaussian_rois(2, 9, 1);
        let (more, _) = gaussian_rois(1, 11, 2);
        pages.extend(more);
        // CKM's writers refuse mixed sizes, so write the pages with the tiff crate directly.
        let file = std::fs::File::create(&mixed).unwrap();
        let mut enc = tiff::encoder::TiffEncoder::new(file).unwrap();
        for pg in &pages {
            let data: Vec<u16> = pg.iter().copied().collect();
            enc.write_image::<tiff::encoder::colortype::Gray16>(
                pg.ncols() as u32,
                pg.nrows() as u32,
                &data,
            )
            .unwrap();
        }
    }
    let o = ckm(&[
        "fit-rois",
        p(&mixed),
        "--offset-adu",
        "100",
        "--sensitivity-e-per-adu",
        "0.5",
        "--out",
        p(&out),
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("9×9"), "{}", stderr(&o));
    assert!(!out.exists(), "no output on error");
    // NaN and non-positive options.
    let (pages, _) = gaussian_rois(2, 9, 3);
    let good = dir.path().join("good.tif");
    ckm::io::tiff::write_stack_u16(&good, &pages).unwrap();
    for (flag, value, msg) in [
        ("--offset-adu", "NaN", "finite"),
        ("--sensitivity-e-per-adu", "nan", "finite"),
        ("--sensitivity-e-per-adu", "0", "> 0"),
        ("--theta-deg", "inf", "finite"),
    ] {
        let mut args = vec![
            "fit-rois",
            p(&good),
            "--offset-adu",
            "100",
            "--sensitivity-e-per-adu",
            "0.5",
            "--out",
            p(&out),
        ];
        let i = args.iter().position(|a| *a == flag).map(|i| i + 1);
        match i {
            Some(i) => args[i] = value,
            None => args.extend([flag, value]),
        }
        let o = ckm(&args);
        assert!(!o.status.success(), "{flag} {value}");
        assert!(stderr(&o).contains(msg), "{flag} {value}: {}", stderr(&o));
    }
    assert!(!out.exists());
}

/// Two acquisitions of the same 400 beads over z ∈ [−2000, 2000) nm, each with independent Gaussian errors
/// σ = (10, 15, 40) nm per axis, 4 frames.
fn repeat_tables(seed: u64) -> (ckm::io::table::LocTable, ckm::io::table::LocTable) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let pos = rand_distr::Uniform::new(0.0, 50_000.0);
    let zpos = rand_distr::Uniform::new(-2000.0, 2000.0);
    let sig = [10.0, 15.0, 40.0];
    let noise: Vec<Normal<f64>> = sig.iter().map(|&s| Normal::new(0.0, s).unwrap()).collect();
    let (mut a, mut b) = (Vec::new(), Vec::new());
    for frame in 0..4u32 {
        for _ in 0..400 {
            let t = [
                pos.sample(&mut rng),
                pos.sample(&mut rng),
                zpos.sample(&mut rng),
            ];
            for out in [&mut a, &mut b] {
                let e: Vec<f64> = noise.iter().map(|n| n.sample(&mut rng)).collect();
                out.push(ckm::io::table::Localization::new(
                    frame,
                    t[0] + e[0],
                    t[1] + e[1],
                    t[2] + e[2],
                ));
            }
        }
    }
    (
        ckm::io::table::LocTable::new(a),
        ckm::io::table::LocTable::new(b),
    )
}

fn check_precision(json: &str) {
    let v: serde_json::Value = serde_json::from_str(json).expect("JSON report");
    let bins = v["bins"].as_array().expect("bins");
    // z ∈ [−2000, 2000) nm in bins centred on −1500, −500, 500, 1500 nm (plus possibly a few pairs pushed
    // over an edge by the z noise).
    let big: Vec<f64> = bins
        .iter()
        .filter(|b| b["n"].as_f64().unwrap() >= 50.0)
        .map(|b| b["z_center_nm"].as_f64().unwrap())
        .collect();
    assert_eq!(big, vec![-1500.0, -500.0, 500.0, 1500.0], "{bins:?}");
    let (mut n, mut sx, mut sy, mut sz) = (0.0, 0.0, 0.0, 0.0);
    for b in bins {
        let k = b["n"].as_f64().unwrap();
        n += k;
        sx += k * b["sigma_x_nm"].as_f64().unwrap().powi(2);
        sy += k * b["sigma_y_nm"].as_f64().unwrap().powi(2);
        sz += k * b["sigma_z_nm"].as_f64().unwrap().powi(2);
        // Gaussian errors: the KS test should not reject normality at 0.1 %.
        if k >= 50.0 {
            assert!(b["ks_z"]["p_value"].as_f64().unwrap() > 1e-3, "{b}");
        }
    }
    let (sx, sy, sz) = ((sx / n).sqrt(), (sy / n).sqrt(), (sz / n).sqrt());
    eprintln!("precision: {n} pairs, σ = ({sx:.2}, {sy:.2}, {sz:.2}) nm (truth 10, 15, 40)");
    assert!(n > 1500.0, "{n} pairs of 1600");
    for (got, want) in [(sx, 10.0), (sy, 15.0), (sz, 40.0)] {
        assert!((got / want - 1.0).abs() < 0.1, "σ {got} vs {want}");
    }
}

#[test]
fn precision_recovers_known_sigma() {
    let dir = tempfile::tempdir().unwrap();
    let (a, b) = repeat_tables(7);
    let (pa, pb) = (dir.path().join("a.csv"), dir.path().join("b.csv"));
    ckm::io::table::write_path(&a, &pa, ckm::io::table::TableFormat::Csv).unwrap();
    ckm::io::table::write_path(&b, &pb, ckm::io::table::TableFormat::Csv).unwrap();
    let o = ckm(&[
        "precision",
        p(&pa),
        p(&pb),
        "--z-bin-nm",
        "1000",
        "--z-bin-origin-nm",
        "500",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    check_precision(&String::from_utf8_lossy(&o.stdout));
    // Text table by default.
    let o = ckm(&["precision", p(&pa), p(&pb)]);
    assert!(o.status.success());
    let text = String::from_utf8_lossy(&o.stdout);
    assert!(
        text.contains("sz [nm]") && text.contains("KS p z"),
        "{text}"
    );

    // One interleaved file: frames 2k (A) and 2k+1 (B).
    let mut rows = Vec::new();
    for (la, lb) in a.rows.iter().zip(&b.rows) {
        let mut x = la.clone();
        x.frame = 2 * la.frame;
        let mut y = lb.clone();
        y.frame = 2 * lb.frame + 1;
        rows.push(x);
        rows.push(y);
    }
    let pi = dir.path().join("interleaved.csv");
    ckm::io::table::write_path(
        &ckm::io::table::LocTable::new(rows),
        &pi,
        ckm::io::table::TableFormat::Csv,
    )
    .unwrap();
    let o = ckm(&[
        "precision",
        p(&pi),
        "--pair-by-frame",
        "--z-bin-origin-nm",
        "500",
        "--json",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    check_precision(&String::from_utf8_lossy(&o.stdout));

    // Errors: one file without --pair-by-frame, NaN option, missing file.
    let o = ckm(&["precision", p(&pa)]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("--pair-by-frame"), "{}", stderr(&o));
    let o = ckm(&["precision", p(&pa), p(&pb), "--z-bin-nm", "NaN"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("finite"), "{}", stderr(&o));
    let o = ckm(&["precision", p(&pa), p(&pb), "--max-distance-nm", "-5"]);
    assert!(!o.status.success());
    let o = ckm(&["precision", p(&pa), p(&dir.path().join("missing.csv"))]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("missing.csv"), "{}", stderr(&o));
}

#[test]
fn calibration_plots_writes_decodable_pngs() {
    let setup = ckm::instrument::setup::Setup::demo();
    let sim = ckm::instrument::simulate::CalibrationSim {
        channel_px: (128, 128),
        beads: 8,
        min_separation_px: 40.0,
        margin_px: 24.0,
        z_start_nm: -6000.0,
        z_step_nm: 200.0,
        z_count: 61,
        photons: 1e6,
        ..Default::default()
    };
    let s = ckm::instrument::simulate::simulate_calibration(&setup, &sim, None, &|_| {})
        .expect("simulate");
    let frames: Vec<Array2<f32>> = s.frames.iter().map(|f| f.mapv(f32::from)).collect();
    let profile = ckm::calibrate::calibrate(
        &setup,
        &frames,
        &ckm::calibrate::ZAxis::Uniform {
            start_nm: sim.z_start_nm,
            step_nm: sim.z_step_nm,
        },
        &ckm::calibrate::CalibrateParams::default(),
        (None, None),
        &|_, _, _| {},
    )
    .expect("calibrate");
    let dir = tempfile::tempdir().unwrap();
    let cal = dir.path().join("cal");
    profile.save(&cal, false).unwrap();
    let out = dir.path().join("plots");
    let o = ckm(&["calibration", "plots", p(&cal), "--out", p(&out)]);
    assert!(o.status.success(), "{}", stderr(&o));
    let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
    for name in [
        "disparity_vs_z.png",
        "z_residuals.png",
        "lateral_shift.png",
        "widths_vs_z.png",
        "psf_focus.png",
        "map_residuals.png",
        "map_error.png",
    ] {
        let path = out.join(name);
        assert!(stdout.contains(p(&path)), "{name} not listed: {stdout}");
        let img = image::open(&path)
            .unwrap_or_else(|e| panic!("{name}: {e}"))
            .to_rgb8();
        assert!(img.width() >= 200 && img.height() >= 100, "{name}");
        // Not blank: some coloured (non-grey) or dark pixels.
        let ink = img.pixels().filter(|q| q.0 != [255, 255, 255]).count();
        assert!(ink > 500, "{name}: {ink} non-white pixels");
    }
    // The map-error heat map fills much of its plot with colour (8 isolated beads cover most of the field).
    let heat = image::open(out.join("map_error.png")).unwrap().to_rgb8();
    let coloured = heat
        .pixels()
        .filter(|q| q.0[0].abs_diff(q.0[1]) > 30 || q.0[1].abs_diff(q.0[2]) > 30)
        .count();
    assert!(
        coloured * 5 > (heat.width() * heat.height()) as usize,
        "map_error.png: {coloured} coloured pixels"
    );
    // `calibration show --beads` lists every bead pair with its status and the counts.
    let o = ckm(&["calibration", "show", p(&cal), "--beads"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let text = String::from_utf8_lossy(&o.stdout).into_owned();
    let ledger = &profile.summary.beads;
    assert!(!ledger.is_empty());
    let rows = text
        .lines()
        .filter(|l| {
            ckm::profile::beads::BeadStatus::ALL
                .iter()
                .any(|st| l.split_whitespace().nth(1) == Some(st.name()))
        })
        .count();
    assert_eq!(rows, ledger.len(), "{text}");
    assert!(
        text.contains(&format!("{} bead pairs: ", ledger.len())),
        "{text}"
    );

    // The z residual recomputed from fiducials.csv matches the profile's own number.
    let line = stdout
        .lines()
        .find(|l| l.starts_with("z residual rms"))
        .expect("rms line");
    let nums: Vec<f64> = line
        .split(|c: char| !(c.is_ascii_digit() || c == '.'))
        .filter_map(|t| t.parse().ok())
        .collect();
    let (ours, theirs) = (nums[0], *nums.last().unwrap());
    eprintln!("{line}");
    assert!(
        (ours - theirs).abs() <= 0.05 * theirs + 0.5,
        "recomputed {ours} nm vs profile {theirs} nm"
    );
    assert!((ours - profile.summary.lut_residual_nm).abs() <= 0.05 * ours + 0.5);

    // Bad inputs: not a profile; NaN is not a valid size.
    let o = ckm(&["calibration", "plots", p(&out), "--out", p(&out)]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("not a CKM calibration profile"),
        "{}",
        stderr(&o)
    );
    let o = ckm(&[
        "calibration",
        "plots",
        p(&cal),
        "--out",
        p(&out),
        "--width-px",
        "NaN",
    ]);
    assert!(!o.status.success());
}

/// The JSON of `ckm crlb` with `args` (fails the test unless it succeeds).
fn crlb_json(args: &[&str]) -> serde_json::Value {
    let mut all = vec![
        "crlb",
        "--json",
        "--z-min-nm",
        "-4000",
        "--z-max-nm",
        "4000",
    ];
    all.extend_from_slice(&["--z-step-nm", "4000", "--photons", "3000"]);
    all.extend_from_slice(args);
    let out = ckm(&all);
    assert!(out.status.success(), "ckm {all:?}: {}", stderr(&out));
    serde_json::from_slice(&out.stdout).expect("crlb JSON")
}

#[test]
fn crlb_includes_the_setup_cameras_read_noise_and_adu_rounding() {
    // The built-in setup reads 1.5 e⁻ rms at 0.5 e⁻/ADU: σ² = 2.25 + 0.25/12 e⁻². Without nuisance
    // parameters, that bound at background 0 is the Poisson bound at background σ² (shifted Poisson).
    let cam = crlb_json(&["--background", "0"]);
    let var = 2.25 + 0.25 / 12.0;
    assert!((cam["noise"]["added_variance_e2"].as_f64().unwrap() - var).abs() < 1e-12);
    let shifted = crlb_json(&["--poisson-only", "--background", &format!("{var}")]);
    let poisson = crlb_json(&["--poisson-only", "--background", "0"]);
    assert_eq!(poisson["noise"]["added_variance_e2"].as_f64(), Some(0.0));
    for axis in ["sigma_x_nm", "sigma_y_nm", "sigma_z_nm"] {
        let (a, b, p) = (&cam[axis], &shifted[axis], &poisson[axis]);
        for i in 0..3 {
            let (a, b, p) = (
                a[i].as_f64().unwrap(),
                b[i].as_f64().unwrap(),
                p[i].as_f64().unwrap(),
            );
            assert!((a / b - 1.0).abs() < 1e-9, "{axis}[{i}]: {a} vs {b}");
            assert!(a > 1.3 * p, "{axis}[{i}]: read noise {a} vs Poisson {p}");
        }
    }
    // Overrides: no read noise and no rounding is the Poisson bound.
    let off = crlb_json(&[
        "--background",
        "0",
        "--read-noise-e",
        "0",
        "--adu-step-e",
        "0",
    ]);
    assert_eq!(off["sigma_z_nm"], poisson["sigma_z_nm"]);
    let bad = ckm(&["crlb", "--read-noise-e=-1"]);
    assert!(!bad.status.success());
    assert!(stderr(&bad).contains("read noise"), "{}", stderr(&bad));
}

#[test]
fn printing_into_a_closed_pipe_exits_quietly() {
    // `ckm crlb | head -0`: the reader closes the pipe before ckm writes its table.
    let mut child = std::process::Command::new(common::BIN)
        .args([
            "crlb",
            "--z-min-nm",
            "-2000",
            "--z-max-nm",
            "2000",
            "--z-step-nm",
            "2000",
        ])
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("spawn ckm");
    drop(child.stdout.take());
    let out = child.wait_with_output().expect("wait for ckm");
    let err = stderr(&out);
    assert!(out.status.success(), "status {:?}: {err}", out.status);
    assert!(!err.contains("panicked"), "{err}");
}
