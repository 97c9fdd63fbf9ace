//! Joint biplane detection and residual detection: pairs found by summing both channels' noise-normalised
//! detection images along the calibrated disparity segment, so that emitters too faint for the per-channel
//! threshold in one or both channels are found.
//!
//! **Joint detection** (`joint_detection`, default with the spline MLE): channel 2 is sampled at
//! `F(q₁) + o(z_k)` for depths `z_k` 0.5 px of disparity apart (`o` the calibrated disparity along `u` and
//! the lateral tables' offset across it), the best depth per pixel is thresholded at `joint_threshold_sigma`
//! ([`crate::localize::detect::joint_statistic_into`]), and its peaks not already paired become pairs
//! (channel-2 peak within 1.5 px of the prediction, side-lobe test with a 3× margin, the threshold met with
//! each channel's local noise).
//!
//! **Residual detection** (`residual_detection`, default with the spline MLE, which then runs the joint
//! statistic here instead of on the frame's detection images): after the frame's first spline-MLE fits,
//! their model images are subtracted from the raw channels, the residual is filtered with a near-matched
//! Wiener filter (`residual_nsr`; the deconvolution at the fitting NSR keeps only ≈ 60 % of the matched
//! filter's signal-to-noise ratio for the cubic PSF), normalised by the camera's noise and searched with the
//! joint statistic at `residual_threshold_sigma`; each new pair's Gaussian estimate goes to the fitter, which
//! fits it with the others' images known (see the spline-MLE method for which it keeps).

use ndarray::Array2;

use super::{LocalizeError, LocalizeScratch, Localizer};
use crate::localize::detect::Candidate;
use crate::profile::map_model::ChannelMap;
use crate::profile::Profile;

/// Factor on `ghost_margin` in the side-lobe test among residual candidates.
const RESIDUAL_GHOST_FACTOR: f64 = 1.0;
/// Factor on `ghost_margin` in the side-lobe test of joint candidates.
const JOINT_GHOST_FACTOR: f64 = 3.0;
/// Each channel's least normalised peak (σ) for joint detection.
const JOINT_MIN_CHANNEL_SIGMA: f32 = 1.5;
/// Disparity step (px along the disparity direction) between the depths of joint detection.
const JOINT_STEP_PX: f64 = 0.5;
/// Radius (px) around the predicted channel-2 position searched for its peak.
const JOINT_SEARCH_PX: f64 = 1.5;
/// A joint candidate closer than this (px, in either channel) to a paired detection is the same emitter.
const JOINT_DEDUP_PX: f64 = 3.0;

/// Which images joint detection searches.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum JointSource {
    /// The frame's detection images (before any fit).
    Detection,
    /// The residual after the frame's spline-MLE fits, through the residual detection filter.
    Residual,
}

impl JointSource {
    /// Channel `c`'s image searched (`separate`: the detection filter differs from the fitting one).
    pub(super) fn image(self, s: &LocalizeScratch, separate: bool, c: usize) -> &Array2<f32> {
        match self {
            JointSource::Residual => &s.rdet[c],
            JointSource::Detection if separate => &s.det[c],
            JointSource::Detection => &s.decon[c],
        }
    }
}

/// The planned geometry of joint biplane detection.
#[derive(Debug, Clone)]
pub(super) struct JointDetection {
    /// Channel-2 position (px) of the centre of every channel-1 pixel (row-major) through the focus map.
    pub(super) map: Vec<(f32, f32)>,
    /// Per depth: the channel-2 displacement (px) of an emitter's image from `map`.
    pub(super) offsets: Vec<(f32, f32)>,
    /// The depths (nm, calibration frame).
    pub(super) z_nm: Vec<f64>,
}

