//! `ckm score` and `ckm render`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use ckm::render::{render_png, RenderOptions};
use ckm::score::{score, ScoreParams, ScoreReport};

use super::finite;

/// Options of `ckm score`.
#[derive(Args, Debug, Clone)]
pub struct ScoreArgs {
    /// Ground truth (`truth.csv`: frame,x_nm,y_nm,z_nm,photons,background; frames 1-based).
    pub truth: PathBuf,
    /// Localisations (ThunderSTORM CSV, JSON or NDJSON).
    pub locs: PathBuf,
    /// Lateral matching gate (nm).
    #[arg(long, default_value_t = 250.0, value_parser = finite)]
    pub max_lateral_nm: f64,
    /// Axial matching gate (nm).
    #[arg(long, default_value_t = 500.0, value_parser = finite)]
    pub max_axial_nm: f64,
    /// Remove the constant lateral offset between localisations and truth before the RMSE (reported).
    #[arg(long)]
    pub remove_lateral_offset: bool,
    /// Only localisations with status 0 count.
    #[arg(long)]
    pub converged_only: bool,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Score a localisation table against ground truth.
pub fn report(a: &ScoreArgs) -> Result<ScoreReport> {
    let truth = ckm::table::read_truth_csv(&a.truth)
        .with_context(|| format!("reading {}", a.truth.display()))?;
    let mut locs = ckm::table::read_path(&a.locs)
        .with_context(|| format!("reading {}", a.locs.display()))?
        .rows;
    if a.converged_only {
        locs.retain(|l| l.status == 0);
    }
    let p = ScoreParams {
        max_lateral_nm: a.max_lateral_nm,
        max_axial_nm: Some(a.max_axial_nm),
        remove_lateral_offset: a.remove_lateral_offset,
        ..ScoreParams::default()
    };
    Ok(score(&truth, &locs, &p)?)
}

/// Run `ckm score`.
pub fn run(a: ScoreArgs) -> Result<()> {
    let r = report(&a)?;
    if a.json {
        println!("{}", serde_json::to_string(&r)?);
    } else {
        print!("{}", r.to_text());
    }
    Ok(())
}

/// Options of `ckm render`.
#[derive(Args, Debug, Clone)]
pub struct RenderArgs {
    /// Localisations (ThunderSTORM CSV, JSON or NDJSON).
    pub locs: PathBuf,
    /// Output PNG.
    #[arg(long)]
    pub out: PathBuf,
    /// Pixel size of the rendering (nm).
    #[arg(long, default_value_t = 10.0, value_parser = finite)]
    pub pixel_nm: f64,
    /// Histogram rendering instead of Gaussians.
    #[arg(long)]
    pub histogram: bool,
}

/// Run `ckm render`.
pub fn run_render(a: RenderArgs) -> Result<()> {
    let locs = ckm::table::read_path(&a.locs)
        .with_context(|| format!("reading {}", a.locs.display()))?
        .rows;
    let mut o = RenderOptions {
        pixel_nm: a.pixel_nm,
        ..RenderOptions::default()
    };
    if a.histogram {
        o.mode = ckm::render::RenderMode::Histogram;
    }
    render_png(&locs, &o, &a.out)?;
    eprintln!(
        "rendered {} localisations → {}",
        locs.len(),
        a.out.display()
    );
    Ok(())
}
