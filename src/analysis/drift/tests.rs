//! Tests of drift estimation and blink merging against the simulator's truth.

use super::*;
use crate::analysis::merge::{merge, MergeParams};
use crate::io::table::Localization;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;

fn sim(n: usize, frames: u32, seed: u64) -> SimTable {
    simulate(&SimParams::standard(n, frames, seed)).expect("simulation")
}

#[test]
fn simulator_matches_its_own_truth() {
    let s = sim(20_000, 2000, 1);
    let n = s.rows.len() as f64;
    assert!((n / 20_000.0 - 1.0).abs() < 0.15, "{n} localisations");
    assert_eq!(s.drift.at(0), [0.0, 0.0, 0.0]);
    assert!(s.drift.range_nm()[0] > 60.0 && s.drift.range_nm()[2] > 40.0);
    let mut z2 = [0.0; 3];
    for (k, r) in s.rows.iter().enumerate() {
        assert!(r.uncertainty_xy_nm >= 4.5 && r.uncertainty_xy_nm <= 16.5);
        let ratio = r.uncertainty_z_nm / r.uncertainty_xy_nm;
        assert!((6.0..=6.0 * 1.7).contains(&ratio), "σz / σxy = {ratio}");
        let site = s.sites[s.site[k] as usize];
        let d = s.drift.at(r.frame as usize);
        let e = [
            r.x_nm - site[0] - d[0],
            r.y_nm - site[1] - d[1],
            r.z_nm - site[2] - d[2],
        ];
        let u = [r.uncertainty_x_nm, r.uncertainty_y_nm, r.uncertainty_z_nm];
        for a in 0..3 {
            z2[a] += (e[a] / u[a]).powi(2);
        }
    }
    for v in z2 {
        let rms = (v / n).sqrt();
        assert!((rms - 1.0).abs() < 0.03, "normalised error rms {rms}");
    }
}

#[test]
fn auto_recovers_the_drift_in_3d() {
    let s = sim(30_000, 3000, 2);
    let est = estimate(&s.rows, &DriftParams::default()).expect("estimate");
    assert_eq!(est.drift.n_frames(), 3000);
    assert_eq!(est.drift.at(0), [0.0, 0.0, 0.0]);
    let r = residual_rms_nm(&est.drift, &s.drift);
    assert!(r[0] <= 2.0 && r[1] <= 2.0, "lateral residual {r:?}");
    assert!(r[2] <= 6.0, "axial residual {r:?}");
    // Not a no-op: the drift itself is tens of nm.
    assert!(est.drift.range_nm()[0] > 50.0);
    for a in 0..3 {
        let ratio = est.precision_nm[a] / r[a];
        assert!(
            (0.4..=2.5).contains(&ratio),
            "axis {a}: reported precision {:?} vs residual {r:?}",
            est.precision_nm
        );
    }
    assert!(est.choices.segment_frames_z >= est.choices.segment_frames_xy);
}

#[test]
fn corrected_positions_match_the_sites() {
    let s = sim(30_000, 3000, 3);
    let est = estimate(&s.rows, &DriftParams::default()).expect("estimate");
    let mut rows = s.rows.clone();
    apply(&mut rows, &est.drift).expect("apply");
    // Residual offset after correction is the same for every row: remove its mean and compare with σ.
    let n = rows.len() as f64;
    let mut mean = [0.0; 3];
    for (k, r) in rows.iter().enumerate() {
        let site = s.sites[s.site[k] as usize];
        mean[0] += (r.x_nm - site[0]) / n;
        mean[2] += (r.z_nm - site[2]) / n;
    }
    let mut z2 = [0.0; 3];
    for (k, r) in rows.iter().enumerate() {
        let site = s.sites[s.site[k] as usize];
        z2[0] += ((r.x_nm - site[0] - mean[0]) / r.uncertainty_x_nm).powi(2) / n;
        z2[2] += ((r.z_nm - site[2] - mean[2]) / r.uncertainty_z_nm).powi(2) / n;
    }
    // Without correction the drift (tens of nm) would inflate these far beyond 1.
    assert!(z2[0].sqrt() < 1.1 && z2[2].sqrt() < 1.1, "{z2:?}");
}

#[test]
fn rcc_alone_is_coarser() {
    let s = sim(30_000, 3000, 4);
    let p = DriftParams {
        method: DriftMethod::Rcc,
        ..DriftParams::default()
    };
    let est = estimate(&s.rows, &p).expect("estimate");
    let r = residual_rms_nm(&est.drift, &s.drift);
    assert!(r[0] <= 10.0 && r[1] <= 10.0 && r[2] <= 25.0, "{r:?}");
}