impl JointDetection {
    /// Depths at [`JOINT_STEP_PX`] of disparity over the table's range; the displacement of channel 2 at
    /// each: along the disparity direction `u` the calibrated disparity, across it the lateral tables'
    /// prediction (an emitter at reference position `a` is imaged at `p₁ = a + s₁(z)` and
    /// `p₂ = F(a + s₁(z_f)) + s₂(z) − s₂(z_f)`, so `p₂ − F(p₁) ≈ A·(s₁(z_f) − s₁(z)) + s₂(z) − s₂(z_f)` with
    /// `A` the map's linear part, as the pairing chain inverts it).
    pub(super) fn new(profile: &Profile, map: &ChannelMap) -> Self {
        let pix = profile.setup.pixel_size_nm;
        let t = &profile.z_table;
        let (zlo, zhi) = t.z_range_nm;
        let span_px = ((t.curve.eval(zhi) - t.curve.eval(zlo)).abs() / pix).max(JOINT_STEP_PX);
        let n = ((span_px / JOINT_STEP_PX).ceil() as usize + 1).max(2);
        let (u0, u1) = profile.maps.disparity_dir;
        let l1 = &profile.lateral[0];
        let l2 = &profile.lateral[1];
        let zf = profile
            .z_nm
            .get(profile.maps.focus_plane)
            .copied()
            .unwrap_or(0.5 * (zlo + zhi));
        let (s1f, s2f) = (l1.shift_px(zf), l2.shift_px(zf));
        let g = map.global();
        let mut offsets = Vec::with_capacity(n);
        let mut z_nm = Vec::with_capacity(n);
        for k in 0..n {
            let z = zlo + (zhi - zlo) * k as f64 / (n - 1) as f64;
            let along = t.curve.eval(z) / pix;
            let (s1, s2) = (l1.shift_px(z), l2.shift_px(z));
            let a = g.apply_linear(s1f.0 - s1.0, s1f.1 - s1.1);
            let full = (a.0 + s2.0 - s2f.0, a.1 + s2.1 - s2f.1);
            let perp = full.0 * u1 - full.1 * u0;
            let o = (along * u0 + perp * u1, along * u1 - perp * u0);
            let ok = o.0.is_finite() && o.1.is_finite();
            offsets.push(if ok {
                (o.0 as f32, o.1 as f32)
            } else {
                ((along * u0) as f32, (along * u1) as f32)
            });
            z_nm.push(z);
        }
        let r = profile.rects[0];
        let mut m = Vec::with_capacity(r.width * r.height);
        for i in 0..r.height {
            for j in 0..r.width {
                let q = map.apply(j as f64 + 0.5, i as f64 + 0.5);
                m.push((q.x as f32, q.y as f32));
            }
        }
        Self {
            map: m,
            offsets,
            z_nm,
        }
    }
}

