//! # Depth-map runs as files (shared by `ckm depthmap` and `POST /v1/depthmaps`)
//!
//! [`crate::depthmap`] computes the maps; this module is the one place that turns a camera frame and a
//! calibration profile into a run and writes its outputs, so the CLI and the service produce the same bytes:
//!
//! - [`DepthOptions`]: the user-facing options (those of `ckm depthmap`), turned into [`DepthParams`] with the
//!   profile's camera read noise by [`DepthOptions::params`];
//! - [`check_frame`] / [`precheck`]: cheap validation of a request before the sweep runs (frame size against
//!   the calibration, sweep range and parameters), so a service can answer 422 at once;
//! - [`run`]: ADU frame → photons per channel → [`depth_map`], timed;
//! - [`summary_json`] and [`write_outputs`]: `depth.tif`, `intensity.tif`, `confidence.tif` (32-bit float,
//!   one page each), `preview.png` ([`preview_image`]) and `summary.json` ([`OUTPUT_FILES`]), each written
//!   atomically.

use std::path::Path;
use std::time::Instant;

use ndarray::{Array2, ArrayView2};
use serde_json::json;

use crate::depthmap::{
    depth_map, param, DepthCalibration, DepthError, DepthParams, DepthResult, GuidedParams,
    IntensityMode, NsrMode,
};
use crate::profile::Profile;

/// The files a depth-map run writes into its output directory.
pub const OUTPUT_FILES: [&str; 5] = [
    "depth.tif",
    "intensity.tif",
    "confidence.tif",
    "preview.png",
    "summary.json",
];

