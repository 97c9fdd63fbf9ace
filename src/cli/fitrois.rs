//! `ckm fit-rois ROIS.tif`: fit one emitter per page of a stack of small square ROIs (Gpufit-style batch).
//!
//! Each TIFF page is one ROI and the whole page is the fit window. Pixels are converted to photoelectrons,
//! `e = (ADU − offset) · sensitivity`, and fitted with the Levenberg–Marquardt fitter
//! ([`ckm::localize::fit::gaussian::fit_batch`]) by an elliptical Gaussian with fixed orientation θ or a symmetric Gaussian,
//! least squares or Poisson MLE. The stack is streamed in chunks, so its size is not limited by memory.
//!
//! Output CSV, one row per page in page order, header exactly
//! `x_px,y_px,sigma_x_px,sigma_y_px,photons,background,status,iterations`:
//! positions in px within the ROI with the centre of the first pixel at (0.5, 0.5) (CKM convention); widths
//! in px (σx along the model's rotated u axis; both equal for the symmetric model); `photons` the
//! integrated Gaussian `amplitude · 2π · σx · σy` (e⁻); `background` in e⁻ per pixel; `status` the fit
//! status code (0 converged, 1 max iterations, 2 singular, 3 out of window, 4 invalid input);
//! `iterations` the LM steps. The file is written atomically. The fit rate goes to stderr.
//!
//! # `--model spline`: joint biplane spline-PSF MLE on ROI pairs
//! With `--model spline --calibration CALDIR --corners corners.csv` the pages come in pairs: page `2k`
//! (0-based) is the channel-1 ROI and page `2k + 1` the channel-2 ROI of emitter `k`, both `W × W` px with
//! `W` odd and at most 2 px below the profile's spline window. `corners.csv` has one row per pair with the header
//! `col_1,row_1,col_2,row_2,x_px,y_px,z_nm`: the channel-region pixel (0-based column, row) of each ROI's
//! first pixel, and the fit's start — reference position in px of the channel-1 region (first pixel centre
//! 0.5, cubic translation removed as for `ckm localize`) and calibration z (nm; the profile's axial
//! coordinates, not relative to focus). Each pair is fitted by [`ckm::localize::fit::spline_mle::JointFitter`] with the profile's
//! spline PSFs, channel map and lateral tables (`--read-noise-e` gives the uniform read noise). Output header
//! exactly `x_px,y_px,z_nm,photons,background_1,background_2,crlb_x_px,crlb_y_px,crlb_z_nm,log_likelihood,
//! gof_z,status,iterations,shape_z` (status: 0 converged, 1 max iterations, 2 singular, 3 out of window, 4
//! invalid input; `photons` over both channels' PSF windows, backgrounds in e⁻/px, CRLB = reported
//! uncertainty; `gof_z` the deviance z-score and `shape_z` the PSF-scale score, both ≈ N(0, 1) when the
//! calibrated PSF explains the data, [`ckm::localize::fit::spline_mle::MleFit`]).

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use ndarray::Array2;

use ckm::io::tiff::FrameReader;
use ckm::localize::fit::gaussian::{
    fit_batch, EllipticalGaussian, FitModel, FitOptions, FitResult, Objective, SymmetricGaussian,
};

use super::finite;

/// ROIs fitted per batch call (bounds memory; large enough to keep every core busy).
const CHUNK_ROIS: usize = 16_384;

/// Smallest ROI side (px).
const MIN_SIDE_PX: usize = 3;

