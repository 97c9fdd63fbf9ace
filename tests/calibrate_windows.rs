//! Calibration windows and bead bookkeeping against the simulator's truth: the PSF and spline windows sit on
//! the cubic PSF's bulk (their light from the PSF model, in closed form), and a crowded bead slide keeps
//! its beads through detection, pairing and tracking.

mod common;

use ckm::calibrate::{model_energy_in_window, CalibrateParams};
use ckm::instrument::setup::Setup;
use ckm::instrument::simulate::{simulate_calibration, CalibrationSim, Emitter, Simulated};
use ckm::profile::beads::BeadStatus;
use ckm::profile::Profile;
use common::calibrated;

/// A 128 × 128 px bead slide of the demo instrument, −10 … +10 µm in 250 nm steps.
fn slide(beads: usize, min_separation_px: f64, seed: u64) -> (CalibrationSim, Simulated) {
    let p = CalibrationSim {
        channel_px: (128, 128),
        beads,
        z_start_nm: -10000.0,
        z_step_nm: 250.0,
        z_count: 81,
        photons: 50000.0,
        background: 5.0,
        min_separation_px,
        margin_px: 8.0,
        seed,
        noise_seed: None,
    };
    let s = simulate_calibration(&Setup::demo(), &p, None, &|_| {}).expect("simulate");
    (p, s)
}

/// Centroid (row, col px) of a window's positive values.
fn centroid(a: &ndarray::Array2<f32>) -> (f64, f64) {
    let (mut s, mut sr, mut sc) = (0.0, 0.0, 0.0);
    for ((r, c), &v) in a.indexed_iter() {
        let v = f64::from(v.max(0.0));
        s += v;
        sr += v * (r as f64 + 0.5);
        sc += v * (c as f64 + 0.5);
    }
    (sr / s, sc / s)
}

#[test]
fn psf_and_spline_windows_hold_the_psf_bulk() {
    let setup = Setup::demo();
    let (p, s) = slide(10, 34.0, 7);
    let prof = calibrated(&p, &s);
    let w = prof.psf.window_px;
    let centred = (w as f64 / 2.0, w as f64 / 2.0);
    let e_centred = model_energy_in_window(&setup, w, centred).expect("energy");
    for c in 0..2 {
        let o = prof.psf.origin_px[c];
        let e = model_energy_in_window(&setup, w, o).expect("energy");
        // The model's light in the profile's window (closed form at focus): far more than a bead-centred
        // window holds. Channel 2's PSF is the simulator's rotated and scaled one, hence the looser bound.
        assert!(
            e > 0.9 && e > e_centred + 0.1,
            "channel {}: window {w} px, origin {o:?}: {e:.3} of the light (bead-centred {e_centred:.3})",
            c + 1
        );
    }
    // The data were registered with that origin: the in-focus PSF's centroid is the model's at the same
    // placement (a window registered elsewhere moves it by the difference; the stacks are registered on the
    // beads' Gaussian-fit positions, which sit ≈ 0.6 px from the true ones, hence 2 px).
    let o = prof.psf.origin_px[0];
    let m = ckm::instrument::psf::PsfModel::new(
        &ckm::instrument::simulate::pupil_from_setup(&setup),
        setup.pixel_size_nm,
        -1.0,
        1.0,
        0,
    )
    .expect("model");
    let mut sc = m.scratch();
    let spec = m.spectrum(0.0, false, &mut sc);
    let roi = ckm::util::geometry::Rect {
        x: 0,
        y: 0,
        width: w,
        height: w,
    };
    let mut v = vec![0.0; w * w];
    let pix = setup.pixel_size_nm;
    m.render_roi(
        &spec,
        o.1 * pix,
        o.0 * pix,
        &roi,
        ckm::instrument::psf::Deriv::Value,
        &mut sc,
        &mut v,
    )
    .expect("render");
    let model = ndarray::Array2::from_shape_fn((w, w), |(r, c)| v[r * w + c] as f32);
    let (cm, cd) = (centroid(&model), centroid(&prof.psf_focus[0]));
    assert!(
        (cm.0 - cd.0).hypot(cm.1 - cd.1) < 2.0,
        "in-focus PSF centroid {cd:?} vs the model's {cm:?}"
    );
    // The spline's sample box sits on the same side of the emitter.
    let sp = prof.spline.as_ref().expect("spline");
    for c in 0..2 {
        let (nx, ny) = sp.psf[c].window_px();
        let (oy, ox) = sp.psf[c].origin_px();
        assert!(
            ox > nx as f64 / 2.0 + 5.0 && oy > ny as f64 / 2.0 + 5.0,
            "channel {}: spline origin ({oy}, {ox}) in a {nx}×{ny} box",
            c + 1
        );
    }
}