#[test]
fn two_dimensional_tables_get_lateral_drift_only() {
    let mut s = sim(30_000, 3000, 5);
    for r in &mut s.rows {
        r.z_nm = 0.0;
        r.uncertainty_z_nm = f64::NAN;
    }
    let est = estimate(&s.rows, &DriftParams::default()).expect("estimate");
    assert!(est.drift.dz_nm.iter().all(|&v| v == 0.0));
    assert!(!est.choices.z_estimated);
    let r = residual_rms_nm(&est.drift, &s.drift);
    assert!(r[0] <= 2.5 && r[1] <= 2.5, "{r:?}");
}

#[test]
fn sparse_or_structureless_data_is_an_error() {
    let s = sim(150, 2000, 6);
    assert!(matches!(
        estimate(&s.rows, &DriftParams::default()),
        Err(DriftError::TooSparse(_))
    ));
    // Uniform random points: no emitter repeats, so no correlation peak and no estimate.
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let rows: Vec<Localization> = (0..3000u32)
        .map(|i| {
            let mut l = Localization::new(
                i % 1000,
                rng.gen::<f64>() * 20_000.0,
                rng.gen::<f64>() * 20_000.0,
                rng.gen::<f64>() * 400.0 - 200.0,
            );
            l.uncertainty_xy_nm = 10.0;
            l.uncertainty_z_nm = 60.0;
            l
        })
        .collect();
    let r = estimate(&rows, &DriftParams::default());
    assert!(matches!(r, Err(DriftError::TooSparse(_))), "{r:?}");
}

#[test]
fn unusable_tables_are_errors() {
    assert!(matches!(check_rows(&[]), Err(DriftError::Empty)));
    let one = vec![Localization::new(3, 1.0, 2.0, 3.0); 10];
    assert!(matches!(check_rows(&one), Err(DriftError::OneFrame(3))));
    let mut nan = vec![
        Localization::new(0, 1.0, 2.0, 3.0),
        Localization::new(1, 1.0, 2.0, 3.0),
    ];
    nan[1].y_nm = f64::NAN;
    assert!(matches!(
        check_rows(&nan),
        Err(DriftError::NonFinite {
            row: 2,
            column: "y"
        })
    ));
}

#[test]
fn apply_subtracts_the_drift_of_each_frame() {
    let d = Drift {
        dx_nm: vec![0.0, 1.5, -2.0],
        dy_nm: vec![0.0, 3.0, 4.0],
        dz_nm: vec![0.0, -7.0, 8.0],
    };
    let mut rows = vec![
        Localization::new(2, 10.0, 20.0, 30.0),
        Localization::new(1, 0.0, 0.0, 0.0),
    ];
    apply(&mut rows, &d).expect("apply");
    assert_eq!(
        (rows[0].x_nm, rows[0].y_nm, rows[0].z_nm),
        (12.0, 16.0, 22.0)
    );
    assert_eq!(
        (rows[1].x_nm, rows[1].y_nm, rows[1].z_nm),
        (-1.5, -3.0, 7.0)
    );
    let mut late = vec![Localization::new(3, 0.0, 0.0, 0.0)];
    assert!(matches!(
        apply(&mut late, &d),
        Err(DriftError::FrameOutOfRange {
            row: 1,
            frame: 3,
            ..
        })
    ));
}

#[test]
fn drift_csv_round_trips_and_rejects_gaps() {
    let d = Drift {
        dx_nm: vec![0.0, 1.25, -2.5],
        dy_nm: vec![0.0, 3.0, 4.125],
        dz_nm: vec![0.0, -7.5, 8.0],
    };
    let text = write_drift_csv(&d);
    assert!(text.starts_with("frame,dx_nm,dy_nm,dz_nm\n1,0.0000,0.0000,0.0000\n"));
    assert_eq!(parse_drift_csv(&text).expect("parse"), d);
    let gap = "frame,dx_nm,dy_nm,dz_nm\n1,0,0,0\n3,1,1,1\n";
    let e = parse_drift_csv(gap).expect_err("gap");
    assert!(
        e.to_string().contains("frame 3 where 2 was expected"),
        "{e}"
    );
    assert!(parse_drift_csv("frame,dx,dy,dz\n1,0,0,0\n").is_err());
    assert!(parse_drift_csv("frame,dx_nm,dy_nm,dz_nm\n1,0,NaN,0\n").is_err());
    let px = picasso_drift_txt(&d, 100.0);
    assert_eq!(px.lines().nth(1), Some("0.012500 0.030000"));
}

