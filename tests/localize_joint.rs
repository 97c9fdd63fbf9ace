//! Joint biplane detection (issue 7) against simulator truth: faint beads that the per-channel threshold misses
//! in one or both channels are found when both channels' evidence is summed along the disparity segment.
mod common;

use ckm::instrument::setup::Setup;
use ckm::instrument::simulate::{simulate_calibration, CalibrationSim, Simulated};
use ckm::localize::{LocalizeMethod, LocalizeParams, Localizer};
use common::{bead_profile as profile, frames};

fn stack(p: &CalibrationSim) -> Simulated {
    simulate_calibration(&Setup::demo(), p, None, &|_| {}).expect("simulate")
}

/// (beads found within 250 nm laterally, rows without a bead there, joint pairs) over all frames.
fn score(loc: &Localizer, s: &Simulated) -> (usize, usize, usize) {
    let mut scr = loc.scratch().expect("scratch");
    let (mut tp, mut rows, mut joint) = (0, 0, 0);
    // rows: localisations without a bead within 250 nm (false detections).
    for (k, f) in frames(s).iter().enumerate() {
        let r = loc.frame(k as u32, f.view(), &mut scr).expect("frame");
        joint += r.stats.joint_pairs;
        let mut used = vec![false; s.truth[k].len()];
        for l in &r.locs {
            if let Some(i) = (0..s.truth[k].len()).find(|&i| {
                let t = &s.truth[k][i];
                !used[i] && (t.x_nm - l.x_nm).hypot(t.y_nm - l.y_nm) < 250.0
            }) {
                used[i] = true;
                tp += 1;
            } else {
                rows += 1;
            }
        }
    }
    (tp, rows, joint)
}

/// Faint beads (`photons` over both channels, background `background` e⁻/px) at 1 µm steps over −5 … +5 µm.
fn faint_stack(photons: f64, background: f64) -> Simulated {
    stack(&CalibrationSim {
        channel_px: (256, 256),
        beads: 30,
        z_start_nm: -5000.0,
        z_step_nm: 1000.0,
        z_count: 11,
        photons,
        background,
        min_separation_px: 40.0,
        margin_px: 26.0,
        seed: 41,
        noise_seed: Some(3),
    })
}

/// A frame gives the same rows with a fresh scratch as after other frames (the neighbour-aware refits and
/// residual detection keep the fits' images in per-thread canvases that must be empty again after each
/// frame).
fn rows_do_not_depend_on_earlier_frames(loc: &Localizer, s: &Simulated) {
    let f = frames(s);
    let rows = |r: &ckm::localize::FrameResult| -> Vec<[f64; 3]> {
        r.locs.iter().map(|l| [l.x_nm, l.y_nm, l.z_nm]).collect()
    };
    let mut used = loc.scratch().expect("scratch");
    for k in [3usize, 7] {
        for (j, g) in f.iter().enumerate().filter(|&(j, _)| j != k) {
            loc.frame(j as u32, g.view(), &mut used).expect("frame");
        }
        let mut fresh = loc.scratch().expect("scratch");
        let a = loc.frame(k as u32, f[k].view(), &mut fresh).expect("frame");
        let b = loc.frame(k as u32, f[k].view(), &mut used).expect("frame");
        assert!(a.locs.len() > 5, "frame {k}: {} rows", a.locs.len());
        assert_eq!(
            rows(&a),
            rows(&b),
            "frame {k}: rows depend on earlier frames"
        );
    }
}

#[test]
fn joint_detection_finds_faint_beads_without_false_ones() {
    let profile = profile();
    // 1,300 photons at background 5, localised with the spline MLE (its significance test judges the
    // extra candidates).
    let faint = faint_stack(1300.0, 5.0);
    let n: usize = faint.truth.iter().map(Vec::len).sum();
    let base = LocalizeParams {
        joint_detection: false,
        residual_detection: false,
        ..LocalizeParams::for_method(LocalizeMethod::SplineMle)
    };
    let off = Localizer::new(&profile, &base).expect("localizer");
    let on = Localizer::new(
        &profile,
        &LocalizeParams {
            joint_detection: true,
            ..base
        },
    )
    .expect("localizer");
    let (tp0, fp0, j0) = score(&off, &faint);
    let (tp1, fp1, j1) = score(&on, &faint);
    eprintln!(
        "{n} beads: per-channel detection {tp0} found ({fp0} false rows), joint {tp1} found ({fp1} false, {j1} joint pairs)"
    );
    assert_eq!(j0, 0, "joint pairs without joint detection");
    assert!(j1 > 0, "no joint pairs");
    // The per-channel threshold misses a good part of these beads; joint detection must find clearly more,
    // and its extra rows must be mostly true (a spurious pair per frame would add 11 false rows).
    assert!(
        tp0 < n * 9 / 10,
        "the beads are not faint enough: {tp0} of {n}"
    );
    assert!(
        tp1 >= tp0 + n / 10,
        "joint {tp1} vs per-channel {tp0} of {n}"
    );
    let extra_false = fp1.saturating_sub(fp0);
    assert!(
        extra_false * 2 <= tp1 - tp0,
        "false rows rose by {extra_false} for {} more true",
        tp1 - tp0
    );
    rows_do_not_depend_on_earlier_frames(&on, &faint);
}

#[test]
fn residual_detection_finds_more_faint_beads_than_joint_detection() {
    let profile = profile();
    // Fainter still (1,000 photons at background 10): the deconvolved detection images lose ≈ 40 % of the
    // matched filter's signal-to-noise ratio, the residual's near-matched filter does not.
    let faint = faint_stack(1000.0, 10.0);
    let n: usize = faint.truth.iter().map(Vec::len).sum();
    let joint = LocalizeParams {
        residual_detection: false,
        ..LocalizeParams::for_method(LocalizeMethod::SplineMle)
    };
    let residual = LocalizeParams::for_method(LocalizeMethod::SplineMle);
    assert!(
        residual.residual_detection,
        "residual detection is the spline-MLE default"
    );
    let a = Localizer::new(&profile, &joint).expect("localizer");
    let b = Localizer::new(&profile, &residual).expect("localizer");
    let (tp0, fp0, _) = score(&a, &faint);
    let (tp1, fp1, j1) = score(&b, &faint);
    eprintln!("{n} beads: joint detection {tp0} found ({fp0} false rows), residual {tp1} found ({fp1} false)");
    assert_eq!(
        j1, 0,
        "the frame images are not searched jointly with residual detection"
    );
    assert!(
        tp0 < n * 9 / 10,
        "the beads are not faint enough: {tp0} of {n}"
    );
    // Residual detection must find clearly more than joint detection (≥ n/30) and at least a quarter of
    // these beads.
    assert!(tp1 >= tp0 + n / 30, "residual {tp1} vs joint {tp0} of {n}");
    assert!(tp1 >= n / 4, "residual {tp1} of {n}");
    let extra_false = fp1.saturating_sub(fp0);
    assert!(
        extra_false * 2 <= tp1 - tp0,
        "false rows rose by {extra_false} for {} more true",
        tp1 - tp0
    );
    rows_do_not_depend_on_earlier_frames(&b, &faint);
}
