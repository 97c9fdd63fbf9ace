//! `ckm depthmap`: dense depth map, extended-depth-of-field intensity and confidence of an extended scene.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::Args;
use serde_json::json;

use ckm::depthmap::{
    channels_photons, depth_map, preview_image, DepthCalibration, DepthParams, DepthResult,
    GuidedParams, NsrMode,
};
use ckm::profile::Profile;

use super::{ensure_dir, finite, write_json};

/// Options of `ckm depthmap`.
#[derive(Args, Debug, Clone)]
pub struct DepthmapArgs {
    /// One biplane camera frame (TIFF; the first page unless --page), full frame as calibrated.
    #[arg(value_name = "FRAME.tif")]
    pub frame: PathBuf,
    /// Calibration profile directory (from `ckm calibrate`; needs its PSF stacks and plane maps).
    #[arg(long, value_name = "CALDIR")]
    pub calibration: PathBuf,
    /// Output directory: depth.tif, intensity.tif, confidence.tif, preview.png, summary.json.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Page of the TIFF to use (1-based).
    #[arg(long, default_value_t = 1)]
    pub page: usize,
    /// First depth of the sweep (nm, calibration z). Default: first usable calibration plane.
    #[arg(long, value_parser = finite, allow_negative_numbers = true)]
    pub z_min_nm: Option<f64>,
    /// Last depth of the sweep (nm). Default: last usable calibration plane.
    #[arg(long, value_parser = finite, allow_negative_numbers = true)]
    pub z_max_nm: Option<f64>,
    /// Depth step of the sweep (nm). Default: the calibration plane spacing; finer steps interpolate PSFs.
    #[arg(long, value_parser = finite)]
    pub z_step_nm: Option<f64>,
    /// σ of the Gaussian cost aggregation (px, thesis Eq. 2.77).
    #[arg(long, default_value_t = 6.0, value_parser = finite)]
    pub sigma_px: f64,
    /// Wiener NSR: `auto` (default: depth-dependent, from the calibrated PSFs and the frame's noise), `auto*C`
    /// (the automatic profile scaled by C) or a constant for every depth and channel (e.g. 1e-3).
    #[arg(long, default_value = "auto", value_parser = parse_nsr)]
    pub nsr: NsrMode,
    /// Guided-filter smoothing of the depth map weighted by confidence: window radius (px); 0 = off.
    #[arg(long, default_value_t = 0)]
    pub guided_radius_px: usize,
    /// Guided-filter ε (in units of the squared 1–99 % intensity range).
    #[arg(long, default_value_t = 0.01, value_parser = finite)]
    pub guided_eps: f64,
    /// Correct the depth scale by the matcher's response to synthetic planes rendered with the calibration's
    /// own PSFs and maps (off by default; slower).
    #[arg(long)]
    pub response_correction: bool,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// Parse `auto`, `auto*C` or a number.
fn parse_nsr(s: &str) -> Result<NsrMode, String> {
    let t = s.trim();
    if t.eq_ignore_ascii_case("auto") {
        return Ok(NsrMode::Auto);
    }
    if let Some(c) = t.strip_prefix("auto*") {
        let v = finite(c)?;
        if v <= 0.0 {
            return Err(format!("scale must be > 0, got {v}"));
        }
        return Ok(NsrMode::AutoScaled(v));
    }
    let v = finite(t)?;
    if v < 0.0 {
        return Err(format!("NSR must be ≥ 0, got {v}"));
    }
    Ok(NsrMode::Constant(v))
}

/// The `summary.json` of a depth-map run.
pub fn summary_json(r: &DepthResult, params: &DepthParams, seconds: f64) -> serde_json::Value {
    let n = r.confidence.len().max(1) as f64;
    let confident = r.confidence.iter().filter(|&&c| c >= 0.5).count() as f64 / n;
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
        "fft_canvas_px": [r.canvas_px.1, r.canvas_px.0],
        "confident_fraction": confident,
        "confident_depth_nm": {"p05": q(0.05), "median": q(0.5), "p95": q(0.95)},
        "seconds": seconds,
        "conventions": "depth.tif: nm, calibration z; intensity.tif: photons per pixel (channel-1 scale); \
            confidence.tif: 0…1; all per pixel of the first channel's region, cubic-mask translation removed",
    })
}

/// Write the five outputs of a depth-map run into `dir`.
pub fn write_outputs(dir: &Path, r: &DepthResult, summary: &serde_json::Value) -> Result<()> {
    ensure_dir(dir)?;
    let w = |name: &str, img: &ndarray::Array2<f32>| -> Result<()> {
        let p = dir.join(name);
        ckm::tiff_io::write_stack_f32(&p, std::slice::from_ref(img))
            .with_context(|| format!("writing {}", p.display()))
    };
    w("depth.tif", &r.depth_nm)?;
    w("intensity.tif", &r.intensity)?;
    w("confidence.tif", &r.confidence)?;
    let png = preview_image(r);
    ckm::plot::save_image_png(&png, &dir.join("preview.png")).context("writing preview.png")?;
    write_json(&dir.join("summary.json"), summary)
}

/// Run `ckm depthmap`.
pub fn run(a: DepthmapArgs) -> Result<()> {
    if let Some(n) = a.threads {
        if n == 0 {
            bail!("--threads must be ≥ 1");
        }
        // Only the first call can set the global pool; later calls keep it.
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build_global();
    }
    let prof = Profile::load(&a.calibration)
        .with_context(|| format!("loading calibration {}", a.calibration.display()))?;
    let cal = DepthCalibration::from_profile(&prof)?;
    let frames = ckm::tiff_io::read_stack(&a.frame)
        .with_context(|| format!("reading {}", a.frame.display()))?;
    if a.page == 0 || a.page > frames.len() {
        bail!(
            "--page {} out of range: {} has {} page(s)",
            a.page,
            a.frame.display(),
            frames.len()
        );
    }
    let frame = &frames[a.page - 1];
    let (fw, fh) = prof.frame_size_px;
    if frame.dim() != (fh, fw) {
        bail!(
            "{}: frame is {}×{} px (width×height) but the calibration is for {fw}×{fh} px frames",
            a.frame.display(),
            frame.ncols(),
            frame.nrows()
        );
    }
    let [c1, c2] = channels_photons(frame.view(), &prof.rects, &prof.setup.camera)?;
    let params = DepthParams {
        z_min_nm: a.z_min_nm,
        z_max_nm: a.z_max_nm,
        z_step_nm: a.z_step_nm,
        sigma_px: a.sigma_px,
        nsr: a.nsr,
        read_noise_e: prof.setup.camera.read_noise_e,
        guided: (a.guided_radius_px > 0).then_some(GuidedParams {
            radius_px: a.guided_radius_px,
            eps: a.guided_eps,
        }),
        response_correction: a.response_correction,
    };
    let t0 = Instant::now();
    let r = depth_map(&cal, c1.view(), c2.view(), &params)?;
    let secs = t0.elapsed().as_secs_f64();
    let summary = summary_json(&r, &params, secs);
    write_outputs(&a.out, &r, &summary)?;
    eprintln!(
        "depth map {}×{} px over {} depths ({:.0} … {:.0} nm) in {secs:.2} s; {:.0} % confident → {}",
        r.depth_nm.ncols(),
        r.depth_nm.nrows(),
        r.depths_nm.len(),
        r.depths_nm.first().copied().unwrap_or(f64::NAN),
        r.depths_nm.last().copied().unwrap_or(f64::NAN),
        100.0 * summary["confident_fraction"].as_f64().unwrap_or(0.0),
        a.out.display()
    );
    Ok(())
}
