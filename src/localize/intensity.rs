//! Photometry and centring of the Gaussian method, measured on the calibration itself: the flux per
//! photon of each channel's calibrated PSF versus depth ([`intensity_scale`]; the deconvolution leaves much
//! of a cubic-mask image's light outside the fitted main lobe, so the fitted volume alone is 0.38–0.43 × the
//! photons), and the predicted lateral offset of the pipeline's position ([`model_lateral_offset_nm`]).

use ndarray::Array2;

use super::{LocalizeError, LocalizeParams, Localizer};
use crate::profile::Profile;

impl Localizer {
    /// The Gaussian method's flux per photon of each channel's calibrated PSF at up to
    /// [`INTENSITY_SCALE_DEPTHS`] depths over the disparity table's range: the calibrated PSF at that depth
    /// (the spline model's window of an emitter of 10⁶ photons when the profile has one — the photons the
    /// spline MLE counts — else the PSF stack's plane, unit sum × 10⁶ photons) alone in an empty channel,
    /// Wiener-deconvolved and fitted at the deconvolved peak exactly as in [`Localizer::frame`]; flux = the
    /// fit's volume × (1 + NSR), as the table reports before the scale is applied, divided by the emitter's
    /// photons.
    pub(super) fn measure_intensity_scale(
        &self,
    ) -> Result<crate::profile::IntensityScale, LocalizeError> {
        let p = &self.profile;
        if p.psf_stacks.len() != 2 || p.z_nm.is_empty() {
            return Err(LocalizeError::Profile("no PSF stacks".into()));
        }
        let (zlo, zhi) = p.z_table.z_range_nm;
        let finite = |c: usize, k: usize| {
            p.psf_stacks[c]
                .get(k)
                .is_some_and(|a| !a.is_empty() && a.iter().all(|v| v.is_finite()))
        };
        let planes: Vec<usize> = (0..p.z_nm.len())
            .filter(|&k| p.z_nm[k] >= zlo && p.z_nm[k] <= zhi && finite(0, k) && finite(1, k))
            .collect();
        if planes.is_empty() {
            return Err(LocalizeError::Profile(
                "no PSF plane in the table's range".into(),
            ));
        }
        let n = planes.len().min(INTENSITY_SCALE_DEPTHS);
        let chosen: Vec<usize> = (0..n)
            .map(|i| {
                planes[if n == 1 {
                    0
                } else {
                    i * (planes.len() - 1) / (n - 1)
                }]
            })
            .collect();
        let mut s = self.scratch()?;
        let nsr = p.psf.nsr;
        const PHOTONS: f64 = 1e6;
        let mut out = crate::profile::IntensityScale::identity();
        let (mut win, mut ss) = (
            crate::profile::spline::PsfWindow::default(),
            crate::profile::spline::SplineScratch::default(),
        );
        for &k in &chosen {
            let mut ratio = [f64::NAN; 2];
            for c in 0..2 {
                let (h, w) = s.chan[c].dim();
                s.chan[c].fill(0.0);
                let mut placed = 0.0;
                if let Some(sp) = &p.spline {
                    // The spline's window (larger than the stacks': the light the spline MLE counts too).
                    sp.psf[c].eval_window(
                        0.5 * w as f64 + 0.3,
                        0.5 * h as f64 + 0.3,
                        p.z_nm[k],
                        0,
                        0,
                        w,
                        h,
                        &mut win,
                        &mut ss,
                    );
                    // The window's sum is the fraction of the emitter's light inside it (1 for a spline
                    // of unit-sum planes): the emitter has PHOTONS photons either way.
                    for (o, &v) in s.chan[c].iter_mut().zip(&win.v) {
                        *o = (f64::from(v.max(0.0)) * PHOTONS) as f32;
                    }
                    placed = PHOTONS;
                } else {
                    let plane = &p.psf_stacks[c][k];
                    let (ph, pw) = plane.dim();
                    let (r0, c0) = (h as i64 / 2 - ph as i64 / 2, w as i64 / 2 - pw as i64 / 2);
                    for ((r, q), &v) in plane.indexed_iter() {
                        let (fr, fc) = (r0 + r as i64, c0 + q as i64);
                        if fr >= 0 && fc >= 0 && (fr as usize) < h && (fc as usize) < w {
                            let e = f64::from(v.max(0.0)) * PHOTONS;
                            s.chan[c][(fr as usize, fc as usize)] = e as f32;
                            placed += e;
                        }
                    }
                }
                s.wiener[c]
                    .apply_into(s.chan[c].view(), s.decon[c].view_mut())
                    .map_err(|e| LocalizeError::Profile(format!("deconvolution: {e}")))?;
                let (mut best, mut at) = (f32::NEG_INFINITY, (0.0, 0.0));
                for ((r, q), &v) in s.decon[c].indexed_iter() {
                    if v > best {
                        best = v;
                        at = (q as f64 + 0.5, r as f64 + 0.5);
                    }
                }
                if let Ok(f) = self.fit_spot(c, at, 1.0, &mut s) {
                    if placed > 0.0 {
                        ratio[c] = f.flux(nsr) / placed;
                    }
                }
            }
            if ratio.iter().all(|r| r.is_finite() && *r > 0.0) {
                out.z_nm.push(p.z_nm[k]);
                out.per_photon[0].push(ratio[0]);
                out.per_photon[1].push(ratio[1]);
            }
        }
        if out.z_nm.is_empty() {
            return Err(LocalizeError::Profile(
                "the PSF stacks could not be fitted".into(),
            ));
        }
        Ok(out)
    }
}