/// Errors of a depth-map run outside the numerics.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum DepthIoError {
    /// The camera frame does not have the calibration's frame size.
    #[error("frame is {got_width}×{got_height} px (width×height) but the calibration is for {width}×{height} px frames")]
    FrameSize {
        /// Width of the frame (px).
        got_width: usize,
        /// Height of the frame (px).
        got_height: usize,
        /// Calibrated frame width (px).
        width: usize,
        /// Calibrated frame height (px).
        height: usize,
    },
    /// The depth-map numerics rejected the input or failed.
    #[error(transparent)]
    Depth(#[from] DepthError),
    /// Writing a TIFF output failed.
    #[error("writing {name}: {source}")]
    Tiff {
        /// Output file name.
        name: &'static str,
        /// The TIFF writer's error.
        source: crate::io::tiff::TiffError,
    },
    /// Writing the preview failed.
    #[error("writing preview.png: {0}")]
    Png(#[from] crate::io::plot::PlotError),
    /// Any other I/O error (creating the directory, writing summary.json).
    #[error("{0}")]
    Io(#[from] std::io::Error),
}

impl DepthIoError {
    /// True if the error is about the request (frame, calibration, parameters), not a server fault.
    pub fn is_input_error(&self) -> bool {
        match self {
            DepthIoError::FrameSize { .. } => true,
            DepthIoError::Depth(e) => !matches!(e, DepthError::Fft(_)),
            DepthIoError::Tiff { .. } | DepthIoError::Png(_) | DepthIoError::Io(_) => false,
        }
    }
}

/// The options of a depth-map run (those of `ckm depthmap`; units in the names).
#[derive(Debug, Clone, PartialEq)]
pub struct DepthOptions {
    /// First depth of the sweep (nm, calibration z); default: the first usable calibration plane.
    pub z_min_nm: Option<f64>,
    /// Last depth of the sweep (nm); default: the last usable calibration plane.
    pub z_max_nm: Option<f64>,
    /// Sweep step (nm); default: the calibration plane spacing.
    pub z_step_nm: Option<f64>,
    /// σ of the Gaussian cost aggregation (px).
    pub sigma_px: f64,
    /// Wiener NSR choice.
    pub nsr: NsrMode,
    /// Confidence-weighted guided-filter smoothing, if any.
    pub guided: Option<GuidedParams>,
    /// Correct the depth scale by the matcher's response to synthetic planes (see [`DepthParams`]).
    pub response_correction: bool,
    /// How the intensity image is composed (see [`IntensityMode`]).
    pub intensity: IntensityMode,
    /// Noise-adaptive smoothing of the depth map (see [`DepthParams::adaptive_smoothing`]; on by default).
    pub adaptive_smoothing: bool,
    /// σ (px) of the prior-aligned second aggregation pass, 0 = off (see [`DepthParams::aligned_sigma_px`]).
    pub aligned_sigma_px: f64,
}

impl Default for DepthOptions {
    /// The defaults of `ckm depthmap` ([`DepthParams::default`]): full calibrated range at the plane spacing,
    /// automatic NSR, prior-aligned second pass and noise-adaptive smoothing on, no guided filter, no response correction.
    fn default() -> Self {
        let d = DepthParams::default();
        DepthOptions {
            z_min_nm: d.z_min_nm,
            z_max_nm: d.z_max_nm,
            z_step_nm: d.z_step_nm,
            sigma_px: d.sigma_px,
            nsr: d.nsr,
            guided: d.guided,
            response_correction: d.response_correction,
            intensity: d.intensity,
            adaptive_smoothing: d.adaptive_smoothing,
            aligned_sigma_px: d.aligned_sigma_px,
        }
    }
}

impl DepthOptions {
    /// The parameters of [`depth_map`] for frames of `prof` (read noise from its camera).
    pub fn params(&self, prof: &Profile) -> DepthParams {
        DepthParams {
            z_min_nm: self.z_min_nm,
            z_max_nm: self.z_max_nm,
            z_step_nm: self.z_step_nm,
            sigma_px: self.sigma_px,
            nsr: self.nsr,
            read_noise_e: prof.setup.camera.read_noise_e,
            guided: self.guided,
            response_correction: self.response_correction,
            intensity: self.intensity,
            adaptive_smoothing: self.adaptive_smoothing,
            aligned_sigma_px: self.aligned_sigma_px,
            ..DepthParams::default()
        }
    }
}

/// Parse an intensity-composition option (CLI `--intensity`, API field `intensity`): `fused` or `in-focus`.
///
/// # Errors
/// Anything else, with a message naming the problem.
pub fn parse_intensity(s: &str) -> Result<IntensityMode, String> {
    match s.trim() {
        "fused" => Ok(IntensityMode::Fused),
        "in-focus" => Ok(IntensityMode::InFocusChannel),
        other => Err(format!("expected `fused` or `in-focus`, got {other:?}")),
    }
}

/// Parse an NSR option: `auto`, `auto*C` (C > 0) or a number ≥ 0.
///
/// # Errors
/// Anything else, with a message naming the problem.
pub fn parse_nsr(s: &str) -> Result<NsrMode, String> {
    let t = s.trim();
    let num = |x: &str| -> Result<f64, String> {
        let v: f64 = x
            .trim()
            .parse()
            .map_err(|_| format!("not a number: {x:?}"))?;
        if v.is_finite() {
            Ok(v)
        } else {
            Err(format!("must be finite, got {x}"))
        }
    };
    if t.eq_ignore_ascii_case("auto") {
        return Ok(NsrMode::Auto);
    }
    if let Some(c) = t.strip_prefix("auto*") {
        let v = num(c)?;
        if v <= 0.0 {
            return Err(format!("scale must be > 0, got {v}"));
        }
        return Ok(NsrMode::AutoScaled(v));
    }
    let v = num(t)?;
    if v < 0.0 {
        return Err(format!("NSR must be ≥ 0, got {v}"));
    }
    Ok(NsrMode::Constant(v))
}

/// Check that a camera frame (rows = y, cols = x) has the calibration's frame size.
///
/// # Errors
/// [`DepthIoError::FrameSize`].
pub fn check_frame(prof: &Profile, frame: ArrayView2<f32>) -> Result<(), DepthIoError> {
    let (fw, fh) = prof.frame_size_px;
    if frame.dim() != (fh, fw) {
        return Err(DepthIoError::FrameSize {
            got_width: frame.ncols(),
            got_height: frame.nrows(),
            width: fw,
            height: fh,
        });
    }
    Ok(())
}

/// Validate the sweep range and parameters against `cal` before running, with the same errors and bounds
/// as [`depth_map`] (which checks them again); returns the number of sweep depths.
///
/// # Errors
/// [`DepthError::RangeOutsideCalibration`] or [`DepthError::Parameter`].
pub fn precheck(cal: &DepthCalibration, params: &DepthParams) -> Result<usize, DepthError> {
    crate::depthmap::sweep_depths(cal, params).map(|d| d.len())
}

/// A finished depth-map run: the maps, the parameters used and the sweep's wall time (s).
#[derive(Debug, Clone)]
pub struct DepthRun {
    /// The maps.
    pub result: DepthResult,
    /// The parameters of [`depth_map`].
    pub params: DepthParams,
    /// Wall time of [`depth_map`] (s).
    pub seconds: f64,
}

/// Run the depth sweep on one camera frame (rows = y, cols = x, ADU) of the calibration `prof` (`cal` =
/// [`DepthCalibration::from_profile`] of it).
///
/// # Errors
/// [`DepthIoError::FrameSize`] for a frame of another size; the errors of [`depth_map`].
pub fn run(
    prof: &Profile,
    cal: &DepthCalibration,
    frame_adu: ArrayView2<f32>,
    opts: &DepthOptions,
) -> Result<DepthRun, DepthIoError> {
    check_frame(prof, frame_adu)?;
    let [c1, c2] = channels_photons(frame_adu, &prof.rects, &prof.setup.camera)?;
    let params = opts.params(prof);
    let t0 = Instant::now();
    let result = depth_map(cal, c1.view(), c2.view(), &params)?;
    Ok(DepthRun {
        result,
        params,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// Fraction of pixels with confidence ≥ 0.5 that [`summary_json`] reports as `confident_fraction`.
pub fn confident_fraction(r: &DepthResult) -> f64 {
    let n = r.confidence.len().max(1) as f64;
    r.confidence.iter().filter(|&&c| c >= 0.5).count() as f64 / n
}

/// The `summary.json` of a depth-map run (schema `ckm-depthmap/1`).
pub fn summary_json(r: &DepthResult, params: &DepthParams, seconds: f64) -> serde_json::Value {
    let mut d: Vec<f32> = r
        .depth_nm
        .iter()
        .zip(r.confidence.iter())
        .filter(|(_, &c)| c >= 0.5)
        .map(|(v, _)| *v)
        .collect();
    d.sort_by(f32::total_cmp);
    let q = |f: f64| {
        d.get(((d.len().max(1) - 1) as f64 * f).round() as usize)
            .copied()
    };
    json!({
        "schema": "ckm-depthmap/1",
        "ckm_version": env!("CARGO_PKG_VERSION"),
        "params": params,
        "size_px": [r.depth_nm.ncols(), r.depth_nm.nrows()],
        "depths_nm": r.depths_nm,
        "nsr": {"channel1": r.nsr[0], "channel2": r.nsr[1]},
        "noise_gain": {"channel1": r.noise_gain[0], "channel2": r.noise_gain[1]},
        "noise_var_photons2": r.noise_var,
        "channel2_gain": r.channel2_gain,
        "intensity_nsr": r.intensity_nsr,
        "fft_canvas_px": [r.canvas_px.1, r.canvas_px.0],
        "confident_fraction": confident_fraction(r),
        "confident_depth_nm": {"p05": q(0.05), "median": q(0.5), "p95": q(0.95)},
        "seconds": seconds,
        "conventions": "depth.tif: nm, calibration z; intensity.tif: photons per pixel (channel-1 scale); \
            confidence.tif: 0…1; all per pixel of the first channel's region, cubic-mask translation removed",
    })
}

/// Write the five outputs of a run ([`OUTPUT_FILES`]) into `dir` (created if missing), each atomically
/// (temporary file + rename); `summary` is written pretty-printed.
///
/// # Errors
/// I/O and encoder errors, naming the file.
pub fn write_outputs(
    dir: &Path,
    r: &DepthResult,
    summary: &serde_json::Value,
) -> Result<(), DepthIoError> {
    std::fs::create_dir_all(dir).map_err(|e| {
        std::io::Error::new(
            e.kind(),
            format!("cannot create directory {}: {e}", dir.display()),
        )
    })?;
    let w = |name: &'static str, img: &Array2<f32>| -> Result<(), DepthIoError> {
        crate::io::tiff::write_stack_f32(&dir.join(name), std::slice::from_ref(img))
            .map_err(|source| DepthIoError::Tiff { name, source })
    };
    w("depth.tif", &r.depth_nm)?;
    w("intensity.tif", &r.intensity)?;
    w("confidence.tif", &r.confidence)?;
    crate::io::plot::save_image_png(&preview_image(r), &dir.join("preview.png"))?;
    let text = serde_json::to_string_pretty(summary).map_err(std::io::Error::other)?;
    crate::util::write_atomic(&dir.join("summary.json"), text.as_bytes())?;
    Ok(())
}

/// The two channel regions of a camera frame in photoelectrons: `(ADU − offset) × sensitivity`.
///
/// # Errors
/// A region outside the frame.
pub fn channels_photons(
    frame_adu: ArrayView2<f32>,
    rects: &[crate::util::geometry::Rect; 2],
    camera: &crate::instrument::setup::CameraSpec,
) -> Result<[Array2<f32>; 2], DepthError> {
    let (fh, fw) = frame_adu.dim();
    let mut out = Vec::with_capacity(2);
    for (i, r) in rects.iter().enumerate() {
        if !r.fits_in(fw, fh) {
            return param(
                "frame",
                format!(
                    "channel {} region {}×{} px at ({}, {}) does not fit the {fw}×{fh} px frame",
                    i + 1,
                    r.width,
                    r.height,
                    r.x,
                    r.y
                ),
            );
        }
        let (off, sens) = (
            camera.offset_adu as f32,
            camera.sensitivity_e_per_adu as f32,
        );
        out.push(Array2::from_shape_fn((r.height, r.width), |(y, x)| {
            (frame_adu[[r.y + y, r.x + x]] - off) * sens
        }));
    }
    let b = out.pop().unwrap_or_default();
    let a = out.pop().unwrap_or_default();
    Ok([a, b])
}

/// Preview image: the intensity in grey (1st–99th percentile), tinted by depth (turbo colour map over the
/// depth range shown) with opacity ∝ confidence, enlarged to at least 384 px, and a labelled colour bar (µm).
pub fn preview_image(r: &DepthResult) -> image::RgbImage {
    use crate::io::colormap::Colormap;
    let (h, w) = r.depth_nm.dim();
    let pct = |a: &Array2<f32>, q: &[f64]| -> Vec<f64> {
        let mut v: Vec<f32> = a.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return vec![0.0; q.len()];
        }
        v.sort_by(f32::total_cmp);
        q.iter()
            .map(|&f| f64::from(v[((v.len() - 1) as f64 * f).round() as usize]))
            .collect()
    };
    let iq = pct(&r.intensity, &[0.01, 0.99]);
    let (i_lo, i_hi) = (iq[0], if iq[1] > iq[0] { iq[1] } else { iq[0] + 1.0 });
    let (z_lo, z_hi) = match (r.depths_nm.first(), r.depths_nm.last()) {
        (Some(&a), Some(&b)) if b > a => (a, b),
        _ => (0.0, 1.0),
    };
    let k = (384 / h.min(w).max(1)).max(1) as u32;
    let (pw, ph) = (w as u32 * k, h as u32 * k);
    let bar_x = pw + 12;
    let width = bar_x + 16 + 60;
    let mut img = image::RgbImage::from_pixel(width, ph.max(120), image::Rgb([255, 255, 255]));
    for y in 0..h {
        for x in 0..w {
            let g = ((f64::from(r.intensity[[y, x]]) - i_lo) / (i_hi - i_lo)).clamp(0.0, 1.0);
            let t = (f64::from(r.depth_nm[[y, x]]) - z_lo) / (z_hi - z_lo);
            let col = Colormap::Turbo.rgb(t);
            let a = 0.65 * f64::from(r.confidence[[y, x]]).clamp(0.0, 1.0);
            let px = col.map(|c| {
                let v = (1.0 - a) * g + a * c * (0.35 + 0.65 * g);
                (v.clamp(0.0, 1.0) * 255.0).round() as u8
            });
            for dy in 0..k {
                for dx in 0..k {
                    img.put_pixel(x as u32 * k + dx, y as u32 * k + dy, image::Rgb(px));
                }
            }
        }
    }
    let bar_h = ph.max(120) - 20;
    for yy in 0..bar_h {
        let t = 1.0 - f64::from(yy) / f64::from(bar_h.max(2) - 1);
        let c = Colormap::Turbo.rgb(t).map(|v| (v * 255.0).round() as u8);
        for xx in 0..16 {
            img.put_pixel(bar_x + xx, 10 + yy, image::Rgb(c));
        }
    }
    let ticks = crate::io::plot::nice_ticks(z_lo / 1000.0, z_hi / 1000.0, 6);
    let step = if ticks.len() > 1 {
        ticks[1] - ticks[0]
    } else {
        1.0
    };
    for t in &ticks {
        let f = (t * 1000.0 - z_lo) / (z_hi - z_lo);
        let y = 10.0 + (1.0 - f) * f64::from(bar_h - 1);
        let label = crate::io::plot::tick_label(*t, step);
        crate::io::plot::draw_text(
            &mut img,
            i64::from(bar_x + 20),
            y as i64 - 4,
            &label,
            1,
            image::Rgb([0, 0, 0]),
        );
    }
    crate::io::plot::draw_text(
        &mut img,
        i64::from(bar_x),
        i64::from(bar_h + 11),
        "z µm",
        1,
        image::Rgb([0, 0, 0]),
    );
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nsr_option_parses_like_the_cli() {
        assert_eq!(parse_nsr("auto"), Ok(NsrMode::Auto));
        assert_eq!(parse_nsr(" AUTO "), Ok(NsrMode::Auto));
        assert_eq!(parse_nsr("auto*2.5"), Ok(NsrMode::AutoScaled(2.5)));
        assert_eq!(parse_nsr("1e-3"), Ok(NsrMode::Constant(1e-3)));
        assert_eq!(parse_nsr("0"), Ok(NsrMode::Constant(0.0)));
        for bad in ["auto*0", "auto*-1", "-1", "nan", "inf", "x", "", "auto*"] {
            assert!(parse_nsr(bad).is_err(), "{bad:?}");
        }
    }

    #[test]
    fn precheck_agrees_with_depth_map_on_range_and_parameters() {
        let prof =
            Profile::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/demo"))
                .unwrap();
        let cal = DepthCalibration::from_profile(&prof).unwrap();
        let (lo, hi) = cal.range_nm();
        let (h, w) = cal.channel_shape;
        let flat = Array2::<f32>::from_elem((h, w), 100.0);
        let ok = DepthOptions {
            z_min_nm: Some(lo),
            z_max_nm: Some(lo + 4.0 * 200.0),
            z_step_nm: Some(200.0),
            ..DepthOptions::default()
        };
        assert_eq!(precheck(&cal, &ok.params(&prof)).unwrap(), 5);
        let cases = [
            DepthOptions {
                z_min_nm: Some(lo - 500.0),
                ..ok.clone()
            },
            DepthOptions {
                z_max_nm: Some(hi + 500.0),
                z_min_nm: None,
                ..ok.clone()
            },
            DepthOptions {
                z_max_nm: Some(lo),
                ..ok.clone()
            },
            DepthOptions {
                sigma_px: 0.1,
                ..ok.clone()
            },
            DepthOptions {
                nsr: NsrMode::Constant(-1.0),
                ..ok.clone()
            },
            DepthOptions {
                z_step_nm: Some(1e-3),
                z_min_nm: None,
                z_max_nm: None,
                ..ok.clone()
            },
            DepthOptions {
                z_step_nm: Some(0.0),
                ..ok.clone()
            },
            DepthOptions {
                guided: Some(GuidedParams {
                    radius_px: 2,
                    eps: 0.0,
                }),
                ..ok.clone()
            },
        ];
        for o in &cases {
            let p = o.params(&prof);
            let a = precheck(&cal, &p).expect_err("precheck accepted a bad request");
            let b = depth_map(&cal, flat.view(), flat.view(), &p)
                .expect_err("depth_map accepted a bad request");
            assert_eq!(a.to_string(), b.to_string(), "{o:?}");
        }
    }
}
