//! `ckm localize`: localise emitters in 3D in frame stacks with a calibration profile, streaming the rows
//! into a CSV, JSON or NDJSON table that is renamed into place only when the run succeeds, with the run's
//! metadata ([`ckm::localize::metadata`]) as a sidecar or inside the JSON table.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use serde_json::json;

use ckm::io::table::{LocTable, Localization, TableFormat, TableWriter};
use ckm::io::tiff::{FrameSource, MultiFileReader};
use ckm::localize::fit::spline_mle::MleOptions;
use ckm::localize::metadata::run_metadata;
use ckm::localize::{
    run, FrameResult, LateralMode, LocalizeError, LocalizeMethod, LocalizeParams, Localizer,
    RunStats,
};
use ckm::profile::Profile;

use super::finite;

/// Output format of the localisation table.
#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum FormatArg {
    /// ThunderSTORM CSV (frames 1-based) plus a `<out>.json` metadata sidecar.
    Csv,
    /// JSON `{columns, units, rows, metadata}` (frames 0-based).
    Json,
    /// One JSON object per localisation (frames 0-based) plus a `<out>.json` sidecar.
    Ndjson,
}

/// Lateral combination of the channels.
#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum LateralArg {
    /// Variance-minimising weighted mean of both corrected channels.
    Weighted,
    /// Plain mean of both corrected channels (thesis).
    Average,
    /// Reference channel only.
    Reference,
}

/// Localisation method.
#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum MethodArg {
    /// Elliptical Gaussians on deconvolved frames, disparity → z tables (thesis).
    Gaussian,
    /// The Gaussian estimate refined by the joint biplane Poisson MLE with the calibrated spline PSFs on the
    /// raw frames (status 7 = goodness-of-fit flag: deviance or PSF scale, 8 = MLE failed, Gaussian row kept).
    SplineMle,
}

/// Options of `ckm localize`.
#[derive(Args, Debug, Clone)]
pub struct LocalizeArgs {
    /// Frames to localise: one or more TIFF files (multi-page, BigTIFF, u8/u16/u32/f32), read in order.
    #[arg(value_name = "MOVIE.tif", required = true)]
    pub movie: Vec<PathBuf>,
    /// Calibration profile directory (from `ckm calibrate`).
    #[arg(long, value_name = "CALDIR")]
    pub calibration: PathBuf,
    /// Output table.
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Output format (default: from the extension of --out, else csv).
    #[arg(long, value_enum)]
    pub format: Option<FormatArg>,
    /// Frames to process, 1-based inclusive `A:B` (either side may be empty).
    #[arg(long, value_parser = parse_range)]
    pub frames: Option<(usize, usize)>,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// Report z relative to the calibrated nominal focus.
    #[arg(long)]
    pub z_relative_to_focus: bool,
    /// Detection threshold on deconvolved frames (robust σ); default 6 (gaussian) or 5 (spline-mle).
    #[arg(long, value_parser = finite)]
    pub threshold_sigma: Option<f64>,
    /// Largest distance (px) of a channel-2 detection from the predicted disparity segment.
    #[arg(long, default_value_t = 1.5, value_parser = finite)]
    pub pair_max_px: f64,
    /// Lateral combination of the two channels.
    #[arg(long, value_enum, default_value_t = LateralArg::Weighted)]
    pub lateral: LateralArg,
    /// Localisation method.
    #[arg(long, value_enum, default_value_t = MethodArg::Gaussian)]
    pub method: MethodArg,
    /// Fit window side (px, odd) of the spline MLE in each channel (capped 2 px below the spline model's window).
    #[arg(long, default_value_t = ckm::localize::fit::spline_mle::MleOptions::default().window_px)]
    pub mle_window_px: usize,
    /// Pixels per channel that each spline-MLE fit uses: the most informative of its window for the
    /// emitter's start (precomputed Fisher-information masks of the spline); 0 = the whole window.
    #[arg(long, default_value_t = ckm::localize::fit::spline_mle::MleOptions::default().mask_pixels)]
    pub mle_mask_pixels: usize,
    /// Smallest significance (likelihood-ratio statistic, ≈ matched-filter SNR²) of a kept spline-MLE
    /// localisation.
    #[arg(long, default_value_t = ckm::localize::fit::spline_mle::MleOptions::default().min_llr, value_parser = finite)]
    pub mle_min_llr: f64,
    /// A pair failing the Gaussian width test is kept when its spline-MLE goodness of fit (z-score) is at
    /// most this.
    #[arg(long, default_value_t = ckm::localize::fit::spline_mle::MleOptions::default().shape_gof_z, value_parser = finite)]
    pub mle_shape_gof_z: f64,
    /// Spline-MLE rows whose PSF-scale score |z| exceeds this are flagged (status 7): spots wider or
    /// narrower than the calibrated PSF (a large value such as 1e9 turns the test off; > 0).
    #[arg(long, default_value_t = ckm::localize::fit::spline_mle::MleOptions::default().shape_max_z, value_parser = finite)]
    pub mle_scale_max_z: f64,
    /// Detection filter NSR (dimensionless; larger = closer to the matched filter); default: detect on
    /// the fitting deconvolution.
    #[arg(long, value_parser = finite)]
    pub detect_nsr: Option<f64>,
    /// Reject pairs whose fitted widths differ from the calibrated widths at their z by more than this
    /// factor (either way): overlapping emitters and artefacts.
    #[arg(long, default_value_t = 1.6, value_parser = finite)]
    pub max_width_ratio: f64,
    /// Side-lobe test: drop a detection at most this many times the calibrated lobe envelope of a brighter
    /// one (0 disables).
    #[arg(long, default_value_t = 1.5, value_parser = finite)]
    pub ghost_margin: f64,
    /// Floor of the per-pixel raw variance (e⁻²) in the noise model (empty, noise-free frames).
    #[arg(long, default_value_t = 1.0, value_parser = finite)]
    pub min_variance_e2: f64,
    /// Joint biplane detection (`true`/`false`): also detect emitters from both channels' evidence summed
    /// along the calibrated disparity segment, which finds emitters too faint for the per-channel
    /// threshold in one or both channels; default: off (gaussian), on (spline-mle).
    #[arg(long, value_name = "BOOL")]
    pub joint_detection: Option<bool>,
    /// Threshold of joint detection (σ of the summed, noise-normalised channels); default 5.5 with
    /// `--method spline-mle`, 6.5 otherwise.
    #[arg(long, value_parser = finite)]
    pub joint_threshold_sigma: Option<f64>,
    /// Residual detection (`true`/`false`, spline MLE with joint detection): subtract each frame's fitted
    /// emitters and search the residual with the joint statistic on a near-matched filter (instead of the
    /// frame's deconvolved detection images) for fainter emitters; default: on with `--method spline-mle`
    /// (`false`: ≈ 1.1–1.2× faster, fewer faint emitters found).
    #[arg(long, value_name = "BOOL")]
    pub residual_detection: Option<bool>,
    /// Threshold of residual detection (σ of the joint statistic on the residual).
    #[arg(long, default_value_t = ckm::localize::RESIDUAL_THRESHOLD_SIGMA, value_parser = finite)]
    pub residual_threshold_sigma: f64,
    /// NSR of the residual detection filter (dimensionless; large = matched filter).
    #[arg(long, default_value_t = ckm::localize::RESIDUAL_NSR, value_parser = finite)]
    pub residual_nsr: f64,
}

