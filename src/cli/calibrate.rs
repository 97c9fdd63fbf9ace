//! `ckm calibrate` and `ckm calibration show|plots`.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, Subcommand};

use ckm::analysis::calibration_report::bead_table;
use ckm::calibrate::{calibrate, CalibrateParams, Stage, ZAxis};
use ckm::instrument::setup::Setup;
use ckm::profile::beads::{BeadEntry, BeadStatus};
use ckm::profile::Profile;

use super::finite;

/// Options of `ckm calibrate`.
#[derive(Args, Debug, Clone)]
pub struct CalibrateArgs {
    /// Through-focus stack of a flat bead layer (multi-page TIFF; u8/u16/u32/f32), both channels per frame.
    #[arg(value_name = "STACK.tif")]
    pub stack: PathBuf,
    /// Instrument setup. Default: `setup.json` next to the stack if present, else the built-in thesis setup.
    #[arg(long, value_name = "FILE")]
    pub setup: Option<PathBuf>,
    /// Depth of the bead layer in the first frame (nm).
    #[arg(long, value_parser = finite, allow_negative_numbers = true, required_unless_present = "z_file")]
    pub z_start_nm: Option<f64>,
    /// Depth step between frames (nm).
    #[arg(long, value_parser = finite, allow_negative_numbers = true, required_unless_present = "z_file")]
    pub z_step_nm: Option<f64>,
    /// One depth per frame (nm), one number per line (a header line is allowed); replaces --z-start/step.
    #[arg(long, value_name = "z.csv", conflicts_with_all = ["z_start_nm", "z_step_nm"])]
    pub z_file: Option<PathBuf>,
    /// Output profile directory.
    #[arg(long, value_name = "CALDIR")]
    pub out: PathBuf,
    /// Replace an existing profile directory.
    #[arg(long)]
    pub force: bool,
    /// Print the summary as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Wiener noise-to-signal ratio of the deconvolution (localisation uses the same).
    #[arg(long, default_value_t = 0.02, value_parser = finite)]
    pub nsr: f64,
    /// PSF window side (px, odd). Default: from the model PSF's extent.
    #[arg(long)]
    pub psf_window_px: Option<usize>,
    /// Window side (px, odd, ≥ the PSF window) of the spline PSF of `--method spline-mle`. Default: 2.5 ×
    /// the PSF window (the cubic PSF's halo over the whole depth range), at most 2.4 × the smallest bead
    /// spacing (closer neighbours corrupt larger stacks) and the channel side.
    #[arg(long)]
    pub spline_window_px: Option<usize>,
    /// Fit window side on deconvolved images (px, odd).
    #[arg(long, default_value_t = 11)]
    pub fit_window_px: usize,
    /// Field sections of the per-section disparity tables, NXxNY.
    #[arg(long, default_value = "3x3", value_parser = parse_sections)]
    pub sections: (usize, usize),
}

fn parse_sections(s: &str) -> Result<(usize, usize), String> {
    let (a, b) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected NXxNY, got {s:?}"))?;
    let a: usize = a
        .parse()
        .map_err(|_| format!("bad section count in {s:?}"))?;
    let b: usize = b
        .parse()
        .map_err(|_| format!("bad section count in {s:?}"))?;
    if a == 0 || b == 0 || a > 32 || b > 32 {
        return Err("section counts must be 1…32".into());
    }
    Ok((a, b))
}

/// `ckm calibration …`.
#[derive(Subcommand, Debug)]
pub enum CalibrationCommand {
    /// Print a profile's summary.
    Show(ShowArgs),
    /// Write diagnostic figures (PNG) of a profile: disparity and z error vs z, lateral tables, widths,
    /// in-focus PSFs, focus-map residuals.
    Plots(super::plots::PlotsArgs),
}

