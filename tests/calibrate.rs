//! Calibration acceptance on stacks from the simulator with the non-linear channel distortion on.
use std::sync::OnceLock;

mod common;

use ckm::calibrate::{calibrate, CalibrateParams, ZAxis};
use ckm::instrument::psf::{predicted_cubic_shift_nm, PsfModel};
use ckm::instrument::setup::Setup;
use ckm::instrument::simulate::{
    pupil_from_setup, simulate_calibration, BiplaneRenderer, CalibrationSim, Simulated,
};
use ckm::localize::{LocalizeParams, Localizer};
use ckm::profile::Profile;
use common::frames;

const Z0: f64 = -8000.0;
const DZ: f64 = 100.0;
const NZ: usize = 161;

fn stack(seed: u64, beads: usize, z_step: f64, z_count: usize) -> Simulated {
    let p = CalibrationSim {
        channel_px: (256, 256),
        beads,
        z_start_nm: Z0,
        z_step_nm: z_step,
        z_count,
        photons: 1e6,
        background: 5.0,
        min_separation_px: 40.0,
        margin_px: 26.0,
        seed,
        noise_seed: None,
    };
    simulate_calibration(&Setup::demo(), &p, None, &|_| {}).expect("simulate")
}

/// One calibration shared by the tests of this file.
fn profile() -> &'static Profile {
    static P: OnceLock<Profile> = OnceLock::new();
    P.get_or_init(common::bead_profile)
}

#[test]
fn channel_map_and_turning_points() {
    let p = profile();
    let s = &p.summary;
    eprintln!("{}", serde_json::to_string_pretty(s).unwrap());
    // Leave-one-out residual of the piecewise-affine map at high SNR (thesis: 3.2 nm on its beads) …
    assert!(
        s.map_loo_residual_nm <= 5.0,
        "map LOO {} nm",
        s.map_loo_residual_nm
    );
    // … and a single global affine measurably worse on the same beads.
    assert!(
        s.affine_loo_residual_nm > 1.5 * s.map_loo_residual_nm,
        "affine LOO {} vs piecewise {}",
        s.affine_loo_residual_nm,
        s.map_loo_residual_nm
    );
    // Turning points within 100 nm of the simulator's truth (the setup's focus offsets).
    assert!(
        (s.channel_focus_nm[0] + 3850.0).abs() < 100.0,
        "{:?}",
        s.channel_focus_nm
    );
    assert!(
        (s.channel_focus_nm[1] - 3850.0).abs() < 100.0,
        "{:?}",
        s.channel_focus_nm
    );
    assert!(s.nominal_focus_nm.abs() < 100.0);
    assert!(s.beads_used >= 10, "{} beads", s.beads_used);
}

/// The same calibration stack rendered without any noise (expected photons → ADU, as f32).
fn noise_free(s: &Simulated) -> Vec<ndarray::Array2<f32>> {
    let setup = Setup::demo();
    let (fh, fw) = s.frames[0].dim();
    let r = BiplaneRenderer::new(
        &setup,
        fw,
        fh,
        Z0 - 1000.0,
        Z0 + DZ * NZ as f64 + 1000.0,
        s.transform,
    )
    .unwrap();
    let mut scr = r.scratch();
    let c = &setup.camera;
    s.truth
        .iter()
        .map(|ems| {
            let mut buf = ndarray::Array2::<f64>::zeros((fh, fw));
            r.render_frame(ems, 5.0, &mut scr, &mut buf).unwrap();
            buf.mapv(|e| (e / c.sensitivity_e_per_adu + c.offset_adu) as f32)
        })
        .collect()
}