#[test]
fn crowded_slide_keeps_its_beads() {
    // 40 beads down to 16 px (2.6 µm) apart in 128 × 128 px: every bead is isolated by the calibration's
    // 8 px rule and inside the 8 px margin, so all of them are usable.
    let (p, s) = slide(40, 16.0, 3);
    let n = s.truth[0].len();
    let prof = calibrated(&p, &s);
    let sm = &prof.summary;
    // Channel 2 through the simulator's transform may carry a bead within the fit window of the edge.
    let pix = Setup::demo().pixel_size_nm;
    let margin = (CalibrateParams::default().fit_window_px / 2 + 2) as f64;
    let r2 = s.rects[1];
    let near_edge = s.truth[0]
        .iter()
        .filter(|e| {
            let (x, y) = s.transform.apply(e.x_nm, e.y_nm);
            let (x, y) = (x / pix, y / pix);
            x < margin
                || y < margin
                || x > r2.width as f64 - margin
                || y > r2.height as f64 - margin
        })
        .count();
    // A few beads are still lost in tracking (the 8-px isolation and edge rules reject none here).
    assert!(
        sm.beads_used + near_edge + 4 >= n,
        "{} of {n} beads used ({near_edge} near channel 2's edge); detected {:?}, paired {}, rejected {} \
         edge / {} crowded / {} aggregates",
        sm.beads_used,
        sm.beads_detected,
        sm.beads_paired,
        sm.beads_rejected_edge,
        sm.beads_rejected_neighbour,
        sm.beads_rejected_aggregate
    );
    eprintln!(
        "crowded slide: {} of {n} beads, map {} leave-one-out {:.2} nm inside / {:.2} nm on the hull (affine {:.2} nm)",
        sm.beads_used, sm.map_model, sm.map_loo_residual_nm, sm.map_loo_hull_nm, sm.affine_loo_residual_nm
    );
    check_ledger(&prof, &s);
    let [e1, e2] = position_errors_px(&prof, &s);
    eprintln!("crowded slide: positions vs truth {e1:.3} / {e2:.3} px rms (channel 1 / 2)");
    // Neighbours this close still bias the beads' positions by tenths of a pixel, against hundredths on a
    // sparse slide (below), which limits the channel map to tens of nm: regression bounds, not the target.
    assert!(
        e1 <= 0.55 && e2 <= 0.8,
        "positions {e1} / {e2} px off the truth"
    );
    assert!(
        sm.map_loo_residual_nm <= 70.0,
        "map leave-one-out {:.1} nm",
        sm.map_loo_residual_nm
    );
}

