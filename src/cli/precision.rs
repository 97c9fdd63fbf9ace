//! `ckm precision A.csv [B.csv]`: experimental localisation precision from repeated acquisitions.
//!
//! Two acquisitions of the same (immobile) beads are paired by mutual nearest neighbours in 3D; in each z
//! bin the precision per axis is `σ = √(Σ(εᵢ − ε̄)² / (2(n − 1)))` with `ε = A − B` (thesis Eq. 4.8: the
//! difference of two independent localisations has twice the variance of one, hence the √2), and a
//! Kolmogorov–Smirnov test tells whether the standardised differences look normal
//! ([`ckm::analysis::score::repeat_precision`]). With one file and `--pair-by-frame`, frames 2k and 2k+1 (0-based;
//! CSV frames 1 & 2, 3 & 4, …) are the repeats ([`ckm::analysis::score::repeat_precision_alternate_frames`]).

use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Args;

use ckm::analysis::score::{
    repeat_precision, repeat_precision_alternate_frames, FramePairing, PrecisionParams,
};

use super::finite;

/// Options of `ckm precision`.
#[derive(Args, Debug, Clone)]
pub struct PrecisionArgs {
    /// First acquisition (ThunderSTORM CSV, JSON or NDJSON localisation table).
    #[arg(value_name = "A.csv")]
    pub a: PathBuf,
    /// Second acquisition of the same beads. Omit with --pair-by-frame.
    #[arg(value_name = "B.csv")]
    pub b: Option<PathBuf>,
    /// One table holding both acquisitions interleaved: frames 2k and 2k+1 (0-based; CSV frames 1 & 2,
    /// 3 & 4, …) are repeats of each other.
    #[arg(long, conflicts_with = "b")]
    pub pair_by_frame: bool,
    /// Pair localisations of A and B regardless of their frame numbers (two files only; default: only
    /// localisations with the same frame number pair, as in repeated z-stacks).
    #[arg(long, conflicts_with = "pair_by_frame")]
    pub any_frame: bool,
    /// Width of the z bins (nm).
    #[arg(long, default_value_t = 1000.0, value_parser = finite)]
    pub z_bin_nm: f64,
    /// Centre of one z bin (nm); bins are centred on origin + k·width.
    #[arg(long, default_value_t = 0.0, value_parser = finite, allow_negative_numbers = true)]
    pub z_bin_origin_nm: f64,
    /// Largest 3D distance between the two localisations of one bead (nm).
    #[arg(long, default_value_t = 1000.0, value_parser = finite)]
    pub max_distance_nm: f64,
    /// Bins with fewer pairs are not reported (≥ 2).
    #[arg(long, default_value_t = 3)]
    pub min_pairs: usize,
    /// Only localisations with status 0 (converged fits) are used.
    #[arg(long)]
    pub converged_only: bool,
    /// Print the report as JSON instead of a text table.
    #[arg(long)]
    pub json: bool,
}

fn read(path: &std::path::Path, converged_only: bool) -> Result<Vec<ckm::io::table::Localization>> {
    let mut rows = ckm::io::table::read_path(path)
        .with_context(|| format!("reading {}", path.display()))?
        .rows;
    if converged_only {
        rows.retain(|l| l.status == 0);
    }
    Ok(rows)
}

/// Run `ckm precision`.
pub fn run(a: PrecisionArgs) -> Result<()> {
    let params = PrecisionParams {
        max_distance_nm: a.max_distance_nm,
        z_bin_nm: a.z_bin_nm,
        z_bin_origin_nm: a.z_bin_origin_nm,
        frames: if a.any_frame {
            FramePairing::AnyFrame
        } else {
            FramePairing::SameFrame
        },
        min_pairs_per_bin: a.min_pairs,
    };
    params.validate()?;
    let report = match (&a.b, a.pair_by_frame) {
        (Some(b), false) => {
            let la = read(&a.a, a.converged_only)?;
            let lb = read(b, a.converged_only)?;
            repeat_precision(&la, &lb, &params)?
        }
        (None, true) => {
            let l = read(&a.a, a.converged_only)?;
            repeat_precision_alternate_frames(&l, &params)?
        }
        (Some(_), true) => bail!("give either B.csv or --pair-by-frame, not both"),
        (None, false) => bail!(
            "one table given: add the second acquisition B.csv, or --pair-by-frame if frames 2k and 2k+1 \
             of A are repeats"
        ),
    };
    if report.n_pairs == 0 {
        eprintln!(
            "warning: no pairs found within {} nm (are A and B the same beads, in the same frames?)",
            params.max_distance_nm
        );
    } else if report.bins.is_empty() {
        eprintln!(
            "warning: {} pairs found but no z bin has {} or more",
            report.n_pairs, params.min_pairs_per_bin
        );
    }
    if a.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        print!("{}", report.to_text());
    }
    Ok(())
}
