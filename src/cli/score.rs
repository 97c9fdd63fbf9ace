//! `ckm score` and `ckm render`.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::Args;

use ckm::analysis::render::{render_png, RenderOptions};
use ckm::analysis::score::{score, ScoreParams, ScoreReport};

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
    /// this setup (biplane, photons and backgrounds as nuisance parameters) at each true emitter's photons,
    /// background and z (read noise enters as extra background; an EM excess factor is not modelled).
    #[arg(long, value_name = "SETUP")]
    pub ideal_setup: Option<PathBuf>,
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// The bound on a depth grid: (z in nm, [σx, σy, σz] in nm where the Fisher matrix is regular).
type BoundTable = (Vec<f64>, Vec<Option<[f64; 3]>>);

/// Ideal scores of `truth` for the biplane CRLB of `setup`: the bound is computed on a grid of photon counts
/// (log-spaced over the truth's range), each distinct background and depths every 250 nm over the truth's
/// range, then interpolated bilinearly in (ln photons, z).
pub fn ideal(
    truth: &[ckm::io::table::TruthRow],
    setup: &ckm::instrument::setup::Setup,
    p: &ScoreParams,
) -> Result<ckm::analysis::score::IdealScores> {
    use ckm::instrument::crlb::{channels_for, compute, CrlbConfig, CrlbParams};
    if truth.is_empty() {
        anyhow::bail!("the truth table is empty");
    }
    let fin = |v: f64| v.is_finite();
    let (mut nmin, mut nmax, mut zmin, mut zmax) =
        (f64::INFINITY, 0.0f64, f64::INFINITY, f64::NEG_INFINITY);
    let mut backgrounds: Vec<f64> = Vec::new();
    for t in truth {
        if !(fin(t.photons)
            && t.photons > 0.0
            && fin(t.z_nm)
            && fin(t.background)
            && t.background >= 0.0)
        {
            anyhow::bail!("truth row with invalid photons / z / background: {t:?}");
        }
        nmin = nmin.min(t.photons);
        nmax = nmax.max(t.photons);
        zmin = zmin.min(t.z_nm);
        zmax = zmax.max(t.z_nm);
        if !backgrounds
            .iter()
            .any(|b| (b - t.background).abs() <= 1e-9 * (1.0 + b))
        {
            backgrounds.push(t.background);
        }
    }
    if backgrounds.len() > 8 {
        anyhow::bail!(
            "--ideal-setup supports up to 8 distinct backgrounds, the truth has {}",
            backgrounds.len()
        );
    }
    let photon_grid: Vec<f64> = if nmax / nmin < 1.0001 {
        vec![nmin]
    } else {
        (0..7)
            .map(|i| nmin * (nmax / nmin).powf(f64::from(i) / 6.0))
            .collect()
    };
    let step = 250.0;
    let z0 = (zmin / step).floor() * step;
    let z1 = ((zmax / step).ceil() * step).max(z0 + step);
    let base = ckm::instrument::simulate::pupil_from_setup(setup);
    let offsets = [
        setup.channels[0].focus_offset_nm,
        setup.channels[1].focus_offset_nm,
    ];
    let channels = channels_for(CrlbConfig::Biplane, &base, offsets);
    // Read noise as extra Poisson-like background (the usual shifted-Poisson approximation).
    let read_var = setup.camera.read_noise_e * setup.camera.read_noise_e;
    // tables[b][n] = (z grid, σ per z)
    let mut tables: Vec<Vec<BoundTable>> = Vec::new();
    for &b in &backgrounds {
        let mut row = Vec::new();
        for &n in &photon_grid {
            let r = compute(
                "biplane",
                &channels,
                &CrlbParams {
                    pixel_nm: setup.pixel_size_nm,
                    photons: n,
                    background: b + read_var,
                    z_min_nm: z0,
                    z_max_nm: z1,
                    z_step_nm: step,
                    roi_px: None,
                    nuisance: true,
                },
            )?;
            let s: Vec<Option<[f64; 3]>> = (0..r.z_nm.len())
                .map(
                    |i| match (r.sigma_x_nm[i], r.sigma_y_nm[i], r.sigma_z_nm[i]) {
                        (Some(x), Some(y), Some(z)) => Some([x, y, z]),
                        _ => None,
                    },
                )
                .collect();
            row.push((r.z_nm, s));
        }
        tables.push(row);
    }
    let at = |tab: &BoundTable, z: f64| -> Option<[f64; 3]> {
        let (zs, s) = tab;
        let i = zs
            .partition_point(|&v| v <= z)
            .clamp(1, zs.len().max(2) - 1);
        if zs.len() < 2 {
            return s.first().copied().flatten();
        }
        let t = ((z - zs[i - 1]) / (zs[i] - zs[i - 1])).clamp(0.0, 1.0);
        let (a, b) = (s[i - 1]?, s[i]?);
        Some(std::array::from_fn(|k| a[k] + t * (b[k] - a[k])))
    };
    let bound = |photons: f64, background: f64, z: f64| -> Option<[f64; 3]> {
        let bi = backgrounds
            .iter()
            .position(|b| (b - background).abs() <= 1e-9 * (1.0 + b))?;
        let row = &tables[bi];
        if row.len() == 1 {
            return at(&row[0], z);
        }
        let ln = |v: f64| v.ln();
        let u = (ln(photons) - ln(photon_grid[0])) / (ln(photon_grid[1]) - ln(photon_grid[0]));
        let j = (u.floor() as usize).min(row.len() - 2);
        let t = (u - j as f64).clamp(0.0, 1.0);
        let (a, b) = (at(&row[j], z)?, at(&row[j + 1], z)?);
        Some(std::array::from_fn(|k| a[k] + t * (b[k] - a[k])))
    };
    Ok(ckm::analysis::score::ideal_scores(truth, p, bound)?)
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
            Some(ideal(&truth, &setup, &p)?)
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
