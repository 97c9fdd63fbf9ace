//! The steps of one frame ([`Localizer::frame`]): photoelectrons, deconvolution, detection, pairing, the
//! Gaussian estimates and their rows, and the spline MLE's refinement.

use ndarray::ArrayView2;

use super::joint::{added_row_ok, duplicate_of, JointSource};
use super::{FrameResult, FrameStats, LocalizeError, LocalizeScratch, Localizer};
use crate::io::table::Localization;
use crate::localize::detect::{Candidate, DetectParams};
use crate::localize::fit::FitStatus;

impl Localizer {
    /// Localise one frame (ADU, full frame, rows = y); `frame` is the 0-based frame number: photoelectrons,
    /// then per channel deconvolution and detection, pairing, the Gaussian estimate of every pair and its
    /// row, and with the spline MLE the refinement of those rows.
    ///
    /// # Errors
    /// A frame whose size does not match the calibration, or non-finite pixels.
    pub fn frame(
        &self,
        frame: u32,
        adu: ArrayView2<f32>,
        s: &mut LocalizeScratch,
    ) -> Result<FrameResult, LocalizeError> {
        self.photoelectrons(frame, adu, s)?;
        let mut stats = FrameStats {
            frames: 1,
            ..FrameStats::default()
        };
        let border = self.fit_window / 2 + 1;
        let mut found = Detected::default();
        for c in 0..2 {
            self.deconvolve(c, s)?;
            self.detect(c, border, &mut found, s);
            stats.detections[c] = s.cands[c].len();
        }
        let mut pairs = self.pair_detections(&found, border, s, &mut stats)?;
        let mut locs = self.estimate(frame, &pairs, found.noise, s, &mut stats);
        if let Some(m) = &self.mle {
            self.refine(
                m,
                frame,
                border,
                found.noise,
                &mut pairs,
                &mut locs,
                s,
                &mut stats,
            )?;
        }
        s.shape.clear();
        stats.z_clamped += locs.iter().filter(|l| l.status == 5).count();
        stats.localizations = locs.len();
        Ok(FrameResult { locs, stats })
    }

    /// Check the frame against the calibration and convert it to photoelectrons (`s.electrons`).
    fn photoelectrons(
        &self,
        frame: u32,
        adu: ArrayView2<f32>,
        s: &mut LocalizeScratch,
    ) -> Result<(), LocalizeError> {
        let (fw, fh) = self.frame_size();
        if adu.dim() != (fh, fw) {
            return Err(LocalizeError::Input(format!(
                "frame {} is {}×{} px but the calibration is for {fw}×{fh} px",
                frame + 1,
                adu.ncols(),
                adu.nrows()
            )));
        }
        if adu.iter().any(|v| !v.is_finite()) {
            return Err(LocalizeError::Input(format!(
                "frame {} has non-finite pixel values",
                frame + 1
            )));
        }
        self.camera
            .to_photoelectrons_into(adu, s.electrons.view_mut())
            .map_err(|e| LocalizeError::Input(format!("camera: {e}")))
    }

    /// Channel `c`'s region of the frame (`s.chan[c]`, e⁻), its deconvolution (`s.decon[c]`) and, with a
    /// separate detection NSR, its detection image (`s.det[c]`).
    fn deconvolve(&self, c: usize, s: &mut LocalizeScratch) -> Result<(), LocalizeError> {
        let r = self.rects[c];
        s.chan[c].assign(
            &s.electrons
                .slice(ndarray::s![r.y..r.y + r.height, r.x..r.x + r.width]),
        );
        s.wiener[c]
            .apply_into(s.chan[c].view(), s.decon[c].view_mut())
            .map_err(|e| LocalizeError::Input(format!("deconvolution: {e}")))?;
        if self.separate_detection() {
            s.wiener_det[c]
                .apply_into(s.chan[c].view(), s.det[c].view_mut())
                .map_err(|e| LocalizeError::Input(format!("deconvolution: {e}")))?;
        }
        Ok(())
    }