/// Options of `ckm calibration show`.
#[derive(Args, Debug)]
pub struct ShowArgs {
    /// Profile directory.
    pub dir: PathBuf,
    /// JSON instead of text.
    #[arg(long)]
    pub json: bool,
    /// Also list every bead pair the calibration found: what became of it (used, edge, crowded, aggregate,
    /// lost, no-focus), where it is (px), on how many planes it was tracked, its channel-map leave-one-out
    /// error and the global affine's (nm, inside or on the hull of the others) and its depth error (nm rms).
    #[arg(long)]
    pub beads: bool,
}

fn read_z_file(p: &Path) -> Result<Vec<f64>> {
    let text = std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
    let mut z = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let t = line.split(',').next().unwrap_or("").trim();
        if t.is_empty() {
            continue;
        }
        match t.parse::<f64>() {
            Ok(v) if v.is_finite() => z.push(v),
            _ if i == 0 && z.is_empty() => continue,
            _ => bail!(
                "{}: line {}: not a finite number: {t:?}",
                p.display(),
                i + 1
            ),
        }
    }
    Ok(z)
}

/// Load the setup for a stack: explicit, next to the stack, or built-in.
pub fn setup_for(explicit: &Option<PathBuf>, stack: &Path) -> Result<Setup> {
    if let Some(p) = explicit {
        return Setup::load(p).map_err(|e| anyhow::anyhow!("{e}"));
    }
    let near = stack.parent().unwrap_or(Path::new(".")).join("setup.json");
    if near.exists() {
        eprintln!("using setup {}", near.display());
        return Setup::load(&near).map_err(|e| anyhow::anyhow!("{e}"));
    }
    eprintln!("no --setup and no setup.json next to the stack: using the built-in thesis setup");
    Ok(Setup::demo())
}

/// Human-readable summary.
pub fn summary_text(p: &Profile) -> String {
    let s = &p.summary;
    format!(
        "calibration {id} ({planes} planes, {beads} beads used; detected {d0}/{d1}, paired {pa}, rejected: \
         {re} edge, {rn} crowded, {ra} aggregates{lost})\n\
         turning points: {t0:.0} nm, {t1:.0} nm (separation {sep:.0} nm); nominal focus {zf:.0} nm\n\
         responsivity: {r:.4} nm/nm = {rp:.3} px/µm; usable z range {lo:.0} … {hi:.0} nm\n\
         channel map: {mm} (chosen by leave-one-out); per-plane residual {mr:.2} nm, leave-one-out {ml:.2} nm \
         inside the beads' hull, {mh:.2} nm on it (global affine {al:.2} nm)\n\
         disparity table: {deg}, residual {lr:.1} nm rms on the beads (slope {ls:.4}); {sec} sections \
         with their own table\n",
        id = s.id,
        planes = s.planes,
        beads = s.beads_used,
        d0 = s.beads_detected[0],
        d1 = s.beads_detected[1],
        pa = s.beads_paired,
        re = s.beads_rejected_edge,
        rn = s.beads_rejected_neighbour,
        ra = s.beads_rejected_aggregate,
        lost = lost_text(&s.beads),
        t0 = s.channel_focus_nm[0],
        t1 = s.channel_focus_nm[1],
        sep = s.focus_separation_nm,
        zf = s.nominal_focus_nm,
        r = s.responsivity_nm_per_nm,
        rp = s.responsivity_px_per_um,
        lo = s.usable_z_range_nm[0],
        hi = s.usable_z_range_nm[1],
        mr = s.map_residual_nm,
        mm = s.map_model,
        ml = s.map_loo_residual_nm,
        mh = s.map_loo_hull_nm,
        al = s.affine_loo_residual_nm,
        deg = s.z_table_curve,
        lr = s.lut_residual_nm,
        ls = s.lut_slope,
        sec = s.sections_with_table,
    ) + &match s.model_lateral_offset_nm {
        Some([x, y]) => format!(
            "absolute centring (PSF model): localisations offset by x {x:.1} nm, y {y:.1} nm, removed by \
             ckm localize\n"
        ),
        None => "absolute centring: not predicted (older profile); positions keep the PSF's centring\n".into(),
    } + &match &p.spline {
        Some(sp) => {
            let (w, h) = sp.psf[0].window_px();
            format!("spline PSF (--method spline-mle): {w}×{h} px window\n")
        }
        None => String::new(),
    } + &s
        .warnings
        .iter()
        .map(|w| format!("warning: {w}\n"))
        .collect::<String>()
}

