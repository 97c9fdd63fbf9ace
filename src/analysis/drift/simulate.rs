//! A table-level simulator of a drifting DNA-PAINT-like acquisition, with ground truth.
//!
//! - **Structures**: `n_sites / sites_per_structure` structures at uniform random positions in a square
//!   field (`field_nm`, or a side chosen for 4 structures per µm²) and a z range; each holds
//!   `sites_per_structure` binding sites on a sphere of radius `structure_radius_nm` (3D), at least
//!   `min_site_separation_nm` apart.
//! - **Blinking**: each site alternates dark times (exponential, mean `mean_dark_frames`) and binding
//!   events (geometric, mean `mean_on_frames` ≥ 1 frame); one localisation per frame of an event. The
//!   number of sites is chosen so that the expected number of localisations is `n_localizations`.
//! - **Uncertainties**: each event has a lateral precision drawn log-uniformly in `sigma_xy_nm` (from its
//!   photon count, `N = 2000 · (10 nm / σ)²`), jittered ±10 % per frame; the axial one is
//!   `σz = σxy · axial_factor · (1 + 0.5 (z − z_mid)² / (half range)²)`, CKM-like (z 5–8× worse).
//!   Noise is Gaussian with exactly the reported σ per axis (the uncertainties are calibrated).
//! - **Drift**: `d_a(t) = linear_a · t / (T − 1) + A_a (sin(2π t / P_a + φ_a) − sin φ_a)` per axis, so
//!   `d(0) = 0`; measured = site + drift(frame) + noise.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Exp, StandardNormal};
use serde::{Deserialize, Serialize};

use super::{Drift, DriftError};
use crate::io::table::Localization;

/// The known drift of a simulation (per axis: linear part over the movie, sinusoid amplitude, period,
/// phase).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DriftTruth {
    /// Drift accumulated linearly from the first to the last frame, x, y, z (nm).
    pub linear_nm: [f64; 3],
    /// Sinusoid amplitudes x, y, z (nm).
    pub amplitude_nm: [f64; 3],
    /// Sinusoid periods x, y, z (frames).
    pub period_frames: [f64; 3],
    /// Sinusoid phases x, y, z (rad).
    pub phase_rad: [f64; 3],
}

impl DriftTruth {
    /// The test trajectory for a movie of `n_frames`: ±60 nm sinusoids in x, y and ±40 nm in z
    /// with periods of about half the movie, plus 80, −50 and 30 nm of linear drift.
    pub fn standard(n_frames: u32) -> Self {
        let t = f64::from(n_frames.max(2));
        Self {
            linear_nm: [80.0, -50.0, 30.0],
            amplitude_nm: [60.0, 60.0, 40.0],
            period_frames: [t / 1.6, t / 2.3, t / 1.9],
            phase_rad: [0.3, 1.1, 2.0],
        }
    }

    /// The trajectory over `n_frames` frames.
    pub fn trajectory(&self, n_frames: u32) -> Drift {
        let n = n_frames as usize;
        let span = (f64::from(n_frames) - 1.0).max(1.0);
        let mut d = Drift::zeros(n);
        for (a, v) in [&mut d.dx_nm, &mut d.dy_nm, &mut d.dz_nm]
            .into_iter()
            .enumerate()
        {
            for (f, x) in v.iter_mut().enumerate() {
                let t = f as f64;
                let w = std::f64::consts::TAU / self.period_frames[a].max(1.0);
                *x = self.linear_nm[a] * t / span
                    + self.amplitude_nm[a]
                        * ((w * t + self.phase_rad[a]).sin() - self.phase_rad[a].sin());
            }
        }
        d
    }
}