#[test]
fn responsivity_matches_noise_free_psfs() {
    // The same stack rendered from the simulator's noise-free PSFs, calibrated by the same pipeline: the
    // responsivity of the noisy calibration must be within 5 % of it.
    let s = stack(11, 30, DZ, NZ);
    let clean = calibrate(
        &Setup::demo(),
        &noise_free(&s),
        &ZAxis::Uniform {
            start_nm: Z0,
            step_nm: DZ,
        },
        &CalibrateParams::default(),
        (None, None),
        &|_, _, _| {},
    )
    .expect("noise-free calibration");
    let r = profile().summary.responsivity_nm_per_nm;
    let r0 = clean.summary.responsivity_nm_per_nm;
    // Independent cross-check with the PSF model's cross-correlation shifts (thesis §4.2 measured shifts this
    // way): the deconvolved-spot disparity weights frequencies differently, so only ~10 % agreement is expected.
    let setup = Setup::demo();
    let base = pupil_from_setup(&setup);
    let offs = [
        setup.channels[0].focus_offset_nm,
        setup.channels[1].focus_offset_nm,
    ];
    let models: Vec<PsfModel> = offs
        .iter()
        .map(|o| PsfModel::new(&base, 162.5, -10000.0 - o, 10000.0 - o, 0).unwrap())
        .collect();
    let zs: Vec<f64> = (-4..=4).map(|i| i as f64 * 500.0).collect();
    let u = std::f64::consts::FRAC_1_SQRT_2;
    let d: Vec<f64> = zs
        .iter()
        .map(|&z| {
            let s: Vec<(f64, f64)> = models
                .iter()
                .zip(offs)
                .map(|(m, o)| {
                    let g = predicted_cubic_shift_nm(&base, z - o);
                    m.correlation_shift_nm(z - o, 0.0, (0.9 * g.0, 0.9 * g.1))
                })
                .collect();
            u * (s[1].0 - s[0].0) + u * (s[1].1 - s[0].1)
        })
        .collect();
    let n = zs.len() as f64;
    let (mz, md) = (zs.iter().sum::<f64>() / n, d.iter().sum::<f64>() / n);
    let corr = (zs
        .iter()
        .zip(&d)
        .map(|(z, v)| (z - mz) * (v - md))
        .sum::<f64>()
        / zs.iter().map(|z| (z - mz).powi(2)).sum::<f64>())
    .abs();
    eprintln!("responsivity: calibration {r:.4}, noise-free stack {r0:.4}, PSF cross-correlation {corr:.4} nm/nm");
    assert!(
        (r / r0 - 1.0).abs() < 0.05,
        "calibration {r} vs noise-free {r0}"
    );
    assert!(
        (r / corr - 1.0).abs() < 0.12,
        "calibration {r} vs correlation {corr}"
    );
}

#[test]
fn second_stack_with_other_layout_localises_on_the_unity_line() {
    let p = profile();
    let s2 = stack(29, 30, 250.0, 65);
    let loc = Localizer::new(p, &LocalizeParams::default()).expect("localizer");
    let mut scr = loc.scratch().expect("scratch");
    let (lo, hi) = (
        p.summary.usable_z_range_nm[0],
        p.summary.usable_z_range_nm[1],
    );
    let mut pts = Vec::new();
    for (k, f) in frames(&s2).iter().enumerate() {
        let z = Z0 + 250.0 * k as f64;
        if z < lo || z > hi {
            continue;
        }
        let r = loc.frame(k as u32, f.view(), &mut scr).expect("frame");
        for l in r.locs.iter().filter(|l| l.status == 0) {
            if std::env::var_os("CKM_DEBUG").is_some() && (l.z_nm - z).abs() > 400.0 {
                eprintln!("outlier z {z}: {l:?}");
            }
            pts.push((z, l.z_nm));
        }
    }
    if std::env::var_os("CKM_DEBUG").is_some() {
        let mut by: std::collections::BTreeMap<i64, Vec<f64>> = Default::default();
        for p in &pts {
            by.entry(p.0 as i64).or_default().push(p.1 - p.0);
        }
        for (z, e) in by {
            let mut e = e.clone();
            e.sort_by(|a, b| a.total_cmp(b));
            eprintln!(
                "z {z}: n {} err min {:.0} med {:.0} max {:.0}",
                e.len(),
                e[0],
                e[e.len() / 2],
                e[e.len() - 1]
            );
        }
    }
    assert!(pts.len() > 300, "{} localisations", pts.len());
    let n = pts.len() as f64;
    let (mx, my) = (
        pts.iter().map(|p| p.0).sum::<f64>() / n,
        pts.iter().map(|p| p.1).sum::<f64>() / n,
    );
    let slope = pts.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum::<f64>()
        / pts.iter().map(|p| (p.0 - mx).powi(2)).sum::<f64>();
    let rms = (pts.iter().map(|p| (p.1 - p.0).powi(2)).sum::<f64>() / n).sqrt();
    eprintln!(
        "second stack: {} localisations, slope {slope:.4}, rms {rms:.1} nm",
        pts.len()
    );
    assert!((slope - 1.0).abs() <= 0.01, "slope {slope}");
    assert!(rms <= 50.0, "rms {rms} nm");
}