    /// Channel `c`'s detections (`s.cands[c]`): candidates of the detection image, those below the local
    /// noise and the side lobes of brighter ones dropped; the noise levels into `found`.
    fn detect(&self, c: usize, border: usize, found: &mut Detected, s: &mut LocalizeScratch) {
        let separate = self.separate_detection();
        let dp = DetectParams {
            threshold_sigma: self.params.threshold_sigma,
            min_separation_px: 3,
            centroid_radius_px: 2,
            border_px: border,
            min_noise: (self.det_kernel[c].gain
                * (self.read_var_e2.max(self.params.min_variance_e2)))
            .sqrt(),
        };
        let mut v = std::mem::take(&mut s.cands[c]);
        let img = if separate { &s.det[c] } else { &s.decon[c] };
        s.detector.candidates_into(img.view(), &dp, &mut v);
        if self.joint_on_frame() {
            found.det_bg_noise[c] = match v.first() {
                Some(d) => (d.background, d.noise),
                None => {
                    let (b, n) = s.detector.background_noise(img.view());
                    (b, n.max(dp.min_noise as f32))
                }
            };
        }
        self.drop_below_local_noise(c, &s.chan[c], &mut v);
        self.drop_ghosts(c, &mut v);
        found.noise[c] = if separate {
            s.detector.background_noise(s.decon[c].view()).1
        } else {
            v.first().map_or(0.0, |c| c.noise)
        };
        s.cands[c] = v;
    }

    /// The frame's pairs `(channel-1 index, channel-2 index, joint depth)`: mutual-best pairs along the
    /// disparity segment, then (joint detection on the frame) those of the joint statistic.
    fn pair_detections(
        &self,
        found: &Detected,
        border: usize,
        s: &mut LocalizeScratch,
        stats: &mut FrameStats,
    ) -> Result<Vec<(usize, usize, Option<usize>)>, LocalizeError> {
        let mut pairs: Vec<(usize, usize, Option<usize>)> = self
            .pair(&s.cands[0], &s.cands[1])
            .into_iter()
            .map(|(a, b)| (a, b, None))
            .collect();
        stats.pairs = pairs.len();
        stats.unpaired = [
            s.cands[0].len() - pairs.len(),
            s.cands[1].len() - pairs.len(),
        ];
        // With residual detection the joint statistic runs on the residual instead (after the first fits).
        if let Some(j) = self.joint.as_ref().filter(|_| self.joint_on_frame()) {
            let before = pairs.len();
            self.joint_pairs(
                j,
                JointSource::Detection,
                found.det_bg_noise,
                border,
                &mut pairs,
                s,
            )?;
            stats.joint_pairs = pairs.len() - before;
        }
        Ok(pairs)
    }

    /// The Gaussian estimate of every pair (both channels fitted, converted to a row; `s.shape` the width
    /// test of each row). Without the spline MLE the rows failing the width test are dropped; with it, a
    /// joint pair whose Gaussian fits fail still gets a row, from the detection's positions.
    fn estimate(
        &self,
        frame: u32,
        pairs: &[(usize, usize, Option<usize>)],
        noise: [f32; 2],
        s: &mut LocalizeScratch,
        stats: &mut FrameStats,
    ) -> Vec<Localization> {
        let mut locs = Vec::with_capacity(pairs.len());
        for &(a, b, joint) in pairs {
            let f1 = self.fit(
                0,
                (s.cands[0][a].x_px, s.cands[0][a].y_px),
                noise[0] as f64,
                s,
            );
            let f2 = self.fit(
                1,
                (s.cands[1][b].x_px, s.cands[1][b].y_px),
                noise[1] as f64,
                s,
            );
            let worst = match (f1, f2) {
                (Ok(x), Ok(y)) => {
                    if x.status == FitStatus::MaxIterations || y.status == FitStatus::MaxIterations
                    {
                        FitStatus::MaxIterations
                    } else {
                        FitStatus::Converged
                    }
                }
                (Err(e), _) | (_, Err(e)) => e,
            };
            stats.fits_by_status[worst.code() as usize] += 1;
            // A joint pair whose Gaussian fits fail still goes to the spline MLE, from the detection's
            // positions (its widths judged by the MLE's significance and fit, not by the width test).
            let (f1, f2, fitted) = match (f1, f2, joint, &self.mle) {
                (Ok(f1), Ok(f2), _, _) => (f1, f2, true),
                (f1, f2, Some(k), Some(_)) => {
                    stats.joint_unfitted += 1;
                    let z = self.joint.as_ref().map_or(0.0, |j| j.z_nm[k]);
                    let f1 = f1.unwrap_or_else(|_| self.unfitted(0, &s.cands[0][a], z));
                    let f2 = f2.unwrap_or_else(|_| self.unfitted(1, &s.cands[1][b], z));
                    (f1, f2, false)
                }
                _ => continue,
            };
            let bkgstd = 0.5 * (noise[0] + noise[1]) as f64;
            let l = self.assemble(frame, &f1, &f2, bkgstd);
            let shape = fitted && self.shape_ok(l.z_nm, &f1, &f2);
            if self.mle.is_none() && !shape {
                stats.rejected_shape += 1;
                continue;
            }
            s.shape.push(shape);
            locs.push(l);
        }
        locs
    }