/// Stream the pages of `reader` (square, `side` px) as photoelectrons `(ADU − offset)·sens` and call
/// `on_chunk` with up to `CHUNK_ROIS` whole units of `unit_pages` pages each (the rest of an incomplete unit
/// stays unfitted); returns the number of pages read and the seconds spent in `on_chunk`.
fn stream_roi_chunks(
    reader: &mut FrameReader<impl std::io::Read + std::io::Seek>,
    path: &std::path::Path,
    side: usize,
    offset: f64,
    sens: f64,
    unit_pages: usize,
    mut on_chunk: impl FnMut(&[f32]) -> Result<()>,
) -> Result<(usize, f64)> {
    let unit = unit_pages * side * side;
    let mut frame = Array2::<f32>::zeros((side, side));
    let mut buf: Vec<f32> = Vec::with_capacity(CHUNK_ROIS * unit);
    let (mut page, mut busy) = (0usize, 0.0f64);
    loop {
        let more = reader.next_frame_into(&mut frame).with_context(|| {
            format!(
                "{}: page {} (all pages must be {side}×{side} px)",
                path.display(),
                page + 1
            )
        })?;
        if more {
            page += 1;
            buf.extend(
                frame
                    .iter()
                    .map(|&v| ((f64::from(v) - offset) * sens) as f32),
            );
        }
        let units = buf.len() / unit;
        if units >= CHUNK_ROIS || (!more && units > 0) {
            let t = Instant::now();
            on_chunk(&buf[..units * unit])?;
            busy += t.elapsed().as_secs_f64();
            buf.drain(..units * unit);
        }
        if !more {
            return Ok((page, busy));
        }
    }
}

/// Largest ROI side (px).
const MAX_SIDE_PX: usize = 256;

/// CSV header of the output.
pub const HEADER: &str = "x_px,y_px,sigma_x_px,sigma_y_px,photons,background,status,iterations";

/// Spot model.
#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelArg {
    /// Elliptical Gaussian with fixed orientation θ (`--theta-deg`): x, y, σx, σy, amplitude, background.
    GaussElliptical,
    /// Circular Gaussian: x, y, σ, amplitude, background.
    GaussSymmetric,
    /// Joint biplane Poisson MLE with the calibrated spline PSFs on ROI pairs (needs --calibration and
    /// --corners; pages 2k / 2k+1 = channel 1 / 2 of pair k; see `ckm fit-rois --help`).
    Spline,
}

/// Objective.
#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum ObjectiveArg {
    /// Least squares.
    Ls,
    /// Poisson maximum likelihood (for raw photon counts).
    Mle,
}

/// Options of `ckm fit-rois`.
#[derive(Args, Debug, Clone)]
pub struct FitRoisArgs {
    /// Stack of square ROIs, one emitter per page, all pages the same size (TIFF; u8/u16/u32/f32). With
    /// `--model spline`: ROI pairs, page 2k (0-based) = channel 1 and page 2k+1 = channel 2 of emitter k,
    /// odd side.
    #[arg(value_name = "ROIS.tif")]
    pub rois: PathBuf,
    /// Camera offset (ADU).
    #[arg(long, value_parser = finite, allow_negative_numbers = true)]
    pub offset_adu: f64,
    /// Camera sensitivity (photoelectrons per ADU, > 0).
    #[arg(long, value_parser = finite)]
    pub sensitivity_e_per_adu: f64,
    /// Spot model.
    #[arg(long, value_enum, default_value_t = ModelArg::GaussElliptical)]
    pub model: ModelArg,
    /// Objective: least squares or Poisson MLE.
    #[arg(long, value_enum, default_value_t = ObjectiveArg::Ls)]
    pub objective: ObjectiveArg,
    /// Orientation of the elliptical model's u axis (degrees, counter-clockwise from +x towards +y).
    #[arg(long, default_value_t = 0.0, value_parser = finite, allow_negative_numbers = true)]
    pub theta_deg: f64,
    /// Worker threads (0 = all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Calibration profile directory (`ckm calibrate` output) with the spline PSFs, for `--model spline`.
    #[arg(long, value_name = "CALDIR")]
    pub calibration: Option<PathBuf>,
    /// ROI-pair placement and fit starts for `--model spline`: CSV with header
    /// `col_1,row_1,col_2,row_2,x_px,y_px,z_nm` (0-based channel-region column/row of each ROI's first pixel;
    /// start x, y in px of the channel-1 region, first pixel centre 0.5; start z in nm, calibration axis).
    #[arg(long, value_name = "corners.csv")]
    pub corners: Option<PathBuf>,
    /// Uniform camera read noise (e⁻ rms) for `--model spline`.
    #[arg(long, default_value_t = 0.0, value_parser = finite)]
    pub read_noise_e: f64,
    /// Output CSV.
    #[arg(long, value_name = "fits.csv")]
    pub out: PathBuf,
}