#[test]
fn profile_round_trips_through_disk() {
    let p = profile();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("cal");
    p.save(&path, false).expect("save");
    assert!(
        p.save(&path, false).is_err(),
        "existing profile must not be overwritten without force"
    );
    let q = Profile::load(&path).expect("load");
    assert_eq!(q.summary, p.summary);
    assert_eq!(q.psf_focus[0], p.psf_focus[0]);
    assert_eq!(q.psf_stacks[1].len(), NZ);
    // A profile of another schema is refused with a clear error.
    let text = std::fs::read_to_string(path.join("profile.json")).unwrap();
    std::fs::write(
        path.join("profile.json"),
        text.replace("ckm-calibration/1", "ckm-calibration/0"),
    )
    .unwrap();
    let e = Profile::load(&path).unwrap_err().to_string();
    assert!(e.contains("schema"), "{e}");
}

#[test]
fn bad_inputs_give_clear_errors() {
    let setup = Setup::demo();
    let s = stack(5, 4, 500.0, 8);
    let f = frames(&s);
    let z = ZAxis::Uniform {
        start_nm: 0.0,
        step_nm: 100.0,
    };
    let run = |fr: &[ndarray::Array2<f32>], z: &ZAxis| {
        calibrate(
            &setup,
            fr,
            z,
            &CalibrateParams::default(),
            (None, None),
            &|_, _, _| {},
        )
        .err()
        .map(|e| e.to_string())
        .unwrap_or_default()
    };
    assert!(
        run(&f[..4], &z).contains("at least 5"),
        "{}",
        run(&f[..4], &z)
    );
    assert!(run(
        &f,
        &ZAxis::Uniform {
            start_nm: 0.0,
            step_nm: 0.0
        }
    )
    .contains("z-step"));
    assert!(run(
        &f,
        &ZAxis::Uniform {
            start_nm: f64::NAN,
            step_nm: 10.0
        }
    )
    .contains("z-start"));
    assert!(run(&f, &ZAxis::List(vec![1.0; 3])).contains("3 depths"));
    // Frames of the wrong size for the setup's halves (odd width).
    let odd: Vec<_> = f
        .iter()
        .map(|a| {
            a.slice_axis(ndarray::Axis(1), (0..a.ncols() - 1).into())
                .to_owned()
        })
        .collect();
    assert!(
        run(&odd, &z).contains("does not match the setup"),
        "{}",
        run(&odd, &z)
    );
    // No beads: a flat background stack.
    let flat: Vec<_> = f.iter().map(|a| a.mapv(|_| 110.0)).collect();
    let e = run(&flat, &z);
    assert!(e.contains("no beads") || e.contains("beads"), "{e}");
    // Non-finite pixels.
    let mut nan = f.clone();
    nan[2][(3, 3)] = f32::NAN;
    assert!(run(&nan, &z).contains("non-finite"));
    // Spline windows: even, smaller than the PSF window, larger than the channel.
    for (w, want) in [(64, "odd"), (9, "≥ the PSF window"), (301, "≤ the channel")] {
        let p = CalibrateParams {
            psf_window_px: Some(31),
            spline_window_px: Some(w),
            ..CalibrateParams::default()
        };
        let e = calibrate(&setup, &f, &z, &p, (None, None), &|_, _, _| {})
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(
            e.contains("--spline-window-px") && e.contains(want),
            "{w}: {e}"
        );
    }
}