/// Parse `A:B` (1-based inclusive) into a 0-based half-open range.
fn parse_range(s: &str) -> Result<(usize, usize), String> {
    let (a, b) = s
        .split_once(':')
        .ok_or_else(|| format!("expected A:B, got {s:?}"))?;
    let a: usize = if a.trim().is_empty() {
        1
    } else {
        a.trim().parse().map_err(|_| format!("bad start {a:?}"))?
    };
    let b: usize = if b.trim().is_empty() {
        usize::MAX
    } else {
        b.trim().parse().map_err(|_| format!("bad end {b:?}"))?
    };
    if a == 0 || b < a {
        return Err(format!("frames are 1-based and A ≤ B, got {s:?}"));
    }
    Ok((a - 1, b))
}

fn format_of(a: &LocalizeArgs) -> FormatArg {
    a.format
        .unwrap_or_else(|| match TableFormat::from_path(&a.out) {
            Some(TableFormat::Json) => FormatArg::Json,
            Some(TableFormat::Ndjson) => FormatArg::Ndjson,
            _ => FormatArg::Csv,
        })
}

/// Streaming writer into a temporary file next to the output; renamed into place only on success.
struct Out {
    tmp: tempfile::NamedTempFile,
    format: FormatArg,
    csv: Option<TableWriter<std::io::BufWriter<std::fs::File>>>,
    json_rows: Vec<Localization>,
    id: u64,
}

impl Out {
    fn new(path: &Path, format: FormatArg) -> Result<Self> {
        let dir = match path.parent() {
            Some(d) if !d.as_os_str().is_empty() => d.to_path_buf(),
            _ => PathBuf::from("."),
        };
        super::ensure_dir(&dir)?;
        let tmp = tempfile::Builder::new()
            .prefix(".ckm-locs-")
            .tempfile_in(&dir)
            .with_context(|| format!("creating a temporary file in {}", dir.display()))?;
        let mut csv = None;
        if format == FormatArg::Csv {
            let f = tmp.reopen()?;
            let w = TableWriter::new(std::io::BufWriter::new(f), TableFormat::Csv)?;
            csv = Some(w);
        }
        Ok(Self {
            tmp,
            format,
            csv,
            json_rows: Vec::new(),
            id: 0,
        })
    }