/// Parameters of [`simulate`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SimParams {
    /// Frames of the movie.
    pub n_frames: u32,
    /// Expected number of localisations (sets the number of sites).
    pub n_localizations: usize,
    /// Side of the square field (nm); `None` = chosen for 4 structures per µm².
    pub field_nm: Option<f64>,
    /// z range of the structures' centres (nm).
    pub z_range_nm: [f64; 2],
    /// Binding sites per structure.
    pub sites_per_structure: usize,
    /// Radius of the sphere the sites of a structure lie on (nm).
    pub structure_radius_nm: f64,
    /// Smallest distance between two sites of one structure (nm).
    pub min_site_separation_nm: f64,
    /// Mean binding-event length (frames, ≥ 1).
    pub mean_on_frames: f64,
    /// Mean dark time between events (frames).
    pub mean_dark_frames: f64,
    /// Range of the lateral precision per event (nm).
    pub sigma_xy_nm: [f64; 2],
    /// Axial / lateral precision ratio at the middle of the z range.
    pub axial_factor: f64,
    /// The drift.
    pub drift: DriftTruth,
    /// Random seed.
    pub seed: u64,
}

impl SimParams {
    /// The test conditions: `n_localizations` over `n_frames`, lateral precision 5–15 nm, axial
    /// 40–120 nm, standard drift.
    pub fn standard(n_localizations: usize, n_frames: u32, seed: u64) -> Self {
        Self {
            n_frames,
            n_localizations,
            field_nm: None,
            z_range_nm: [-300.0, 300.0],
            sites_per_structure: 8,
            structure_radius_nm: 50.0,
            min_site_separation_nm: 35.0,
            mean_on_frames: 3.0,
            mean_dark_frames: f64::from(n_frames) / 8.0,
            sigma_xy_nm: [5.0, 15.0],
            axial_factor: 6.0,
            drift: DriftTruth::standard(n_frames),
            seed,
        }
    }
}

/// A simulated table with its truth.
#[derive(Debug, Clone)]
pub struct SimTable {
    /// Localisations sorted by frame (0-based), drifted and noisy, with uncertainties and photons.
    pub rows: Vec<Localization>,
    /// The binding site of each row (index into `sites`).
    pub site: Vec<u32>,
    /// The binding event of each row (0, 1, 2, … over the whole table).
    pub event: Vec<u32>,
    /// True site positions x, y, z (nm).
    pub sites: Vec<[f64; 3]>,
    /// The true drift per frame.
    pub drift: Drift,
    /// Number of binding events.
    pub n_events: usize,
}