#[test]
fn fiducials_give_their_mean_displacement() {
    let frames = 600u32;
    let truth = DriftTruth::standard(frames).trajectory(frames);
    let beads = [
        [1000.0, 1000.0, 0.0],
        [5000.0, 2000.0, 100.0],
        [3000.0, 6000.0, -100.0],
        [7000.0, 7000.0, 50.0],
    ];
    let sigma = [3.0, 3.0, 15.0];
    let mut rows = Vec::new();
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let mut normal = || rng.sample::<f64, _>(StandardNormal);
    for f in 0..frames {
        let d = truth.at(f as usize);
        for b in &beads {
            let mut l = Localization::new(
                f,
                b[0] + d[0] + sigma[0] * normal(),
                b[1] + d[1] + sigma[1] * normal(),
                b[2] + d[2] + sigma[2] * normal(),
            );
            l.uncertainty_x_nm = sigma[0];
            l.uncertainty_y_nm = sigma[1];
            l.uncertainty_z_nm = sigma[2];
            rows.push(l);
        }
        // A blinking molecule now and then, which must not become a fiducial.
        if f % 7 == 0 {
            rows.push(Localization::new(f, 9000.0, 500.0 + f64::from(f), 0.0));
        }
    }
    let p = DriftParams {
        method: DriftMethod::Fiducial,
        ..DriftParams::default()
    };
    let est = estimate(&rows, &p).expect("fiducial");
    assert_eq!(est.choices.fiducials, 4);
    let r = residual_rms_nm(&est.drift, &truth);
    let ideal = [1.5, 1.5, 7.5]; // σ / √4 beads
    for a in 0..3 {
        assert!(r[a] <= 1.3 * ideal[a], "axis {a}: residual {r:?}");
        assert!(
            (est.precision_nm[a] / ideal[a] - 1.0).abs() < 0.05,
            "{:?}",
            est.precision_nm
        );
    }
    let none = vec![
        Localization::new(0, 0.0, 0.0, 0.0),
        Localization::new(5, 900.0, 0.0, 0.0),
    ];
    assert!(matches!(
        estimate(&none, &p),
        Err(DriftError::NoFiducials(_))
    ));
}

#[test]
fn merging_recovers_events_and_calibrated_positions() {
    let mut p = SimParams::standard(20_000, 2000, 7);
    p.drift.linear_nm = [0.0; 3];
    p.drift.amplitude_nm = [0.0; 3];
    let s = simulate(&p).expect("simulation");
    let m = merge(&s.rows, &MergeParams::default()).expect("merge");
    let ratio = m.rows.len() as f64 / s.n_events as f64;
    assert!(
        (ratio - 1.0).abs() <= 0.05,
        "{} merged for {} true events",
        m.rows.len(),
        s.n_events
    );
    assert_eq!(
        m.n_locs.iter().map(|&n| n as usize).sum::<usize>(),
        s.rows.len()
    );
    assert!(m.n_frames.iter().zip(&m.n_locs).all(|(f, l)| f >= l));
    // The ideal: each true event's precision-weighted mean.
    let n_ev = s.n_events;
    let mut w = vec![[0.0; 3]; n_ev];
    let mut wx = vec![[0.0; 3]; n_ev];
    let mut site_of_event = vec![0usize; n_ev];
    for (k, r) in s.rows.iter().enumerate() {
        let e = s.event[k] as usize;
        site_of_event[e] = s.site[k] as usize;
        let pos = [r.x_nm, r.y_nm, r.z_nm];
        let u = [r.uncertainty_x_nm, r.uncertainty_y_nm, r.uncertainty_z_nm];
        for a in 0..3 {
            w[e][a] += 1.0 / (u[a] * u[a]);
            wx[e][a] += pos[a] / (u[a] * u[a]);
        }
    }
    let mut ideal = [0.0; 3];
    for e in 0..n_ev {
        let site = s.sites[site_of_event[e]];
        for a in 0..3 {
            ideal[a] += (wx[e][a] / w[e][a] - site[a]).powi(2) / n_ev as f64;
        }
    }
    // Merged events against the site of their first localisation.
    let mut first_member = vec![usize::MAX; m.rows.len()];
    for (k, &e) in m.event_of.iter().enumerate() {
        if first_member[e as usize] == usize::MAX {
            first_member[e as usize] = k;
        }
    }
    let (mut err, mut z2) = ([0.0; 3], [0.0; 3]);
    let nm = m.rows.len() as f64;
    for (e, r) in m.rows.iter().enumerate() {
        let site = s.sites[s.site[first_member[e]] as usize];
        let pos = [r.x_nm, r.y_nm, r.z_nm];
        let u = [r.uncertainty_x_nm, r.uncertainty_y_nm, r.uncertainty_z_nm];
        for a in 0..3 {
            err[a] += (pos[a] - site[a]).powi(2) / nm;
            z2[a] += ((pos[a] - site[a]) / u[a]).powi(2) / nm;
        }
    }
    for a in 0..3 {
        let q = (err[a] / ideal[a]).sqrt();
        assert!(
            q <= 1.15,
            "axis {a}: merged rms {} vs ideal {}",
            err[a].sqrt(),
            ideal[a].sqrt()
        );
        let c = z2[a].sqrt();
        assert!(
            (0.8..=1.25).contains(&c),
            "axis {a}: rms error/uncertainty {c}"
        );
    }
}