/// One output row.
struct Row {
    x: f64,
    y: f64,
    sx: f64,
    sy: f64,
    photons: f64,
    background: f64,
    status: u8,
    iterations: u32,
}

fn rows_elliptical(res: &[FitResult<6>], out: &mut Vec<Row>) {
    out.extend(res.iter().map(|r| {
        let [x, y, sx, sy, a, b] = r.params;
        Row {
            x,
            y,
            sx,
            sy,
            photons: a * 2.0 * std::f64::consts::PI * sx * sy,
            background: b,
            status: r.status.code(),
            iterations: r.iterations,
        }
    }));
}

fn rows_symmetric(res: &[FitResult<5>], out: &mut Vec<Row>) {
    out.extend(res.iter().map(|r| {
        let [x, y, s, a, b] = r.params;
        Row {
            x,
            y,
            sx: s,
            sy: s,
            photons: a * 2.0 * std::f64::consts::PI * s * s,
            background: b,
            status: r.status.code(),
            iterations: r.iterations,
        }
    }));
}

/// The fitter configured by the options.
enum Model {
    Elliptical(EllipticalGaussian),
    Symmetric(SymmetricGaussian),
}

impl Model {
    fn fit(
        &self,
        opts: &FitOptions,
        buf: &[f32],
        side: usize,
        threads: usize,
        out: &mut Vec<Row>,
    ) -> Result<()> {
        match self {
            Model::Elliptical(m) => rows_elliptical(&batch(m, opts, buf, side, threads)?, out),
            Model::Symmetric(m) => rows_symmetric(&batch(m, opts, buf, side, threads)?, out),
        }
        Ok(())
    }
}

fn batch<M: FitModel<N> + Clone, const N: usize>(
    m: &M,
    opts: &FitOptions,
    buf: &[f32],
    side: usize,
    threads: usize,
) -> Result<Vec<FitResult<N>>> {
    Ok(fit_batch(m, opts, buf, side, threads)?)
}

/// Run `ckm fit-rois`.
pub fn run(a: FitRoisArgs) -> Result<()> {
    let sens = a.sensitivity_e_per_adu;
    if sens <= 0.0 {
        bail!("--sensitivity-e-per-adu must be > 0, got {sens}");
    }
    let model = match a.model {
        ModelArg::GaussElliptical => Model::Elliptical(
            EllipticalGaussian::new(a.theta_deg.to_radians()).map_err(|e| anyhow::anyhow!(e))?,
        ),
        ModelArg::GaussSymmetric => Model::Symmetric(SymmetricGaussian::new()),
        ModelArg::Spline => return run_spline(&a),
    };
    if a.calibration.is_some() || a.corners.is_some() {
        bail!("--calibration and --corners are for --model spline");
    }
    let opts = FitOptions {
        objective: match a.objective {
            ObjectiveArg::Ls => Objective::LeastSquares,
            ObjectiveArg::Mle => Objective::PoissonMle,
        },
        ..FitOptions::default()
    };
    let mut reader =
        FrameReader::open(&a.rois).with_context(|| format!("reading {}", a.rois.display()))?;
    let (w, h) = (reader.width(), reader.height());
    if w != h {
        bail!(
            "{}: ROIs must be square, but the pages are {w}×{h} px",
            a.rois.display()
        );
    }
    if !(MIN_SIDE_PX..=MAX_SIDE_PX).contains(&w) {
        bail!(
            "{}: ROI side {w} px is outside {MIN_SIDE_PX}…{MAX_SIDE_PX} px",
            a.rois.display()
        );
    }
    let side = w;
    let mut rows: Vec<Row> = Vec::new();
    let (_, fit_time) =
        stream_roi_chunks(&mut reader, &a.rois, side, a.offset_adu, sens, 1, |chunk| {
            model.fit(&opts, chunk, side, a.threads, &mut rows)
        })?;
    if rows.is_empty() {
        bail!("{}: no ROIs", a.rois.display());
    }
    let mut text = String::with_capacity(rows.len() * 80 + HEADER.len() + 1);
    text.push_str(HEADER);
    text.push('\n');
    for r in &rows {
        use std::fmt::Write as _;
        let _ = writeln!(
            text,
            "{},{},{},{},{},{},{},{}",
            r.x, r.y, r.sx, r.sy, r.photons, r.background, r.status, r.iterations
        );
    }
    ckm::util::write_atomic(&a.out, text.as_bytes())
        .with_context(|| format!("writing {}", a.out.display()))?;
    let converged = rows.iter().filter(|r| r.status == 0).count();
    let rate = if fit_time > 0.0 {
        rows.len() as f64 / fit_time
    } else {
        f64::INFINITY
    };
    let mut err = std::io::stderr().lock();
    let _ = writeln!(
        err,
        "{} ROIs of {side}×{side} px fitted ({converged} converged) in {fit_time:.3} s: {rate:.0} fits/s → {}",
        rows.len(),
        a.out.display()
    );
    Ok(())
}