/// A spline window larger than the PSF window gives the spline model that window (on the PSF's bulk) and
/// leaves the Gaussian pipeline's PSFs alone.
#[test]
fn spline_window_is_independent_of_the_psf_window() {
    let s = stack(12, 12, 250.0, 33);
    let z = ZAxis::Uniform {
        start_nm: Z0,
        step_nm: 250.0,
    };
    let p = CalibrateParams {
        psf_window_px: Some(41),
        spline_window_px: Some(61),
        ..CalibrateParams::default()
    };
    let prof = calibrate(
        &Setup::demo(),
        &frames(&s),
        &z,
        &p,
        (None, None),
        &|_, _, _| {},
    )
    .expect("calibrate");
    assert_eq!(prof.psf_focus[0].dim(), (41, 41));
    let sp = prof.spline.as_ref().expect("spline");
    assert_eq!(sp.psf[0].window_px(), (61, 61));
    // The spline's own window sits on the PSF's bulk like the PSF windows do: the origin is the one that
    // holds the most of the setup's model light in a 61 px window, not the window's centre.
    let o = sp.psf[1].origin_px();
    let setup = Setup::demo();
    let e = ckm::calibrate::model_energy_in_window(&setup, 61, o).expect("energy");
    let centred = ckm::calibrate::model_energy_in_window(&setup, 61, (30.5, 30.5)).expect("energy");
    assert!(e > centred + 0.1, "origin {o:?}: {e} vs centred {centred}");
    assert_ne!(
        o, prof.psf.origin_px[1],
        "the 41 px PSF window has its own origin"
    );
}

/// Reported uncertainties are calibrated (error / uncertainty has a standard deviation of 0.8–1.25
/// per axis against the simulator's truth) and, with the PSF model's predicted centring removed, the lateral
/// bias is ≤ 10 nm and the z bias ≤ 30 nm. Beads at 4,000 photons, background 5 e⁻/px.
#[test]
fn uncertainties_calibrated_and_biases_small_against_truth() {
    check_against_truth(ckm::localize::LocalizeMethod::Gaussian);
}

/// The same for the joint spline MLE, whose PSF stacks are registered on the beads' Gaussian-fit positions, so
/// that its positions rely on the predicted centring offset (they are ≈ 1 px off without it).
#[test]
fn spline_mle_uncertainties_calibrated_and_biases_small_against_truth() {
    check_against_truth(ckm::localize::LocalizeMethod::SplineMle);
}

fn check_against_truth(method: ckm::localize::LocalizeMethod) {
    let p = profile();
    let off = p
        .summary
        .model_lateral_offset_nm
        .expect("calibration predicts the centring offset");
    // The simulator's centring offset of this PSF is ≈ −100 nm in x and y (measured); the prediction must
    // be close to it, or the bias test below would fail anyway.
    assert!(off.iter().all(|o| (-130.0..-70.0).contains(o)), "{off:?}");
    let sim = CalibrationSim {
        channel_px: (256, 256),
        beads: 30,
        z_start_nm: -5000.0,
        z_step_nm: 500.0,
        z_count: 21,
        photons: 4000.0,
        background: 5.0,
        min_separation_px: 40.0,
        margin_px: 26.0,
        seed: 41,
        noise_seed: Some(7),
    };
    let s = simulate_calibration(&Setup::demo(), &sim, None, &|_| {}).expect("simulate");
    let params = LocalizeParams {
        method,
        ..LocalizeParams::default()
    };
    let loc = Localizer::new(p, &params).expect("localizer");
    let mut scr = loc.scratch().expect("scratch");
    let mut norm: [Vec<f64>; 3] = Default::default();
    let mut err: [Vec<f64>; 3] = Default::default();
    let mut photometry = Vec::new();
    for (k, f) in frames(&s).iter().enumerate() {
        let r = loc.frame(k as u32, f.view(), &mut scr).expect("frame");
        for l in r.locs.iter().filter(|l| l.status == 0) {
            let t = s.truth[k]
                .iter()
                .min_by(|a, b| {
                    let da = (a.x_nm - l.x_nm).hypot(a.y_nm - l.y_nm);
                    let db = (b.x_nm - l.x_nm).hypot(b.y_nm - l.y_nm);
                    da.total_cmp(&db)
                })
                .expect("truth");
            if (t.x_nm - l.x_nm).hypot(t.y_nm - l.y_nm) > 250.0 {
                continue;
            }
            let e = [l.x_nm - t.x_nm, l.y_nm - t.y_nm, l.z_nm - t.z_nm];
            let u = [l.uncertainty_x_nm, l.uncertainty_y_nm, l.uncertainty_z_nm];
            photometry.push(l.intensity / t.photons);
            for a in 0..3 {
                err[a].push(e[a]);
                norm[a].push(e[a] / u[a]);
            }
        }
    }
    let n = err[0].len();
    assert!(n > 250, "{n} matched localisations");
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let std = |v: &[f64]| {
        let m = mean(v);
        (v.iter().map(|e| (e - m).powi(2)).sum::<f64>() / (v.len() - 1) as f64).sqrt()
    };
    let ratio: Vec<f64> = norm.iter().map(|v| std(v)).collect();
    let bias: Vec<f64> = err.iter().map(|v| mean(v)).collect();
    eprintln!(
        "{method:?}: {n} localisations: error/uncertainty std {ratio:.3?}, bias {bias:.1?} nm, offset {off:.1?}"
    );
    for (a, r) in ratio.iter().enumerate() {
        assert!(
            (0.8..=1.25).contains(r),
            "axis {a}: error/uncertainty std {r}"
        );
    }
    assert!(
        bias[0].abs() <= 10.0 && bias[1].abs() <= 10.0,
        "lateral bias {bias:?}"
    );
    assert!(bias[2].abs() <= 30.0, "z bias {bias:?}");
    // `intensity` is photons (docs/conventions.md): the profile's intensity scale divides out the Gaussian
    // method's flux scale on deconvolved frames (≈ 0.40 × the truth).
    photometry.sort_by(f64::total_cmp);
    let med = photometry[photometry.len() / 2];
    eprintln!("{method:?}: fitted / true photons, median {med:.3}");
    assert!((0.9..=1.12).contains(&med), "fitted / true photons {med}");
}