impl Localizer {
    /// Residual detection (`residual_detection`): the fitter's model of the frame's fitted emitters
    /// (`model`) subtracted from each raw channel, the residual filtered with the residual filter,
    /// normalised by the camera's noise at its robust background level, the joint statistic thresholded at
    /// `residual_threshold_sigma` and its peaks not near a detection of the first pass (either channel within
    /// 3 px) nor a side lobe of a brighter residual peak paired as in joint detection; each new pair's
    /// Gaussian estimate (from the Gaussian fits, or the detection where they fail) into `s.candidates`, for
    /// the fitter to fit with the others' model known. Returns the candidates found.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn residual_estimates(
        &self,
        j: &JointDetection,
        frame: u32,
        border: usize,
        noise: [f32; 2],
        model: Option<&[Vec<f32>; 2]>,
        pairs: &mut Vec<(usize, usize, Option<usize>)>,
        s: &mut LocalizeScratch,
    ) -> Result<usize, LocalizeError> {
        s.candidates.clear();
        let Some(kernel) = &self.res_kernel else {
            return Ok(0);
        };
        let mut bg_noise = [(0.0f32, 0.0f32); 2];
        for c in 0..2 {
            s.res[c].assign(&s.chan[c]);
            if let (Some(model), Some(r)) = (model, s.res[c].as_slice_mut()) {
                if model[c].len() == r.len() {
                    for (v, &k) in r.iter_mut().zip(&model[c]) {
                        *v -= k;
                    }
                }
            }
            s.wiener_res[c]
                .apply_into(s.res[c].view(), s.rdet[c].view_mut())
                .map_err(|e| LocalizeError::Input(format!("deconvolution: {e}")))?;
            // The background level from the residual's robust statistics; its noise from the camera model
            // (a robust σ would count the residual's faint emitters, many of them missed by the first
            // pass, as noise and hide them).
            let (b, _) = s.detector.background_noise(s.rdet[c].view());
            // The camera's noise at the background (the filter's DC gain is 1 / (1 + NSR)).
            let be = f64::from(b) * (1.0 + self.params.residual_nsr);
            let var =
                (self.excess * be.max(0.0) + self.read_var_e2).max(self.params.min_variance_e2);
            bg_noise[c] = (b, (kernel[c].gain * var).sqrt() as f32);
        }
        let first = pairs.len();
        self.joint_pairs(j, JointSource::Residual, bg_noise, border, pairs, s)?;
        for i in first..pairs.len() {
            let (a, b, k) = pairs[i];
            let z = k.map_or(0.0, |k| j.z_nm.get(k).copied().unwrap_or(0.0));
            let (d1, d2) = (s.cands[0][a], s.cands[1][b]);
            let f1 = self
                .fit_spot(0, (d1.x_px, d1.y_px), f64::from(noise[0]), s)
                .unwrap_or_else(|_| self.unfitted(0, &d1, z));
            let f2 = self
                .fit_spot(1, (d2.x_px, d2.y_px), f64::from(noise[1]), s)
                .unwrap_or_else(|_| self.unfitted(1, &d2, z));
            let l = self.assemble(frame, &f1, &f2, 0.5 * f64::from(noise[0] + noise[1]));
            s.candidates.push(l);
        }
        Ok(pairs.len() - first)
    }

    /// Joint biplane detection (module docs): pairs `(channel-1 index, channel-2 index, Some(depth))` of
    /// emitters found by the joint statistic and not already among `pairs` are appended to `pairs`, their
    /// detections to `s.cands`. `bg_noise` = each channel's detection-image background and noise σ.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn joint_pairs(
        &self,
        j: &JointDetection,
        src: JointSource,
        bg_noise: [(f32, f32); 2],
        border: usize,
        pairs: &mut Vec<(usize, usize, Option<usize>)>,
        s: &mut LocalizeScratch,
    ) -> Result<(), LocalizeError> {
        if bg_noise.iter().any(|&(b, n)| !(b.is_finite() && n > 0.0)) {
            return Ok(());
        }
        let (kernel, t) = match (src, &self.res_kernel) {
            (JointSource::Detection, _) => (&self.det_kernel, self.params.joint_threshold_sigma),
            (JointSource::Residual, Some(k)) => (k, self.params.residual_threshold_sigma),
            (JointSource::Residual, None) => return Ok(()),
        };
        let separate = self.separate_detection();
        let first = [s.cands[0].len(), s.cands[1].len()];
        let mut norm = std::mem::take(&mut s.norm);
        for c in 0..2 {
            let (b, n) = bg_noise[c];
            let inv = 1.0 / n;
            ndarray::Zip::from(&mut norm[c])
                .and(src.image(s, separate, c))
                .for_each(|o, &v| *o = (v - b) * inv);
        }
        s.norm = norm;
        crate::localize::detect::joint_statistic_into(
            s.norm[0].view(),
            s.norm[1].view(),
            &j.map,
            &j.offsets,
            JOINT_MIN_CHANNEL_SIGMA,
            border,
            t,
            &mut s.jstat,
            &mut s.jbest,
            &mut s.jbox,
        )
        .map_err(|e| LocalizeError::Input(format!("joint detection: {e}")))?;
        let mut peaks = std::mem::take(&mut s.jpeaks);
        s.detector
            .peaks_into(s.jstat.view(), t, 3, border, &mut peaks);
        let (h2, w2) = s.norm[1].dim();
        let w1 = s.norm[0].ncols();
        let dd2 = JOINT_DEDUP_PX * JOINT_DEDUP_PX;
        let near =
            |a: &Candidate, x: f64, y: f64| (a.x_px - x).powi(2) + (a.y_px - y).powi(2) <= dd2;
        let rad = JOINT_SEARCH_PX.ceil() as i64;
        for &(r, c, _) in &peaks {
            let Some(&k) = s.jbest.get(r * w1 + c) else {
                continue;
            };
            let k = usize::from(k);
            if k >= j.offsets.len() {
                continue;
            }
            let (mx, my) = j.map[r * w1 + c];
            let (px, py) = (
                f64::from(mx + j.offsets[k].0),
                f64::from(my + j.offsets[k].1),
            );
            // The channel-2 peak: the brightest pixel whose centre lies within the search radius.
            let mut top: Option<(f32, usize, usize)> = None;
            let (pr, pc) = (py.floor() as i64, px.floor() as i64);
            for rr in pr - rad..=pr + rad {
                for cc in pc - rad..=pc + rad {
                    let d2 = (cc as f64 + 0.5 - px).powi(2) + (rr as f64 + 0.5 - py).powi(2);
                    if d2 > JOINT_SEARCH_PX * JOINT_SEARCH_PX
                        || rr < border as i64
                        || cc < border as i64
                        || rr + border as i64 >= h2 as i64
                        || cc + border as i64 >= w2 as i64
                    {
                        continue;
                    }
                    let v = s.norm[1][(rr as usize, cc as usize)];
                    if v.is_finite() && top.is_none_or(|t| v > t.0) {
                        top = Some((v, rr as usize, cc as usize));
                    }
                }
            }
            let Some((_, r2, c2)) = top else { continue };
            // Cheapest tests first (at background 0 the deconvolution's structure gives many peaks).
            let img = |c: usize| src.image(s, separate, c);
            let d1 = crate::localize::detect::candidate_at(
                img(0).view(),
                r,
                c,
                2,
                bg_noise[0].0,
                bg_noise[0].1,
            );
            let d2 = crate::localize::detect::candidate_at(
                img(1).view(),
                r2,
                c2,
                2,
                bg_noise[1].0,
                bg_noise[1].1,
            );
            // Already paired (per channel or by a brighter joint peak)?
            if pairs.iter().any(|&(a, b, _)| {
                near(&s.cands[0][a], d1.x_px, d1.y_px) || near(&s.cands[1][b], d2.x_px, d2.y_px)
            }) {
                continue;
            }
            // Side lobes of bright emitters in both channels can line up along the segment at some depth:
            // a joint candidate must clear a wider margin than a per-channel detection.
            // (Not in the residual: the fitted emitters' images, lobes included, are subtracted there.)
            let gm = JOINT_GHOST_FACTOR;
            if src == JointSource::Detection
                && (self.is_ghost(0, &d1, &s.cands[0], gm)
                    || self.is_ghost(1, &d2, &s.cands[1], gm))
            {
                continue;
            }
            // In the residual, lobes of the brighter residual candidates (the matched filter's cross).
            if let (JointSource::Residual, Some(env)) = (src, &self.res_envelope) {
                let m = self.params.ghost_margin * RESIDUAL_GHOST_FACTOR;
                if Self::is_ghost_of(&env[0], m, &d1, &s.cands[0][first[0]..])
                    || Self::is_ghost_of(&env[1], m, &d2, &s.cands[1][first[1]..])
                {
                    continue;
                }
            }
            // Significance with the local noise of each channel (emitters' own shot noise included).
            let mut zs = [0.0f64; 2];
            for (ch, (rr, cc)) in [(r, c), (r2, c2)].into_iter().enumerate() {
                let (b, n) = bg_noise[ch];
                let sd =
                    self.local_noise(&s.chan[ch], rr as i64, cc as i64, f64::from(n), &kernel[ch]);
                zs[ch] = f64::from(img(ch)[(rr, cc)] - b) / sd;
            }
            let min = f64::from(JOINT_MIN_CHANNEL_SIGMA);
            if zs[0] < min || zs[1] < min || (zs[0] + zs[1]) * std::f64::consts::FRAC_1_SQRT_2 < t {
                continue;
            }
            s.cands[0].push(d1);
            s.cands[1].push(d2);
            pairs.push((s.cands[0].len() - 1, s.cands[1].len() - 1, Some(k)));
        }
        s.jpeaks = peaks;
        Ok(())
    }
}
