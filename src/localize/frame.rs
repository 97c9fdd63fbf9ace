//! The steps of one frame ([`Localizer::frame`]): photoelectrons, deconvolution, detection, pairing, the
//! Gaussian estimates, and the method's fitter with residual detection, whose results become the rows.

use ndarray::ArrayView2;

use super::joint::JointSource;
use super::rows::write_rows;
use super::{FrameResult, FrameStats, LocalizeError, LocalizeScratch, Localizer};
use crate::io::table::{Localization, RowStatus};
use crate::localize::detect::{Candidate, DetectParams};
use crate::localize::fit::{FitCounts, FitStatus, FrameData};

impl Localizer {
    /// Localise one frame (ADU, full frame, rows = y); `frame` is the 0-based frame number: photoelectrons,
    /// then per channel deconvolution and detection, pairing, the Gaussian estimate of every pair (fits of
    /// both channels converted to a row), and the method's fitter turning the estimates into rows.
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
        self.fit_rows(
            frame,
            border,
            found.noise,
            &mut pairs,
            &mut locs,
            s,
            &mut stats,
        )?;
        s.shape.clear();
        let clamped = RowStatus::ZClamped.code();
        stats.z_clamped += locs.iter().filter(|l| l.status == clamped).count();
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
    /// test of each). A pair whose Gaussian fits fail gets no estimate, except a joint pair when the fitter
    /// takes unfitted pairs (then from the detection's positions; its widths fail the width test).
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
            let f1 = self.fit_spot(
                0,
                (s.cands[0][a].x_px, s.cands[0][a].y_px),
                noise[0] as f64,
                s,
            );
            let f2 = self.fit_spot(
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
            // A joint pair whose Gaussian fits fail still goes to a fitter that judges rows by its own fits,
            // from the detection's positions.
            let (f1, f2, fitted) = match (f1, f2, joint, self.fitter.takes_unfitted()) {
                (Ok(f1), Ok(f2), _, _) => (f1, f2, true),
                (f1, f2, Some(k), true) => {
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
            s.shape.push(fitted && self.shape_ok(l.z_nm, &f1, &f2));
            locs.push(l);
        }
        locs
    }

    /// The method's fitter on the frame's estimates (`locs`, aligned with `s.shape`), which become the
    /// frame's rows: [`FrameFitter::begin`](crate::localize::fit::FrameFitter::begin); with residual
    /// detection (a fitter with a frame model) the candidates found in the residual of its model, each
    /// offered to it; [`FrameFitter::finish`](crate::localize::fit::FrameFitter::finish); then the rows
    /// written from its results.
    #[allow(clippy::too_many_arguments)]
    fn fit_rows(
        &self,
        frame: u32,
        border: usize,
        noise: [f32; 2],
        pairs: &mut Vec<(usize, usize, Option<usize>)>,
        locs: &mut Vec<Localization>,
        s: &mut LocalizeScratch,
        stats: &mut FrameStats,
    ) -> Result<(), LocalizeError> {
        let Some(mut fs) = s.fit.take() else {
            return Err(LocalizeError::Input(
                "localisation scratch without its fitter's buffers".into(),
            ));
        };
        let mut counts = FitCounts::default();
        // (`res_kernel` exists only with joint detection and a fitter with a frame model.)
        let residual = self.res_kernel.is_some();
        self.fitter.begin(
            &self.frame_data(s),
            locs,
            &s.shape,
            residual,
            &mut fs,
            &mut counts,
        );
        s.added.clear();
        if let (Some(j), true) = (&self.joint, residual) {
            let model = self.fitter.frame_model(&fs);
            match self.residual_estimates(j, frame, border, noise, model, pairs, s) {
                Ok(n) => stats.residual[0] += n,
                Err(e) => {
                    self.fitter.abandon(&self.frame_data(s), &mut fs);
                    s.fit = Some(fs);
                    return Err(e);
                }
            }
            let candidates = std::mem::take(&mut s.candidates);
            for c in &candidates {
                if self.fitter.add(&self.frame_data(s), c, &mut fs) {
                    s.added.push(c.clone());
                }
            }
            s.candidates = candidates;
        }
        let mut rows = std::mem::take(&mut s.row_fits);
        self.fitter
            .finish(&self.frame_data(s), &mut rows, &mut fs, &mut counts);
        s.fit = Some(fs);
        locs.extend_from_slice(&s.added);
        write_rows(locs, &rows);
        s.row_fits = rows;
        stats.add_fit_counts(&counts);
        Ok(())
    }

    /// What the fitter is given of the current frame.
    fn frame_data<'s>(&self, s: &'s LocalizeScratch) -> FrameData<'s> {
        FrameData {
            chan: &s.chan,
            read_var_e2: [self.read_var_e2; 2],
            z_offset_nm: if self.params.z_relative_to_focus {
                self.focus_z
            } else {
                0.0
            },
        }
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
