//! `ckm depthmap`: dense depth map, extended-depth-of-field intensity and confidence of an extended scene.

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;

use ckm::depthmap::output::{self, DepthOptions};
use ckm::depthmap::{DepthCalibration, GuidedParams, IntensityMode, NsrMode};
use ckm::profile::Profile;

use super::finite;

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
    /// Intensity image: `fused` (default: two-channel Wiener fusion at each pixel's depth) or `in-focus`
    /// (the recovery of the channel whose focal plane is nearer, thesis Eq. 2.84).
    #[arg(long, default_value = "fused", value_parser = parse_intensity)]
    pub intensity: IntensityMode,
    /// Switch off the noise-adaptive smoothing of the depth map (on by default: the depth-guided filter with
    /// each pixel's predicted depth noise as ε; `depth.tif` is then the raw per-pixel depth).
    #[arg(long)]
    pub no_adaptive_smoothing: bool,
    /// σ (px) of the prior-aligned second aggregation pass, which re-aggregates every neighbour's cost at its
    /// own first-pass depth (removes the slope bias of the first pass); 0 = off.
    #[arg(long, default_value_t = ckm::depthmap::ALIGNED_SIGMA_PX, value_parser = finite)]
    pub aligned_sigma_px: f64,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
}

/// Parse `auto`, `auto*C` or a number (the library's parser, shared with the service).
fn parse_nsr(s: &str) -> Result<NsrMode, String> {
    output::parse_nsr(s)
}

/// Parse `fused` or `in-focus`.
fn parse_intensity(s: &str) -> Result<IntensityMode, String> {
    output::parse_intensity(s)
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
    let frames = ckm::io::tiff::read_stack(&a.frame)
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
    output::check_frame(&prof, frame.view()).with_context(|| a.frame.display().to_string())?;
    let opts = DepthOptions {
        z_min_nm: a.z_min_nm,
        z_max_nm: a.z_max_nm,
        z_step_nm: a.z_step_nm,
        sigma_px: a.sigma_px,
        nsr: a.nsr,
        guided: (a.guided_radius_px > 0).then_some(GuidedParams {
            radius_px: a.guided_radius_px,
            eps: a.guided_eps,
        }),
        response_correction: a.response_correction,
        intensity: a.intensity,
        adaptive_smoothing: !a.no_adaptive_smoothing,
        aligned_sigma_px: a.aligned_sigma_px,
    };
    let run = output::run(&prof, &cal, frame.view(), &opts)?;
    let (r, secs) = (&run.result, run.seconds);
    let summary = output::summary_json(r, &run.params, secs);
    output::write_outputs(&a.out, r, &summary)?;
    eprintln!(
        "depth map {}×{} px over {} depths ({:.0} … {:.0} nm) in {secs:.2} s; {:.0} % confident → {}",
        r.depth_nm.ncols(),
        r.depth_nm.nrows(),
        r.depths_nm.len(),
        r.depths_nm.first().copied().unwrap_or(f64::NAN),
        r.depths_nm.last().copied().unwrap_or(f64::NAN),
        100.0 * output::confident_fraction(r),
        a.out.display()
    );
    Ok(())
}
