//! `ckm calibration plots CALDIR --out DIR`: diagnostic figures of a calibration profile (PNG).
//!
//! The figures are drawn by [`ckm::analysis::calibration_plots`]; everything is recomputed from the profile's files (`profile.json`, `fiducials.csv`, `psf_focus_*.tif`):
//! * `disparity_vs_z.png` — each bead's signed disparity `u·(p₂ − F(p₁))·pixel` (nm) per plane, with `F` the
//!   focus channel map and `u` the disparity direction, the per-plane mean, and the table curve `d(z)` over
//!   the usable range (and, lighter, over the whole stack);
//! * `z_residuals.png` — table z − stage z of every bead and plane inside the usable range (nm), with the
//!   per-plane rms; the overall rms is printed and matches the profile's `lut_residual_nm`;
//! * `lateral_shift.png` — both channels' lateral tables (x and y shift, px, relative to the turning point);
//! * `widths_vs_z.png` — median fitted σx, σy (px) of each channel per plane;
//! * `psf_focus.png` — the two in-focus PSFs side by side, log-scaled grey (three decades);
//! * `map_residuals.png` — bead positions at the focus plane (channel 1, px) with the focus map's residual
//!   vectors `p₂ − F(p₁)` (mean removed), magnified;
//! * `map_error.png` — the channel map's leave-one-out error across the channel-1 field (nm, heat map) with
//!   every bead pair the calibration found, marked by what became of it.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use ckm::analysis::calibration_plots::calibration_figures_of_dir;
use ckm::io::plot::save_image_png;

/// Options of `ckm calibration plots`.
#[derive(Args, Debug, Clone)]
pub struct PlotsArgs {
    /// Profile directory (written by `ckm calibrate`).
    #[arg(value_name = "CALDIR")]
    pub dir: PathBuf,
    /// Output directory for the PNG files (created if missing).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Figure width (px, 320…4096).
    #[arg(long, default_value_t = 900, value_parser = clap::value_parser!(u32).range(320..=4096))]
    pub width_px: u32,
    /// Figure height (px, 240…4096).
    #[arg(long, default_value_t = 600, value_parser = clap::value_parser!(u32).range(240..=4096))]
    pub height_px: u32,
}

/// Run `ckm calibration plots`.
pub fn run(a: PlotsArgs) -> Result<()> {
    let (p, figs) = calibration_figures_of_dir(&a.dir, a.width_px, a.height_px)?;
    super::ensure_dir(&a.out)?;
    let mut written: Vec<PathBuf> = Vec::new();
    for (name, img) in &figs.images {
        let path = a.out.join(format!("{name}.png"));
        save_image_png(img, &path).with_context(|| format!("writing {}", path.display()))?;
        written.push(path);
    }
    println!(
        "z residual rms {:.2} nm over {} bead-planes (profile: {:.2} nm)",
        figs.z_residual_rms_nm, figs.z_residual_count, p.summary.lut_residual_nm
    );
    for f in &written {
        println!("{}", f.display());
    }
    Ok(())
}