/// The bead ledger agrees with the summary's counts and residuals, and every pair in it is a real bead.
fn check_ledger(prof: &Profile, s: &Simulated) {
    let sm = &prof.summary;
    let b = &sm.beads;
    let count = |st: BeadStatus| b.iter().filter(|e| e.status == st).count();
    assert_eq!(b.len(), sm.beads_paired);
    assert_eq!(count(BeadStatus::Edge), sm.beads_rejected_edge);
    assert_eq!(count(BeadStatus::Crowded), sm.beads_rejected_neighbour);
    assert_eq!(count(BeadStatus::Aggregate), sm.beads_rejected_aggregate);
    assert_eq!(
        count(BeadStatus::Used),
        prof.fiducials.focus_positions_px.len()
    );
    assert_eq!(
        count(BeadStatus::Used) + count(BeadStatus::NoFocus),
        sm.beads_used
    );
    // The tracked beads are the rows of fiducials.csv, each once.
    let mut fid: Vec<usize> = b.iter().filter_map(|e| e.fiducial).collect();
    fid.sort_unstable();
    assert_eq!(fid, (0..sm.beads_used).collect::<Vec<_>>());
    for e in b {
        match e.status {
            BeadStatus::Lost => assert!(e.fiducial.is_none() && e.planes_tracked * 2 < sm.planes),
            BeadStatus::Used => assert!(e.planes_tracked * 2 >= sm.planes && e.z_rms_nm.is_some()),
            _ => {}
        }
        // Every tracked bead is a simulated bead (channel 1 within 1.5 px of one); a pair lost in tracking may
        // be a spurious candidate (a far lobe of a bright bead).
        if e.fiducial.is_none() {
            continue;
        }
        let pix = Setup::demo().pixel_size_nm;
        let d = s.truth[0]
            .iter()
            .map(|t| (t.x_nm / pix - e.p1_px[0]).hypot(t.y_nm / pix - e.p1_px[1]))
            .fold(f64::INFINITY, f64::min);
        assert!(
            d < 1.5,
            "{:?} at {:?}: {d} px from the nearest bead",
            e.status,
            e.p1_px
        );
    }
    // The per-bead leave-one-out errors make up the summary's rms values.
    let rms = |inside: bool| {
        let v: Vec<f64> = b
            .iter()
            .filter(|e| e.map_loo_interior == Some(inside))
            .filter_map(|e| e.map_loo_nm)
            .collect();
        (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
    };
    assert!((rms(true) - sm.map_loo_residual_nm).abs() < 1e-6 * sm.map_loo_residual_nm.max(1.0));
    if sm.map_loo_hull_nm.is_finite() {
        assert!((rms(false) - sm.map_loo_hull_nm).abs() < 1e-6 * sm.map_loo_hull_nm.max(1.0));
    }
    // The overall depth rms lies within the beads' own.
    let z: Vec<f64> = b.iter().filter_map(|e| e.z_rms_nm).collect();
    let (lo, hi) = z
        .iter()
        .fold((f64::INFINITY, 0.0f64), |(l, h), &v| (l.min(v), h.max(v)));
    assert!(lo <= sm.lut_residual_nm + 1e-9 && sm.lut_residual_nm <= hi + 1e-9);
}

/// A true position and the calibration's (px).
type Pair = ((f64, f64), (f64, f64));

/// Rms distance (px) between the calibration's bead positions at focus (`fiducials.focus_positions_px`) and the
/// simulator's true positions in each channel, after the best affine map between them (the PSF's apparent
/// offset at the channel's defocus and the pixel grid's origin are affine and do not count).
fn position_errors_px(prof: &Profile, s: &Simulated) -> [f64; 2] {
    let pix = Setup::demo().pixel_size_nm;
    let mut pairs: [Vec<Pair>; 2] = Default::default();
    for f in &prof.fiducials.focus_positions_px {
        let d = |e: &Emitter| (e.x_nm / pix - f[0]).hypot(e.y_nm / pix - f[1]);
        let t = s.truth[0]
            .iter()
            .min_by(|a, b| d(a).total_cmp(&d(b)))
            .expect("truth");
        let (x2, y2) = s.transform.apply(t.x_nm, t.y_nm);
        pairs[0].push(((t.x_nm / pix, t.y_nm / pix), (f[0], f[1])));
        pairs[1].push(((x2 / pix, y2 / pix), (f[2], f[3])));
    }
    pairs.map(|p| affine_rms(&p))
}

/// Rms residual (px) of the least-squares affine map `src → dst` over `pairs`.
fn affine_rms(pairs: &[Pair]) -> f64 {
    let n = pairs.len();
    let a = nalgebra::DMatrix::<f64>::from_fn(n, 3, |i, j| match j {
        0 => pairs[i].0 .0,
        1 => pairs[i].0 .1,
        _ => 1.0,
    });
    let svd = a.clone().svd(true, true);
    let mut ss = 0.0;
    for k in 0..2 {
        let b = nalgebra::DVector::from_fn(
            n,
            |i, _| {
                if k == 0 {
                    pairs[i].1 .0
                } else {
                    pairs[i].1 .1
                }
            },
        );
        let x = svd.solve(&b, 1e-12).expect("least squares");
        ss += (&a * x - b).norm_squared();
    }
    (ss / n as f64).sqrt()
}

#[test]
fn sparse_slide_positions_match_the_truth() {
    // 12 beads ≥ 40 px apart: positions at focus within a few hundredths of a pixel of the truth in both
    // channels (each bead re-positioned against the plane's PSF with its neighbours' models removed).
    let (p, s) = slide(12, 40.0, 3);
    let prof = calibrated(&p, &s);
    check_ledger(&prof, &s);
    let [e1, e2] = position_errors_px(&prof, &s);
    eprintln!(
        "sparse slide: {} beads, positions vs truth {e1:.3} / {e2:.3} px rms, map LOO {:.2} nm",
        prof.fiducials.focus_positions_px.len(),
        prof.summary.map_loo_residual_nm
    );
    assert!(prof.fiducials.focus_positions_px.len() >= 6);
    assert!(
        e1 <= 0.03 && e2 <= 0.03,
        "positions {e1} / {e2} px off the truth"
    );
}