    /// The spline MLE's refinement of the frame's rows (`locs`, aligned with `s.shape`): the rows refined,
    /// residual detection, the neighbour-aware refits, and the rows judged by their significance and fit.
    #[allow(clippy::too_many_arguments)]
    fn refine(
        &self,
        m: &crate::localize::fit::spline_mle::JointFitter<
            crate::localize::fit::spline_mle::ProfileGeometry,
        >,
        frame: u32,
        border: usize,
        noise: [f32; 2],
        pairs: &mut Vec<(usize, usize, Option<usize>)>,
        locs: &mut Vec<Localization>,
        s: &mut LocalizeScratch,
        stats: &mut FrameStats,
    ) -> Result<(), LocalizeError> {
        let zoff = if self.params.z_relative_to_focus {
            self.focus_z
        } else {
            0.0
        };
        // The Gaussian width test alone rejects many faint true emitters whose Gaussian widths are noisy,
        // so a pair failing it is kept when the MLE explains its windows as a single emitter: before the
        // neighbour-aware refits it must be significant (`min_llr`; its goodness of fit is not judged
        // yet, unmodelled neighbours inflate it) and is refitted tentatively — never a neighbour of the
        // others, which a spurious row would corrupt — and after them `gof_z ≤ shape_gof_z`. A Gaussian
        // row kept because its MLE failed (status 8) must pass the width test.
        let o = &self.params.mle;
        let shapes = std::mem::take(&mut s.shape);
        let mut kept_shape = std::mem::take(&mut s.kept_shape);
        kept_shape.clear();

        let (mut bad_shape, mut bad_llr) = (0, 0);
        // (`res_kernel` exists only with joint detection.)
        let with_model = self.res_kernel.is_some();
        m.begin_frame(
            locs,
            &s.chan,
            [self.read_var_e2; 2],
            zoff,
            with_model,
            |i, l, f| {
                if shapes[i] {
                    kept_shape.push(true);
                    Some(true)
                } else if l.status != 8 && f.llr >= o.min_llr {
                    kept_shape.push(false);
                    Some(false)
                } else {
                    bad_shape += 1;
                    None
                }
            },
            &mut s.mle,
        );
        // Residual detection adds rows (after these, in `locs` and in the frame's rows) before the
        // neighbour-aware refits, which then refit every row with all the others known.
        let first_added = locs.len();
        if let (Some(j), true) = (&self.joint, with_model) {
            let tried = self.residual_pass(m, j, frame, zoff, border, noise, pairs, locs, s);
            match tried {
                Ok(n) => stats.residual[0] += n,
                Err(e) => {
                    m.clear_model(&s.chan, &mut s.mle);
                    return Err(e);
                }
            }
        }
        let refits = m.neighbour_refits(locs, &s.chan, [self.read_var_e2; 2], zoff, &mut s.mle);
        // Then every MLE row must be significant (`min_llr`: side lobes and ghosts of bright neighbours,
        // which the neighbour-aware refit explains, fall below it), and a pair failing the width test
        // must fit well; an added row must pass that too and lie inside the calibrated range.
        let fits = s.mle.last_fits();
        // An added row that the refits moved onto another row's emitter.
        let mut dup = std::mem::take(&mut s.duplicate);
        dup.clear();
        let pix = self.profile.setup.pixel_size_nm;
        dup.extend((first_added..locs.len()).map(|i| duplicate_of(&locs[i], &locs[..i], pix)));
        let mut k = 0;
        let (mut gn, mut gs, mut gq) = (0usize, 0.0f64, 0.0f64);
        let (mut sn, mut ss, mut sq) = (0usize, 0.0f64, 0.0f64);
        let mut added_kept = 0;
        locs.retain(|l| {
            let f = &fits[k];
            let (added, shape) = (
                k >= first_added,
                kept_shape.get(k).copied().unwrap_or(false),
            );
            k += 1;
            let keep = if added {
                let ok = added_row_ok(l, f, o) && !dup[k - 1 - first_added];
                added_kept += usize::from(ok);
                ok
            } else if l.status == 8 {
                true
            } else if f.llr < o.min_llr {
                bad_llr += 1;
                false
            } else if !shape && (f.gof_z.is_nan() || f.gof_z > o.shape_gof_z) {
                bad_shape += 1;
                false
            } else {
                true
            };
            if !keep {
                false
            } else if l.status == 8 {
                true
            } else {
                // Rows failing the width test are kept only with a small gof_z: they would bias the
                // dataset's mean downwards, so only the others enter the model check.
                if f.gof_z.is_finite() && shape {
                    gn += 1;
                    gs += f.gof_z;
                    gq += f.gof_z * f.gof_z;
                    if f.shape_z.is_finite() {
                        sn += 1;
                        ss += f.shape_z;
                        sq += f.shape_z * f.shape_z;
                    }
                }
                true
            }
        });
        s.duplicate = dup;
        stats.residual[1] += added_kept;
        stats.gof_n += gn;
        stats.gof_sum += gs;
        stats.gof_sum_sq += gq;
        stats.shape_n += sn;
        stats.shape_sum += ss;
        stats.shape_sum_sq += sq;
        s.shape = shapes;
        s.kept_shape = kept_shape;
        stats.rejected_shape += bad_shape;
        stats.rejected_significance += bad_llr;
        stats.neighbour_refits[0] += refits[0];
        stats.neighbour_refits[1] += refits[1];
        Ok(())
    }

