//! Joint biplane detection (issue 7) against simulator truth: faint beads that the per-channel threshold misses
//! in one or both channels are found when both channels' evidence is summed along the disparity segment.
use ckm::calibrate::{calibrate, CalibrateParams, ZAxis};
use ckm::localize::{LocalizeMethod, LocalizeParams, Localizer};
use ckm::setup::Setup;
use ckm::simulate::{simulate_calibration, CalibrationSim, Simulated};

fn stack(p: &CalibrationSim) -> Simulated {
    simulate_calibration(&Setup::demo(), p, None, &|_| {}).expect("simulate")
}

fn frames(s: &Simulated) -> Vec<ndarray::Array2<f32>> {
    s.frames.iter().map(|f| f.mapv(|v| v as f32)).collect()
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

#[test]
fn joint_detection_finds_faint_beads_without_false_ones() {
    let cal = stack(&CalibrationSim {
        channel_px: (256, 256),
        beads: 30,
        z_start_nm: -8000.0,
        z_step_nm: 100.0,
        z_count: 161,
        photons: 1e6,
        background: 5.0,
        min_separation_px: 40.0,
        margin_px: 26.0,
        seed: 11,
        noise_seed: None,
    });
    let profile = calibrate(
        &Setup::demo(),
        &frames(&cal),
        &ZAxis::Uniform {
            start_nm: -8000.0,
            step_nm: 100.0,
        },
        &CalibrateParams::default(),
        (None, None),
        &|_, _, _| {},
    )
    .expect("calibrate");
    // Faint beads (1,300 photons over both channels, background 5 e⁻/px) at 1 µm steps over −5 … +5 µm,
    // localised with the spline MLE (its significance test judges the extra candidates).
    let faint = stack(&CalibrationSim {
        channel_px: (256, 256),
        beads: 30,
        z_start_nm: -5000.0,
        z_step_nm: 1000.0,
        z_count: 11,
        photons: 1300.0,
        background: 5.0,
        min_separation_px: 40.0,
        margin_px: 26.0,
        seed: 41,
        noise_seed: Some(3),
    });
    let n: usize = faint.truth.iter().map(Vec::len).sum();
    let base = LocalizeParams {
        joint_detection: false,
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
    // The neighbour-aware refits keep the other fits' images in per-thread canvases that must be empty again
    // after each frame: a frame gives the same rows with a fresh scratch as after other frames.
    let f = frames(&faint);
    let rows = |r: &ckm::localize::FrameResult| -> Vec<[f64; 3]> {
        r.locs.iter().map(|l| [l.x_nm, l.y_nm, l.z_nm]).collect()
    };
    let mut used = on.scratch().expect("scratch");
    for k in [3usize, 7] {
        for (j, g) in f.iter().enumerate().filter(|&(j, _)| j != k) {
            on.frame(j as u32, g.view(), &mut used).expect("frame");
        }
        let mut fresh = on.scratch().expect("scratch");
        let a = on.frame(k as u32, f[k].view(), &mut fresh).expect("frame");
        let b = on.frame(k as u32, f[k].view(), &mut used).expect("frame");
        assert!(a.locs.len() > 5, "frame {k}: {} rows", a.locs.len());
        assert_eq!(
            rows(&a),
            rows(&b),
            "frame {k}: rows depend on earlier frames"
        );
    }
}