/// CSV header of the `--model spline` output.
pub const SPLINE_HEADER: &str =
    "x_px,y_px,z_nm,photons,background_1,background_2,crlb_x_px,crlb_y_px,\
crlb_z_nm,log_likelihood,gof_z,status,iterations,shape_z";

/// Header of the `--corners` file.
const CORNERS_HEADER: [&str; 7] = ["col_1", "row_1", "col_2", "row_2", "x_px", "y_px", "z_nm"];

/// One ROI pair's placement and start.
#[derive(Debug, Clone, Copy)]
struct PairSpec {
    corner: [(i64, i64); 2],
    start: (f64, f64, f64),
}

fn read_corners(path: &std::path::Path) -> Result<Vec<PairSpec>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty());
    let Some((_, head)) = lines.next() else {
        bail!(
            "{}: empty (expected header {})",
            path.display(),
            CORNERS_HEADER.join(",")
        );
    };
    let cols: Vec<&str> = head
        .trim_start_matches('\u{feff}')
        .split(',')
        .map(|c| c.trim().trim_matches('"'))
        .collect();
    if cols != CORNERS_HEADER {
        bail!(
            "{}: header must be exactly {} (got {})",
            path.display(),
            CORNERS_HEADER.join(","),
            head.trim()
        );
    }
    let mut out = Vec::new();
    for (i, line) in lines {
        let v: Vec<&str> = line.split(',').map(str::trim).collect();
        if v.len() != 7 {
            bail!(
                "{}:{}: expected 7 fields, found {}",
                path.display(),
                i + 1,
                v.len()
            );
        }
        let int = |k: usize| -> Result<i64> {
            v[k].parse::<i64>()
                .ok()
                .filter(|&x| x >= 0)
                .with_context(|| {
                    format!(
                        "{}:{}: {} must be a whole number ≥ 0, got {:?}",
                        path.display(),
                        i + 1,
                        CORNERS_HEADER[k],
                        v[k]
                    )
                })
        };
        let num = |k: usize| -> Result<f64> {
            v[k].parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .with_context(|| {
                    format!(
                        "{}:{}: {} must be a finite number, got {:?}",
                        path.display(),
                        i + 1,
                        CORNERS_HEADER[k],
                        v[k]
                    )
                })
        };
        out.push(PairSpec {
            corner: [(int(0)?, int(1)?), (int(2)?, int(3)?)],
            start: (num(4)?, num(5)?, num(6)?),
        });
    }
    Ok(out)
}

