//! How a blink merge compares with a simulation's truth: the event count, the rms error of the merged
//! positions against the binding sites next to that of the ideal (each true event's precision-weighted
//! mean), and the calibration of the merged uncertainties (rms of error / uncertainty per axis).

use serde::{Deserialize, Serialize};

use super::SimTable;
use crate::analysis::merge::Merged;

/// Merge scores against a simulation's truth.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MergeScores {
    /// Binding events in the simulation.
    pub true_events: usize,
    /// Merged events.
    pub merged_events: usize,
    /// rms error of the merged positions against their sites, x, y, z (nm).
    pub rms_nm: [f64; 3],
    /// rms error of the ideal merge (each true event's precision-weighted mean), x, y, z (nm).
    pub ideal_rms_nm: [f64; 3],
    /// rms of (merged − site) / merged uncertainty, x, y, z (1 = calibrated).
    pub calibration: [f64; 3],
}

/// Scores `merged`, the merge of `sim.rows` with the drift already removed (module docs). A merged event
/// is compared with the site of its first localisation.
pub fn merge_scores(sim: &SimTable, merged: &Merged) -> MergeScores {
    let n_ev = sim.n_events;
    let mut w = vec![[0.0; 3]; n_ev];
    let mut wx = vec![[0.0; 3]; n_ev];
    let mut site_of_event = vec![0usize; n_ev];
    for (k, r) in sim.rows.iter().enumerate() {
        let e = sim.event[k] as usize;
        site_of_event[e] = sim.site[k] as usize;
        let pos = [r.x_nm, r.y_nm, r.z_nm];
        let u = [r.uncertainty_x_nm, r.uncertainty_y_nm, r.uncertainty_z_nm];
        for a in 0..3 {
            w[e][a] += 1.0 / (u[a] * u[a]);
            wx[e][a] += pos[a] / (u[a] * u[a]);
        }
    }
    let mut ideal = [0.0; 3];
    let mut n_ideal = 0usize;
    for e in 0..n_ev {
        if w[e][0] == 0.0 {
            continue;
        }
        n_ideal += 1;
        let site = sim.sites[site_of_event[e]];
        for a in 0..3 {
            ideal[a] += (wx[e][a] / w[e][a] - site[a]).powi(2);
        }
    }
    let mut first_member = vec![usize::MAX; merged.rows.len()];
    for (k, &e) in merged.event_of.iter().enumerate() {
        if first_member[e as usize] == usize::MAX {
            first_member[e as usize] = k;
        }
    }
    let (mut err, mut z2) = ([0.0; 3], [0.0; 3]);
    for (e, r) in merged.rows.iter().enumerate() {
        let site = sim.sites[sim.site[first_member[e]] as usize];
        let pos = [r.x_nm, r.y_nm, r.z_nm];
        let u = [r.uncertainty_x_nm, r.uncertainty_y_nm, r.uncertainty_z_nm];
        for a in 0..3 {
            err[a] += (pos[a] - site[a]).powi(2);
            z2[a] += ((pos[a] - site[a]) / u[a]).powi(2);
        }
    }
    let nm = merged.rows.len().max(1) as f64;
    let ni = n_ideal.max(1) as f64;
    MergeScores {
        true_events: n_ideal,
        merged_events: merged.rows.len(),
        rms_nm: err.map(|v| (v / nm).sqrt()),
        ideal_rms_nm: ideal.map(|v| (v / ni).sqrt()),
        calibration: z2.map(|v| (v / nm).sqrt()),
    }
}