    fn push(&mut self, r: &FrameResult) -> Result<()> {
        for l in &r.locs {
            self.id += 1;
            match self.format {
                FormatArg::Csv => {
                    if let Some(w) = self.csv.as_mut() {
                        w.write_row(l, self.id)?;
                    }
                }
                FormatArg::Ndjson => {
                    let mut v = serde_json::to_value(l)?;
                    if let Some(o) = v.as_object_mut() {
                        o.insert("id".into(), json!(self.id));
                    }
                    writeln!(self.tmp.as_file_mut(), "{v}")?;
                }
                FormatArg::Json => self.json_rows.push(l.clone()),
            }
        }
        Ok(())
    }

    fn finish(mut self, path: &Path, meta: serde_json::Value) -> Result<()> {
        match self.format {
            FormatArg::Csv => {
                if let Some(w) = self.csv.take() {
                    let mut inner = w.finish(&meta)?;
                    inner.flush()?;
                }
            }
            FormatArg::Ndjson => self.tmp.as_file_mut().flush()?,
            FormatArg::Json => {
                let table = LocTable {
                    rows: std::mem::take(&mut self.json_rows),
                    metadata: meta.clone(),
                };
                let f = self.tmp.reopen()?;
                let mut w = std::io::BufWriter::new(f);
                ckm::io::table::write(&table, &mut w, TableFormat::Json)?;
                w.flush()?;
            }
        }
        self.tmp.as_file().sync_all()?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            self.tmp
                .as_file()
                .set_permissions(std::fs::Permissions::from_mode(0o644))?;
        }
        self.tmp
            .persist(path)
            .map_err(|e| e.error)
            .with_context(|| format!("writing {}", path.display()))?;
        if self.format != FormatArg::Json {
            let side = sidecar(path);
            let text = serde_json::to_string_pretty(&meta)?;
            ckm::util::write_atomic(&side, text.as_bytes())
                .with_context(|| format!("writing {}", side.display()))?;
        }
        Ok(())
    }
}

/// `<out>.json` next to a CSV/NDJSON table.
pub fn sidecar(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_os_string();
    s.push(".json");
    PathBuf::from(s)
}

impl TryFrom<&LocalizeArgs> for LocalizeParams {
    type Error = anyhow::Error;

    /// The localisation parameters of the options: the method's defaults for those not given, checked.
    fn try_from(a: &LocalizeArgs) -> Result<Self> {
        let method = match a.method {
            MethodArg::Gaussian => LocalizeMethod::Gaussian,
            MethodArg::SplineMle => LocalizeMethod::SplineMle,
        };
        let base = LocalizeParams::for_method(method);
        let params = LocalizeParams {
            threshold_sigma: a.threshold_sigma.unwrap_or(base.threshold_sigma),
            pair_max_perp_px: a.pair_max_px,
            z_relative_to_focus: a.z_relative_to_focus,
            lateral: match a.lateral {
                LateralArg::Weighted => LateralMode::Weighted,
                LateralArg::Average => LateralMode::Average,
                LateralArg::Reference => LateralMode::Reference,
            },
            max_width_ratio: a.max_width_ratio,
            ghost_margin: a.ghost_margin,
            min_variance_e2: a.min_variance_e2,
            detect_nsr: a.detect_nsr,
            joint_detection: a.joint_detection.unwrap_or(base.joint_detection),
            joint_threshold_sigma: a
                .joint_threshold_sigma
                .unwrap_or(base.joint_threshold_sigma),
            residual_detection: a.residual_detection.unwrap_or(base.residual_detection),
            residual_threshold_sigma: a.residual_threshold_sigma,
            residual_nsr: a.residual_nsr,
            mle: MleOptions {
                window_px: a.mle_window_px,
                mask_pixels: a.mle_mask_pixels,
                min_llr: a.mle_min_llr,
                shape_gof_z: a.mle_shape_gof_z,
                shape_max_z: a.mle_scale_max_z,
                ..MleOptions::default()
            },
            method,
            ..base
        };
        params.validate()?;
        Ok(params)
    }
}

/// Size rayon's global pool to `--threads` (all cores when not given).
fn set_threads(threads: Option<usize>) -> Result<()> {
    if let Some(t) = threads {
        if t == 0 {
            bail!("--threads must be ≥ 1");
        }
        // The global pool can be configured once; a second call (tests) keeps the first setting.
        let _ = rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build_global();
    }
    Ok(())
}