/// `--model spline`: joint fits of ROI pairs.
fn run_spline(a: &FitRoisArgs) -> Result<()> {
    use rayon::prelude::*;
    let (Some(cal), Some(corners)) = (&a.calibration, &a.corners) else {
        bail!("--model spline needs --calibration CALDIR and --corners corners.csv");
    };
    if a.read_noise_e < 0.0 {
        bail!("--read-noise-e must be ≥ 0, got {}", a.read_noise_e);
    }
    let sens = a.sensitivity_e_per_adu;
    let profile = ckm::profile::Profile::load(cal)
        .with_context(|| format!("loading calibration {}", cal.display()))?;
    let specs = read_corners(corners)?;
    let mut reader =
        FrameReader::open(&a.rois).with_context(|| format!("reading {}", a.rois.display()))?;
    let (w, h) = (reader.width(), reader.height());
    if w != h || w % 2 == 0 {
        bail!(
            "{}: spline ROIs must be square with an odd side, but the pages are {w}×{h} px",
            a.rois.display()
        );
    }
    let side = w;
    let opts = ckm::localize::fit::spline_mle::MleOptions {
        window_px: side,
        ..ckm::localize::fit::spline_mle::MleOptions::default()
    };
    opts.validate().map_err(|e| anyhow::anyhow!(e))?;
    let fitter = ckm::localize::fit::spline_mle::JointFitter::for_profile(&profile, &opts, None)
        .map_err(|e| anyhow::anyhow!(e))?;
    if fitter.options().window_px != side {
        bail!(
            "{}: ROI side {side} px is too large for the profile's spline PSF: at most {} px (2 px below its \
             sample window)",
            a.rois.display(),
            fitter.options().window_px
        );
    }
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(a.threads)
        .build()?;
    let n = side * side;
    let var = a.read_noise_e * a.read_noise_e;
    let mut fits: Vec<ckm::localize::fit::spline_mle::MleFit> = Vec::with_capacity(specs.len());
    let (page, fit_time) =
        stream_roi_chunks(&mut reader, &a.rois, side, a.offset_adu, sens, 2, |buf| {
            let pairs_in_buf = buf.len() / (2 * n);
            let first = fits.len();
            if first + pairs_in_buf > specs.len() {
                bail!(
                    "{}: more ROI pairs than rows in {} ({})",
                    a.rois.display(),
                    corners.display(),
                    specs.len()
                );
            }
            let chunk: Vec<ckm::localize::fit::spline_mle::MleFit> = pool.install(|| {
                buf.par_chunks(2 * n)
                    .zip(specs[first..first + pairs_in_buf].par_iter())
                    .map_init(
                        || fitter.scratch(),
                        |s, (d, sp)| {
                            let win = ckm::localize::fit::spline_mle::JointWindows {
                                data: [&d[..n], &d[n..]],
                                var_map: [None, None],
                                var_e2: [var, var],
                                known: [None, None],
                                corner: sp.corner,
                                side,
                            };
                            fitter.fit(&win, sp.start, s)
                        },
                    )
                    .collect()
            });
            fits.extend(chunk);
            Ok(())
        })?;
    if page % 2 == 1 {
        bail!(
            "{}: {page} pages — spline ROIs come in pairs (channel 1, channel 2)",
            a.rois.display()
        );
    }
    if fits.is_empty() {
        bail!("{}: no ROI pairs", a.rois.display());
    }
    if fits.len() != specs.len() {
        bail!(
            "{}: {} ROI pairs but {} rows in {}",
            a.rois.display(),
            fits.len(),
            specs.len(),
            corners.display()
        );
    }
    let mut text = String::with_capacity(fits.len() * 160 + SPLINE_HEADER.len() + 1);
    text.push_str(SPLINE_HEADER);
    text.push('\n');
    for f in &fits {
        use std::fmt::Write as _;
        let p = f.params;
        let _ = writeln!(
            text,
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            p[0],
            p[1],
            p[2],
            p[3],
            p[4],
            p[5],
            f.crlb[0],
            f.crlb[1],
            f.crlb[2],
            f.log_likelihood,
            f.gof_z,
            f.status.code(),
            f.iterations,
            f.shape_z
        );
    }
    ckm::util::write_atomic(&a.out, text.as_bytes())
        .with_context(|| format!("writing {}", a.out.display()))?;
    let converged = fits
        .iter()
        .filter(|f| f.status == ckm::localize::fit::FitStatus::Converged)
        .count();
    let rate = if fit_time > 0.0 {
        fits.len() as f64 / fit_time
    } else {
        f64::INFINITY
    };
    let threads = pool.current_num_threads();
    let mut err = std::io::stderr().lock();
    let _ = writeln!(
        err,
        "{} ROI pairs of 2 × {side}×{side} px fitted ({converged} converged) in {fit_time:.3} s on {threads} \
         threads: {rate:.0} joint fits/s ({:.0} per thread) → {}",
        fits.len(),
        rate / threads as f64,
        a.out.display()
    );
    Ok(())
}
