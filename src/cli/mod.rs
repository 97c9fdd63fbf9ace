//! Subcommands of the `ckm` binary.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};

use ckm::instrument::setup::Setup;

mod bench;
mod calibrate;
mod crlb;
mod demo;
mod depthmap;
mod design;
mod drift;
mod fitrois;
mod localize;
mod plots;
mod precision;
mod score;
mod serve;
mod simulate;

/// CKM: 3D localisation for biplane cubic-phase-mask microscopy (complementary kernel matching).
///
/// Units: nanometres on the object side unless an option says `px`; photons are detected photoelectrons.
#[derive(Parser, Debug)]
#[command(name = "ckm", version, about, long_about = None, propagate_version = true)]
pub struct Cli {
    /// What to do.
    #[command(subcommand)]
    pub command: Command,
}

/// Subcommands.
#[derive(Subcommand, Debug)]
pub enum Command {
    /// Run the main job on built-in defaults into ./ckm-demo/: simulate a calibration stack and a movie, print
    /// the Cramér–Rao bound.
    Demo(demo::DemoArgs),
    /// Simulate the instrument (calibration z-stacks, movies of blinking emitters).
    #[command(subcommand)]
    Simulate(simulate::SimulateCommand),
    /// Cramér–Rao lower bound of 3D localisation per depth (shot noise plus the setup camera's read noise and
    /// ADU rounding, thesis §2.5).
    Crlb(crlb::CrlbArgs),
    /// Design the instrument: the Cramér–Rao bound over a grid of cubic-mask strengths × biplane plane
    /// separations (mean per axis, disparity responsivity, usable depth range, optimum and Pareto front).
    Design(design::DesignArgs),
    /// Calibrate from a through-focus bead stack: PSFs, channel maps, disparity→z and lateral tables.
    Calibrate(calibrate::CalibrateArgs),
    /// Localise emitters in 3D in frame stacks with a calibration profile.
    Localize(localize::LocalizeArgs),
    /// Dense depth map, extended-depth-of-field intensity and confidence of an extended scene from one
    /// biplane frame (thesis §2.6.1): depth.tif, intensity.tif, confidence.tif, preview.png, summary.json.
    Depthmap(depthmap::DepthmapArgs),
    /// Correct stage drift in 3D (fiducial-free from the localisations, or from fiducials); writes the
    /// corrected table, drift.csv, a plot and the drift's own precision.
    Drift(drift::DriftArgs),
    /// Merge the repeated localisations of one blinking event into one row (precision-weighted means).
    Merge(drift::MergeArgs),
    /// Score localisations against ground truth (SMLM Challenge 2016 metrics).
    Score(score::ScoreArgs),
    /// Render a super-resolution image (PNG) coloured by z.
    Render(score::RenderArgs),
    /// Experimental precision (nm) per z bin from two acquisitions of the same beads (thesis Eq. 4.8), with a
    /// Kolmogorov–Smirnov normality test.
    Precision(precision::PrecisionArgs),
    /// Fit one emitter per page of a stack of square ROIs (LM fitter); writes x, y (px), widths, photons.
    #[command(name = "fit-rois")]
    FitRois(fitrois::FitRoisArgs),
    /// Inspect calibration profiles.
    #[command(subcommand)]
    Calibration(calibrate::CalibrationCommand),
    /// Benchmarks that print throughput (see BENCHMARKS.md).
    #[command(subcommand)]
    Bench(bench::BenchCommand),
    /// Run the HTTP service (calibrations, localisation jobs, live sessions) on a local address.
    Serve(serve::ServeArgs),
}

/// Run a parsed command line.
pub fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Demo(a) => demo::run(a),
        Command::Simulate(c) => simulate::run(c),
        Command::Crlb(a) => crlb::run(a),
        Command::Design(a) => design::run(a),
        Command::Calibrate(a) => calibrate::run(a).map(|_| ()),
        Command::Calibration(c) => calibrate::run_calibration(c),
        Command::Localize(a) => localize::run_cli(a).map(|_| ()),
        Command::Depthmap(a) => depthmap::run(a),
        Command::Drift(a) => drift::run(a),
        Command::Merge(a) => drift::run_merge(a),
        Command::Score(a) => score::run(a),
        Command::Render(a) => score::run_render(a),
        Command::Precision(a) => precision::run(a),
        Command::FitRois(a) => fitrois::run(a),
        Command::Bench(c) => bench::run(c),
        Command::Serve(a) => serve::run(a),
    }
}

/// The `--setup` option shared by commands that need the instrument.
#[derive(Args, Debug, Clone)]
pub struct SetupArg {
    /// Instrument setup file (`setup.json`, docs/conventions.md). Default: the built-in thesis instrument
    /// (40×, 0.5 NA, 532 nm, 162.5 nm pixels, α = 3 waves, channels at ∓3850 nm).
    #[arg(long, value_name = "FILE")]
    pub setup: Option<PathBuf>,
}

impl SetupArg {
    /// Load the setup (or the built-in default).
    pub fn load(&self) -> Result<Setup> {
        match &self.setup {
            Some(p) => Setup::load(p).map_err(|e| anyhow::anyhow!("{e}")),
            None => Ok(Setup::demo()),
        }
    }
}

/// Parse `WxH` (e.g. `128x128`) into (width, height) px.
pub fn parse_size(s: &str) -> Result<(usize, usize), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected WIDTHxHEIGHT, got {s:?}"))?;
    let w: usize = w
        .trim()
        .parse()
        .map_err(|_| format!("bad width in {s:?}"))?;
    let h: usize = h
        .trim()
        .parse()
        .map_err(|_| format!("bad height in {s:?}"))?;
    if w < 8 || h < 8 || w > 8192 || h > 8192 {
        return Err(format!("size {w}x{h} out of range 8…8192"));
    }
    Ok((w, h))
}

/// Parse a finite f64 (rejects NaN and ±inf at the command line).
pub fn finite(s: &str) -> Result<f64, String> {
    let v: f64 = s
        .trim()
        .parse()
        .map_err(|_| format!("not a number: {s:?}"))?;
    if !v.is_finite() {
        return Err(format!("must be finite, got {s}"));
    }
    Ok(v)
}

/// Create a directory (and parents), with a clear error naming the directory and, when a file is in
/// the way, which one.
pub fn ensure_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| {
        let blocker = dir
            .ancestors()
            .find(|a| !a.as_os_str().is_empty() && a.exists() && !a.is_dir());
        match blocker {
            Some(f) => anyhow::anyhow!(
                "cannot create directory {}: {} is a file, not a directory; choose another output path",
                dir.display(),
                f.display()
            ),
            None => anyhow::anyhow!("cannot create directory {}: {e}", dir.display()),
        }
    })
}

/// Write pretty JSON atomically.
pub fn write_json(path: &Path, value: &serde_json::Value) -> Result<()> {
    let text = serde_json::to_string_pretty(value)?;
    ckm::util::write_atomic(path, text.as_bytes())
        .with_context(|| format!("writing {}", path.display()))
}

/// A progress bar on stderr (hidden when stderr is not a terminal).
pub fn progress(len: u64, what: &str) -> indicatif::ProgressBar {
    let pb = indicatif::ProgressBar::new(len);
    let style = indicatif::ProgressStyle::with_template(
        "{msg:>12} [{bar:40}] {pos}/{len} ({per_sec}, eta {eta})",
    )
    .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
    .progress_chars("=> ");
    pb.set_style(style);
    pb.set_message(what.to_string());
    pb
}

/// Output format of tables printed by commands.
#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum OutputFormat {
    /// Human-readable text.
    Text,
    /// JSON.
    Json,
}
