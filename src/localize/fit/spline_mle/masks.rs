//! The pixel masks of the fit: per channel, depth and signal-to-background level, the spline sample box's
//! pixels with the most Fisher information about (x, y, z), precomputed when the fitter is planned.

use crate::profile::spline::{PsfWindow, SplineModel, SplineScratch};

/// Signal-to-background levels `β = b / N_c` (background per pixel over the channel's photons) of the
/// pixel masks; a fit takes the level nearest (in log) to its window's estimate.
pub(super) const MASK_BETAS: [f64; 5] = [1e-5, 1e-4, 1e-3, 1e-2, 1e-1];

/// Gaps of at most this many pixels between two selected runs of a row are filled (one run is cheaper
/// than two short ones).
pub(super) const MASK_GAP_PX: i32 = 3;

/// Most template planes per channel.
pub(super) const MASK_PLANES: usize = 64;

/// Precomputed pixel masks: per channel, template depth and β level, the `mask_pixels` pixels of the
/// spline's sample box with the largest Fisher information about (x, y, z) for an emitter at the box's
/// reference point, as row runs `(row, c0, c1)` in sample coordinates.
#[derive(Debug, Clone)]
pub(super) struct MaskTemplates {
    pub(super) z0_nm: f64,
    pub(super) dz_nm: f64,
    pub(super) planes: usize,
    pub(super) runs: [Vec<Vec<(i32, i32, i32)>>; 2],
}

impl MaskTemplates {
    /// Build the masks of `k` pixels per channel.
    pub(super) fn build(model: &SplineModel, k: usize) -> Self {
        let (za, zb) = {
            let (a0, a1) = model.psf[0].z_range_nm();
            let (b0, b1) = model.psf[1].z_range_nm();
            (a0.max(b0), a1.min(b1))
        };
        let nz = model.psf[0].planes().clamp(2, MASK_PLANES);
        let dz = ((zb - za) / (nz - 1) as f64).max(1e-9);
        // Depths in parallel (this is most of a localiser's set-up time); each returns its
        // `MASK_BETAS.len()` masks, collected in depth order.
        let runs: [Vec<Vec<(i32, i32, i32)>>; 2] = std::array::from_fn(|c| {
            use rayon::prelude::*;
            let psf = &model.psf[c];
            let (nx, ny) = psf.window_px();
            let (oy, ox) = psf.origin_px();
            let per_depth: Vec<Vec<Vec<(i32, i32, i32)>>> = (0..nz)
                .into_par_iter()
                .map_init(
                    || {
                        let score: Vec<(f64, u32)> = Vec::new();
                        let sel: Vec<u32> = Vec::new();
                        (PsfWindow::default(), SplineScratch::default(), score, sel)
                    },
                    |(win, sc, score, sel), i| {
                        let z = za + i as f64 * dz;
                        // Pixel (r, q) of this window sits at sample (r, q).
                        psf.eval_window(ox, oy, z, 0, 0, nx, ny, win, sc);
                        MASK_BETAS
                            .iter()
                            .map(|&beta| Self::mask(win, nx, ny, beta, k, score, sel))
                            .collect()
                    },
                )
                .collect();
            per_depth.into_iter().flatten().collect()
        });
        Self {
            z0_nm: za,
            dz_nm: dz,
            planes: nz,
            runs,
        }
    }

    /// The runs `(row, first col, end col)` of the `k` pixels of the `nx × ny` model window `win` with the
    /// largest Fisher-information score at background level `beta`.
    pub(super) fn mask(
        win: &PsfWindow,
        nx: usize,
        ny: usize,
        beta: f64,
        k: usize,
        score: &mut Vec<(f64, u32)>,
        sel: &mut Vec<u32>,
    ) -> Vec<(i32, i32, i32)> {
        let w = |i: usize| 1.0 / (f64::from(win.v[i]) + beta);
        let norm = |d: &[f32]| {
            let t: f64 = (0..d.len())
                .map(|i| f64::from(d[i]) * f64::from(d[i]) * w(i))
                .sum();
            if t > 0.0 {
                1.0 / t
            } else {
                0.0
            }
        };
        let (nx_, ny_, nz_) = (norm(&win.dx), norm(&win.dy), norm(&win.dz));
        score.clear();
        score.extend((0..nx * ny).map(|i| {
            let sq = |d: &[f32]| f64::from(d[i]) * f64::from(d[i]);
            let g = nx_ * sq(&win.dx) + ny_ * sq(&win.dy) + nz_ * sq(&win.dz);
            (g * w(i), i as u32)
        }));
        let kk = k.min(score.len());
        if kk < score.len() {
            score.select_nth_unstable_by(kk, |a, b| b.0.total_cmp(&a.0));
        }
        sel.clear();
        sel.extend(score[..kk].iter().map(|t| t.1));
        sel.sort_unstable();
        let mut rr: Vec<(i32, i32, i32)> = Vec::new();
        for &p in sel.iter() {
            let (r, q) = ((p as usize / nx) as i32, (p as usize % nx) as i32);
            match rr.last_mut() {
                Some(last) if last.0 == r && q - last.2 <= MASK_GAP_PX => last.2 = q + 1,
                _ => rr.push((r, q, q + 1)),
            }
        }
        rr
    }

    /// Runs of channel `c` at depth `z` and level `beta`.
    pub(super) fn at(&self, c: usize, z: f64, beta: f64) -> &[(i32, i32, i32)] {
        let k = ((z - self.z0_nm) / self.dz_nm)
            .round()
            .clamp(0.0, (self.planes - 1) as f64) as usize;
        let lb = beta.max(1e-12).log10();
        let mut best = (0, f64::INFINITY);
        for (j, &b) in MASK_BETAS.iter().enumerate() {
            let d = (lb - b.log10()).abs();
            if d < best.1 {
                best = (j, d);
            }
        }
        &self.runs[c][k * MASK_BETAS.len() + best.0]
    }
}