    /// Mutual-best pairs (indices) by distance from the disparity segment.
    pub(super) fn pair(&self, a: &[Candidate], b: &[Candidate]) -> Vec<(usize, usize)> {
        let p = self.pixel_nm;
        let (u0, u1) = self.u;
        let (dlo, dhi) = (
            self.d_range.0.min(self.d_range.1) - self.params.pair_margin_nm,
            self.d_range.0.max(self.d_range.1) + self.params.pair_margin_nm,
        );
        let mut cand: Vec<(f64, usize, usize)> = Vec::new();
        for (i, ca) in a.iter().enumerate() {
            let m = self.map.apply(ca.x_px, ca.y_px);
            for (j, cb) in b.iter().enumerate() {
                let (dx, dy) = (cb.x_px - m.x, cb.y_px - m.y);
                let along = (dx * u0 + dy * u1) * p;
                if along < dlo || along > dhi {
                    continue;
                }
                let perp = (dx * u1 - dy * u0).abs();
                let ratio = (ca.sum.max(1e-3) / cb.sum.max(1e-3)) as f64;
                let rmax = self.params.pair_max_intensity_ratio;
                if perp <= self.params.pair_max_perp_px && ratio <= rmax && ratio >= 1.0 / rmax {
                    cand.push((perp, i, j));
                }
            }
        }
        cand.sort_by(|x, y| x.0.total_cmp(&y.0));
        let mut used_a = vec![false; a.len()];
        let mut used_b = vec![false; b.len()];
        let mut out = Vec::new();
        for (_, i, j) in cand {
            if !used_a[i] && !used_b[j] {
                used_a[i] = true;
                used_b[j] = true;
                out.push((i, j));
            }
        }
        out
    }
}

/// Noise levels found by detection, per channel.
#[derive(Debug, Clone, Copy, Default)]
struct Detected {
    /// Robust noise σ of the deconvolved frame (the fits' frame-level noise).
    noise: [f32; 2],
    /// Background and noise σ of the detection image (joint detection on the frame).
    det_bg_noise: [(f32, f32); 2],
}
