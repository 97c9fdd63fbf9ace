//! `ckm fit-rois ROIS.tif`: fit one emitter per page of a stack of small square ROIs (Gpufit-style batch).
//!
//! Each TIFF page is one ROI and the whole page is the fit window. Pixels are converted to photoelectrons,
//! `e = (ADU − offset) · sensitivity`, and fitted with the Levenberg–Marquardt fitter
//! ([`ckm::fit::fit_batch`]) by an elliptical Gaussian with fixed orientation θ or a symmetric Gaussian,
//! least squares or Poisson MLE. The stack is streamed in chunks, so its size is not limited by memory.
//!
//! Output CSV, one row per page in page order, header exactly
//! `x_px,y_px,sigma_x_px,sigma_y_px,photons,background,status,iterations`:
//! positions in px within the ROI with the centre of the first pixel at (0.5, 0.5) (CKM convention); widths
//! in px (σx along the model's rotated u axis; both equal for the symmetric model); `photons` the
//! integrated Gaussian `amplitude · 2π · σx · σy` (e⁻); `background` in e⁻ per pixel; `status` the fit
//! status code (0 converged, 1 max iterations, 2 singular, 3 out of window, 4 invalid input);
//! `iterations` the LM steps. The file is written atomically. The fit rate goes to stderr.

use std::io::Write;
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use clap::{Args, ValueEnum};
use ndarray::Array2;

use ckm::fit::{
    fit_batch, EllipticalGaussian, FitModel, FitOptions, FitResult, Objective, SymmetricGaussian,
};
use ckm::tiff_io::FrameReader;

use super::finite;

/// ROIs fitted per batch call (bounds memory; large enough to keep every core busy).
const CHUNK_ROIS: usize = 16_384;

/// Smallest ROI side (px).
const MIN_SIDE_PX: usize = 3;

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
    /// Stack of square ROIs, one emitter per page, all pages the same size (TIFF; u8/u16/u32/f32).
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
    };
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
    let n = side * side;
    let offset = a.offset_adu;
    let mut frame = Array2::<f32>::zeros((side, side));
    let mut buf: Vec<f32> = Vec::with_capacity(CHUNK_ROIS * n);
    let mut rows: Vec<Row> = Vec::new();
    let mut fit_time = 0.0f64;
    let mut page = 0usize;
    loop {
        let more = reader.next_frame_into(&mut frame).with_context(|| {
            format!(
                "{}: page {} (all pages must be {side}×{side} px)",
                a.rois.display(),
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
        if buf.len() >= CHUNK_ROIS * n || (!more && !buf.is_empty()) {
            let t = Instant::now();
            model.fit(&opts, &buf, side, a.threads, &mut rows)?;
            fit_time += t.elapsed().as_secs_f64();
            buf.clear();
        }
        if !more {
            break;
        }
    }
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