/// Simulates a drifting acquisition (module docs).
///
/// # Errors
/// [`DriftError::InvalidParameter`] for out-of-range parameters.
pub fn simulate(p: &SimParams) -> Result<SimTable, DriftError> {
    let bad = |name: &'static str, reason: &str| DriftError::InvalidParameter {
        name,
        reason: reason.into(),
    };
    if p.n_frames < 2 {
        return Err(bad("n_frames", "must be ≥ 2"));
    }
    if !(p.mean_on_frames >= 1.0 && p.mean_dark_frames > 0.0) {
        return Err(bad(
            "mean_on_frames",
            "must be ≥ 1 (and mean_dark_frames > 0)",
        ));
    }
    if !(p.sigma_xy_nm[0] > 0.0 && p.sigma_xy_nm[1] >= p.sigma_xy_nm[0] && p.axial_factor > 0.0) {
        return Err(bad("sigma_xy_nm", "must be 0 < lo ≤ hi, axial_factor > 0"));
    }
    if p.sites_per_structure == 0 {
        return Err(bad("sites_per_structure", "must be ≥ 1"));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(p.seed);
    let duty = p.mean_on_frames / (p.mean_on_frames + p.mean_dark_frames);
    let per_site = duty * f64::from(p.n_frames);
    let n_sites = ((p.n_localizations as f64 / per_site).round() as usize).max(1);
    let n_struct = n_sites.div_ceil(p.sites_per_structure);
    let field = p
        .field_nm
        .unwrap_or_else(|| (n_struct as f64 / 4.0).sqrt() * 1000.0)
        .max(4.0 * p.structure_radius_nm);
    let [z0, z1] = p.z_range_nm;
    let (z_mid, z_half) = ((z0 + z1) / 2.0, ((z1 - z0) / 2.0).abs().max(1.0));

    let mut sites = Vec::with_capacity(n_sites);
    'structures: for _ in 0..n_struct {
        let c = [
            rng.gen::<f64>() * field,
            rng.gen::<f64>() * field,
            z0 + rng.gen::<f64>() * (z1 - z0),
        ];
        let mut mine: Vec<[f64; 3]> = Vec::new();
        let mut tries = 0;
        while mine.len() < p.sites_per_structure {
            if sites.len() + mine.len() >= n_sites {
                sites.extend(mine);
                break 'structures;
            }
            let v: [f64; 3] = std::array::from_fn(|_| rng.sample::<f64, _>(StandardNormal));
            let norm = (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt().max(1e-12);
            let s: [f64; 3] = std::array::from_fn(|k| c[k] + p.structure_radius_nm * v[k] / norm);
            tries += 1;
            let far = mine.iter().all(|m| {
                (0..3).map(|k| (m[k] - s[k]).powi(2)).sum::<f64>()
                    >= p.min_site_separation_nm.powi(2)
            });
            if far || tries > 200 {
                mine.push(s);
            }
        }
        sites.extend(mine);
    }

    let drift = p.drift.trajectory(p.n_frames);
    let dark =
        Exp::new(1.0 / p.mean_dark_frames).map_err(|_| bad("mean_dark_frames", "invalid"))?;
    let p_end = 1.0 / p.mean_on_frames;
    let (ls0, ls1) = (p.sigma_xy_nm[0].ln(), p.sigma_xy_nm[1].ln());
    let mut rows = Vec::with_capacity(p.n_localizations + p.n_localizations / 8);
    let mut site_of = Vec::with_capacity(rows.capacity());
    let mut event_of = Vec::with_capacity(rows.capacity());
    let mut n_events = 0u32;
    let t_end = f64::from(p.n_frames);
    for (si, s) in sites.iter().enumerate() {
        // Start in the stationary state: on with probability `duty`.
        let mut t = if rng.gen::<f64>() < duty {
            0.0
        } else {
            dark.sample(&mut rng)
        };
        while t < t_end {
            let start = t.floor() as u32;
            let sig_event = (ls0 + rng.gen::<f64>() * (ls1 - ls0)).exp();
            let mut f = start;
            loop {
                if f >= p.n_frames {
                    break;
                }
                let sxy = sig_event * (0.9 + 0.2 * rng.gen::<f64>());
                let rel = (s[2] - z_mid) / z_half;
                let sz = sxy * p.axial_factor * (1.0 + 0.5 * rel * rel);
                let d = drift.at(f as usize);
                let n = |rng: &mut ChaCha8Rng| rng.sample::<f64, _>(StandardNormal);
                let mut loc = Localization::new(
                    f,
                    s[0] + d[0] + sxy * n(&mut rng),
                    s[1] + d[1] + sxy * n(&mut rng),
                    s[2] + d[2] + sz * n(&mut rng),
                );
                loc.uncertainty_x_nm = sxy;
                loc.uncertainty_y_nm = sxy;
                loc.uncertainty_xy_nm = sxy;
                loc.uncertainty_z_nm = sz;
                loc.intensity = 2000.0 * (10.0 / sxy).powi(2);
                loc.offset = 5.0;
                loc.bkgstd = 2.3;
                rows.push(loc);
                site_of.push(si as u32);
                event_of.push(n_events);
                f += 1;
                if rng.gen::<f64>() < p_end {
                    break;
                }
            }
            n_events += 1;
            // At least one dark frame between two events of a site.
            t = f64::from(f) + 1.0 + dark.sample(&mut rng);
        }
    }
    let mut order: Vec<usize> = (0..rows.len()).collect();
    order.sort_by_key(|&i| (rows[i].frame, i));
    Ok(SimTable {
        rows: order.iter().map(|&i| rows[i].clone()).collect(),
        site: order.iter().map(|&i| site_of[i]).collect(),
        event: order.iter().map(|&i| event_of[i]).collect(),
        sites,
        drift,
        n_events: n_events as usize,
    })
}