/// Depths at which [`intensity_scale`] measures the Gaussian method's photometry.
pub const INTENSITY_SCALE_DEPTHS: usize = 16;

/// The Gaussian method's flux per photon of each channel's calibrated PSF versus depth (stored in the
/// profile's summary by `ckm calibrate`; see `Localizer::measure_intensity_scale`).
///
/// # Errors
/// Localiser construction failures; no PSF plane in the disparity table's range could be fitted.
pub fn intensity_scale(profile: &Profile) -> Result<crate::profile::IntensityScale, LocalizeError> {
    let mut plain = profile.clone();
    plain.summary.intensity_scale = Some(crate::profile::IntensityScale::identity());
    Localizer::new(&plain, &LocalizeParams::default())?.measure_intensity_scale()
}

/// Predicted offset (x, y; nm) between the pipeline's lateral position and the true position of an emitter:
/// the setup's PSF model is rendered noise-free at the first channel's turning point at a grid of sub-pixel
/// positions over the first channel, deconvolved and fitted exactly as in [`Localizer::frame`]; the mean
/// difference is the offset (the lateral tables are zero at the turning point by construction).
///
/// # Errors
/// PSF planning or fit failures (no position could be fitted).
pub fn model_lateral_offset_nm(profile: &Profile) -> Result<[f64; 2], LocalizeError> {
    use crate::instrument::simulate::{BiplaneRenderer, ChannelTransform, Emitter};
    let mut plain = profile.clone();
    plain.summary.model_lateral_offset_nm = None;
    let loc = Localizer::new(&plain, &LocalizeParams::default())?;
    let pix = loc.pixel_nm;
    let (fw, fh) = loc.frame_size();
    let r1 = loc.rects[0];
    let z = profile.summary.channel_focus_nm[0];
    let z = if z.is_finite() {
        z
    } else {
        profile.z_nm[profile.maps.focus_plane]
    };
    let (wn, hn) = (r1.width as f64 * pix, r1.height as f64 * pix);
    let sim = |e: String| LocalizeError::Profile(format!("PSF model: {e}"));
    let renderer = BiplaneRenderer::new(
        &profile.setup,
        fw,
        fh,
        z - 1.0,
        z + 1.0,
        ChannelTransform::identity(wn, hn, pix),
    )
    .map_err(|e| sim(e.to_string()))?;
    let mut rs = renderer.scratch();
    let mut s = loc.scratch()?;
    let mut frame = Array2::<f64>::zeros((fh, fw));
    let margin = (loc.fit_window as f64).max(0.2 * r1.width.min(r1.height) as f64);
    let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
    for gy in 0..3 {
        for gx in 0..3 {
            // Positions spread over the field with sub-pixel phases 0, 1/3, 2/3.
            let px = margin + (r1.width as f64 - 2.0 * margin) * gx as f64 / 2.0 + gx as f64 / 3.0;
            let py = margin + (r1.height as f64 - 2.0 * margin) * gy as f64 / 2.0 + gy as f64 / 3.0;
            let e = Emitter {
                x_nm: px * pix,
                y_nm: py * pix,
                z_nm: z,
                photons: 1e6,
            };
            renderer
                .render_frame(&[e], 0.0, &mut rs, &mut frame)
                .map_err(|e| sim(e.to_string()))?;
            for i in 0..r1.height {
                for j in 0..r1.width {
                    s.chan[0][(i, j)] = frame[(r1.y + i, r1.x + j)] as f32;
                }
            }
            s.wiener[0]
                .apply_into(s.chan[0].view(), s.decon[0].view_mut())
                .map_err(|e| LocalizeError::Profile(format!("deconvolution: {e}")))?;
            // Start the fit at the deconvolved peak near the expected position (the cubic PSF's peak).
            let (mut best, mut at) = (f32::NEG_INFINITY, (px, py));
            let rad = 6i64;
            for dr in -rad..=rad {
                for dc in -rad..=rad {
                    let (r, c) = (py.floor() as i64 + dr, px.floor() as i64 + dc);
                    if r >= 0 && c >= 0 && (r as usize) < r1.height && (c as usize) < r1.width {
                        let v = s.decon[0][(r as usize, c as usize)];
                        if v > best {
                            best = v;
                            at = (c as f64 + 0.5, r as f64 + 0.5);
                        }
                    }
                }
            }
            if let Ok(f) = loc.fit_spot(0, at, 1.0, &mut s) {
                let sh = profile.lateral[0].shift_px(z);
                sx += (f.x - sh.0 - px) * pix;
                sy += (f.y - sh.1 - py) * pix;
                n += 1;
            }
        }
    }
    if n == 0 {
        return Err(LocalizeError::Profile(
            "the PSF model could not be localised".into(),
        ));
    }
    Ok([sx / n as f64, sy / n as f64])
}