/// ", N lost in tracking, M without a focus position" from the bead ledger (empty when none).
fn lost_text(beads: &[BeadEntry]) -> String {
    let n = |st: BeadStatus| beads.iter().filter(|b| b.status == st).count();
    let mut t = String::new();
    if n(BeadStatus::Lost) > 0 {
        t += &format!("; {} lost in tracking", n(BeadStatus::Lost));
    }
    if n(BeadStatus::NoFocus) > 0 {
        t += &format!("; {} without a focus position", n(BeadStatus::NoFocus));
    }
    t
}

/// Run `ckm calibrate`; returns the profile.
pub fn run(a: CalibrateArgs) -> Result<Profile> {
    let setup = setup_for(&a.setup, &a.stack)?;
    let z = match (&a.z_file, a.z_start_nm, a.z_step_nm) {
        (Some(f), _, _) => ZAxis::List(read_z_file(f)?),
        (None, Some(start_nm), Some(step_nm)) => ZAxis::Uniform { start_nm, step_nm },
        _ => bail!("give --z-start-nm and --z-step-nm, or --z-file"),
    };
    if a.out.exists() && !a.force {
        bail!("{} exists (use --force to replace it)", a.out.display());
    }
    let frames = ckm::io::tiff::read_stack(&a.stack)
        .with_context(|| format!("reading {}", a.stack.display()))?;
    let sha = ckm::util::sha256_file(&a.stack).ok();
    let params = CalibrateParams {
        nsr: a.nsr,
        psf_window_px: a.psf_window_px,
        spline_window_px: a.spline_window_px,
        fit_window_px: a.fit_window_px,
        sections: a.sections,
        ..CalibrateParams::default()
    };
    let pb = super::progress(frames.len() as u64, "calibrate");
    let progress = |st: Stage, done: usize, total: usize| {
        let msg = match st {
            Stage::Load => "load",
            Stage::Deconvolve(1) | Stage::Fit(1) => "pass 1",
            Stage::Deconvolve(_) | Stage::Fit(_) => "pass 2",
            Stage::PsfStacks => "PSF stacks",
            Stage::Tables => "tables",
        };
        pb.set_message(msg);
        pb.set_length(total as u64);
        pb.set_position(done as u64);
    };
    let name = a.stack.file_name().map(|n| n.to_string_lossy().to_string());
    let profile = calibrate(&setup, &frames, &z, &params, (name, sha), &progress)?;
    pb.finish_and_clear();
    profile.save(&a.out, a.force)?;
    if a.json {
        println!("{}", serde_json::to_string(&profile.summary)?);
    } else {
        eprint!("{}", summary_text(&profile));
        eprintln!("profile written to {}", a.out.display());
    }
    Ok(profile)
}

/// Run `ckm calibration …`.
pub fn run_calibration(c: CalibrationCommand) -> Result<()> {
    match c {
        CalibrationCommand::Show(a) => {
            let p = Profile::load_summary(&a.dir)?;
            if a.json {
                println!("{}", serde_json::to_string_pretty(&p.summary)?);
            } else {
                print!("{}", summary_text(&p));
                if a.beads {
                    if p.summary.beads.is_empty() {
                        println!(
                            "no bead ledger in this profile (made before it existed): recalibrate"
                        );
                    } else {
                        print!("{}", bead_table(&p.summary.beads));
                    }
                }
            }
            Ok(())
        }
        CalibrationCommand::Plots(a) => super::plots::run(a),
    }
}