/// Run `ckm localize`; returns the run statistics.
pub fn run_cli(a: LocalizeArgs) -> Result<RunStats> {
    set_threads(a.threads)?;
    let profile = Profile::load(&a.calibration)?;
    let params = LocalizeParams::try_from(&a)?;
    let loc = Localizer::new(&profile, &params)?;
    let mut source = MultiFileReader::open(&a.movie)?;
    let mut out = Out::new(&a.out, format_of(&a))?;
    // On an error the temporary output is removed when `out` is dropped: no partial file is left behind.
    let stats = stream(&loc, &mut source, &a, &mut out)?;
    let inputs: Vec<String> = a.movie.iter().map(|p| p.display().to_string()).collect();
    let meta = run_metadata(&profile, &params, &stats, &inputs, None);
    out.finish(&a.out, meta)?;
    report(&stats, &a.out);
    Ok(stats)
}

/// Localise the frames of `source` (the files `a.movie`, frames `a.frames`) into `out`, with a progress bar.
fn stream(
    loc: &Localizer,
    source: &mut MultiFileReader,
    a: &LocalizeArgs,
    out: &mut Out,
) -> Result<RunStats> {
    let total = a
        .movie
        .iter()
        .map(|p| ckm::io::tiff::count_frames(p).unwrap_or(0))
        .sum::<usize>();
    let (first, end) = a.frames.unwrap_or((0, usize::MAX));
    let n = end.min(total).saturating_sub(first);
    let pb = super::progress(n as u64, "localize");
    let mut sink_err: Option<anyhow::Error> = None;
    let res = run(
        loc,
        source as &mut dyn FrameSource,
        a.frames,
        &mut |_, r| {
            out.push(&r).map_err(|e| {
                let msg = e.to_string();
                sink_err = Some(e);
                LocalizeError::Sink(msg)
            })
        },
        &|d| pb.set_position(d as u64),
        &|| false,
    );
    pb.finish_and_clear();
    match (res, sink_err) {
        (Ok(s), _) => Ok(s),
        (Err(_), Some(se)) => Err(se),
        (Err(e), None) => Err(e.into()),
    }
}

/// The run's summary on stderr: counts, then the spline MLE's refits, residual detection and model check.
fn report(stats: &RunStats, out: &Path) {
    let t = &stats.totals;
    eprintln!(
        "{} localisations from {} frames in {:.2} s ({:.1} frames/s); detections {}/{}, pairs {}, unpaired {}/{}, \
         joint pairs {} ({} unfitted), rejected shape {} / significance {}, fits converged {} (max-iter {}, failed {}), z clamped {} → {}",
        t.localizations,
        t.frames,
        stats.seconds,
        t.frames as f64 / stats.seconds.max(1e-9),
        t.detections[0],
        t.detections[1],
        t.pairs,
        t.unpaired[0],
        t.unpaired[1],
        t.joint_pairs,
        t.joint_unfitted,
        t.rejected_shape,
        t.rejected_significance,
        t.fits_by_status[0],
        t.fits_by_status[1],
        t.fits_by_status[2] + t.fits_by_status[3] + t.fits_by_status[4],
        t.z_clamped,
        out.display()
    );
    let [done, skipped] = t.neighbour_refits;
    if done + skipped > 0 {
        eprintln!(
            "neighbour-aware refits (spline MLE): {done} done, {skipped} skipped (neighbours too faint in the windows to move the fit)"
        );
    }
    let [tried, kept] = t.residual;
    if tried > 0 {
        eprintln!(
            "residual detection (spline MLE): {tried} candidates in the fits' residuals, {kept} kept (significant, fitting well)"
        );
    }
    if let Some(m) = t.model_check() {
        eprintln!(
            "model check (spline MLE): mean goodness-of-fit z {:+.2} ± {:.2} over {} localisations (t = {:.1}; \
             ≈ 0 when the calibrated PSF explains the data to their noise; compare with a reference acquisition)",
            m.mean_gof_z,
            m.sd_gof_z / (m.localizations as f64).sqrt(),
            m.localizations,
            m.t,
        );
        if m.shape_localizations >= 3 {
            eprintln!(
                "model check (spline MLE): mean PSF-scale z {:+.2} ± {:.2} (t = {:.1}; > 0: spots wider than the \
                 calibrated PSF, < 0: narrower)",
                m.mean_shape_z,
                m.sd_shape_z / (m.shape_localizations as f64).sqrt(),
                m.shape_t,
            );
        }
        for w in m.warnings() {
            eprintln!("warning: {w}");
        }
    }
}
