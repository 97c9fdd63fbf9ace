//! `ckm score` and `ckm render`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use ckm::analysis::render::{render_png, RenderOptions};
use ckm::analysis::score::{ideal_scores_for_setup, score, ScoreParams, ScoreReport};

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
    /// Also report the ideal scores of a CRLB-efficient estimator that finds every emitter, from the bound of
    /// this setup (biplane, photons and backgrounds as nuisance parameters, the camera's read noise, ADU
    /// rounding and EM excess noise as in `ckm crlb`) at each true emitter's photons, background and z; with
    /// more than 8 distinct backgrounds the bound is interpolated between 8 levels over their range.
    #[arg(long, value_name = "SETUP")]
    pub ideal_setup: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// Score a localisation table against ground truth.
pub fn report(a: &ScoreArgs) -> Result<ScoreReport> {
    let truth = ckm::io::table::read_truth_csv(&a.truth)
        .with_context(|| format!("reading {}", a.truth.display()))?;
    let mut locs = ckm::io::table::read_path(&a.locs)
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
    let ideal = match &a.ideal_setup {
        Some(path) => {
            let setup =
                ckm::instrument::setup::Setup::load(path).map_err(|e| anyhow::anyhow!("{e}"))?;
            let truth = ckm::io::table::read_truth_csv(&a.truth)
                .with_context(|| format!("reading {}", a.truth.display()))?;
            let p = ScoreParams {
                max_lateral_nm: a.max_lateral_nm,
                max_axial_nm: Some(a.max_axial_nm),
                ..ScoreParams::default()
            };
            Some(ideal_scores_for_setup(&truth, &setup, &p)?)
        }
        None => None,
    };
    if a.json {
        let mut v = serde_json::to_value(&r)?;
        if let (Some(i), Some(obj)) = (ideal, v.as_object_mut()) {
            obj.insert("ideal".into(), serde_json::to_value(i)?);
        }
        println!("{v}");
    } else {
        print!("{}", r.to_text());
        if let Some(i) = ideal {
            println!(
                "ideal (CRLB-efficient, finds every emitter): Jaccard {:.2} %   recall = precision {:.2} %",
                i.jaccard, i.recall
            );
        }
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
    let locs = ckm::io::table::read_path(&a.locs)
        .with_context(|| format!("reading {}", a.locs.display()))?
        .rows;
    let mut o = RenderOptions {
        pixel_nm: a.pixel_nm,
        ..RenderOptions::default()
    };
    if a.histogram {
        o.mode = ckm::analysis::render::RenderMode::Histogram;
    }
    render_png(&locs, &o, &a.out)?;
    eprintln!(
        "rendered {} localisations → {}",
        locs.len(),
        a.out.display()
    );
    Ok(())
}