#[test]
fn spline_mle_localises_the_second_stack() {
    let p = profile();
    let sp = p
        .spline
        .as_ref()
        .expect("calibration builds the spline PSF");
    assert!(
        (sp.channel_fraction - 0.5).abs() < 0.03,
        "photon split {}",
        sp.channel_fraction
    );
    let s2 = stack(29, 30, 250.0, 65);
    let params = LocalizeParams {
        method: ckm::localize::LocalizeMethod::SplineMle,
        ..LocalizeParams::default()
    };
    let loc = Localizer::new(p, &params).expect("localizer");
    let mut scr = loc.scratch().expect("scratch");
    let (lo, hi) = (
        p.summary.usable_z_range_nm[0],
        p.summary.usable_z_range_nm[1],
    );
    let (mut pts, mut failed) = (Vec::new(), 0);
    for (k, f) in frames(&s2).iter().enumerate() {
        let z = Z0 + 250.0 * k as f64;
        if z < lo || z > hi {
            continue;
        }
        let r = loc.frame(k as u32, f.view(), &mut scr).expect("frame");
        for l in &r.locs {
            match l.status {
                0 | 7 => {
                    assert!(l.uncertainty_z_nm.is_finite() && l.uncertainty_z_nm > 0.0);
                    pts.push((z, l.z_nm));
                }
                8 => failed += 1,
                _ => {}
            }
        }
    }
    assert!(pts.len() > 300, "{} localisations", pts.len());
    assert!(failed * 20 < pts.len(), "{failed} MLE failures");
    let n = pts.len() as f64;
    let rms = (pts.iter().map(|p| (p.1 - p.0).powi(2)).sum::<f64>() / n).sqrt();
    eprintln!(
        "spline MLE on the second stack: {} localisations, rms {rms:.1} nm",
        pts.len()
    );
    // Measured 33.6 nm with the PSF planes cleaned of the stack's noise outside their support (47.9 nm when that
    // noise stayed in the model, clipped at 0 and shifted by the 5th-percentile pedestal; 73.7 nm unclipped;
    // 63.6 nm at 31 px windows before the significance rule); a wrong geometry or z derivative gives hundreds
    // of nm, and so did keeping insignificant rows as neighbours (352 nm).
    assert!(rms <= 42.0, "rms {rms} nm");
}
