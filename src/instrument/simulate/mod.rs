//! Instrument simulator: biplane cubic-mask images of beads, blinking emitters and extended scenes through the
//! camera model.
//!
//! * Channel 1 (the reference channel, first in the setup) sees an emitter at reference position `(x, y)` with
//!   defocus `z − focus_offset(1)`; the PSF model ([`crate::instrument::psf`]) includes the cubic mask's translation.
//! * Channel 2 sees it at `T(x, y)` with defocus `z − focus_offset(2)`, where `T` is the
//!   [`ChannelTransform`]: an affine map (rotation, scale, shear, shift) plus a smooth non-linear distortion of a
//!   few tenths of a pixel, so that a global affine cannot register the channels (as on the thesis' microscope).
//!   Channel 2's PSF is rendered in its own pixel grid: its pixels cover `p/scale` of object space and the mask
//!   appears rotated by the transform's rotation — i.e. channel 2's image is channel 2's optical image mapped
//!   through the (locally similarity) transform.
//! * Photons in every parameter and output are **detected photoelectrons** ("photons" in SMLM parlance,
//!   `docs/conventions.md`); the camera model receives `photons / quantum_efficiency` incident photons and applies QE,
//!   shot noise, read noise, gain and offset.
//!
//! Everything is deterministic for a given seed: the emitter layout comes from one ChaCha stream, and the camera
//! noise of frame `k` from `(seed, k)`, so frames can be rendered in parallel reproducibly.
//!
//! The parts: `transform.rs` (the channel-2 map), `pupil.rs` (PSF models from a setup), `renderer.rs`
//! (expected frames of point emitters), `stack.rs` (calibration z-stacks), `movie.rs` (blinking-emitter
//! movies), `scene.rs` (extended scenes for depth maps); this file holds the error type and what the
//! acquisitions share: the emitter layout and the camera pass.

mod movie;
mod pupil;
mod renderer;
mod scene;
mod stack;
mod transform;

pub use movie::{simulate_movie, MovieSim};
pub use pupil::{model_psf_stacks, pupil_from_setup};
pub use renderer::{frame_size_for, BiplaneRenderer, Emitter, RenderScratch};
pub(crate) use scene::BlobField;
pub use scene::{mean_photons_for_snr, render_scene, Scene, SceneExposure, SceneSim};
pub use stack::{simulate_calibration, CalibrationSim};
pub use transform::ChannelTransform;

use ndarray::Array2;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::instrument::camera::Camera;
use crate::instrument::psf::PsfError;
use crate::instrument::setup::Setup;
use crate::util::geometry::Rect;

/// Errors of the simulator.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum SimError {
    /// A parameter is out of range.
    #[error("{name}: {problem}")]
    Parameter {
        /// Option name.
        name: &'static str,
        /// What is wrong.
        problem: String,
    },
    /// PSF planning failed.
    #[error(transparent)]
    Psf(#[from] PsfError),
    /// Camera model error.
    #[error("camera: {0}")]
    Camera(String),
}

fn bad<T>(name: &'static str, problem: String) -> Result<T, SimError> {
    Err(SimError::Parameter { name, problem })
}

/// Uniform random positions inside the renderer's valid area with a minimum separation (dart throwing).
fn layout(
    r: &BiplaneRenderer,
    n: usize,
    min_sep_px: f64,
    margin_px: f64,
    rng: &mut ChaCha8Rng,
) -> Vec<(f64, f64)> {
    let p = r.pixel_nm();
    let rect = r.rects()[0];
    let (w, h) = (rect.width as f64 * p, rect.height as f64 * p);
    let sep2 = (min_sep_px * p).powi(2);
    let mut pts: Vec<(f64, f64)> = Vec::with_capacity(n);
    let mut tries = 0;
    while pts.len() < n && tries < 200 * n.max(1) {
        tries += 1;
        let (x, y) = (rng.gen::<f64>() * w, rng.gen::<f64>() * h);
        if !r.inside(x, y, margin_px) {
            continue;
        }
        if pts
            .iter()
            .all(|&(a, b)| (a - x).powi(2) + (b - y).powi(2) >= sep2)
        {
            pts.push((x, y));
        }
    }
    pts
}

/// Draw a Poisson-distributed count with mean `lambda`.
fn poisson(rng: &mut ChaCha8Rng, lambda: f64) -> usize {
    use rand_distr::{Distribution, Poisson};
    match Poisson::new(lambda) {
        Ok(d) => d.sample(rng) as usize,
        Err(_) => 0,
    }
}

/// A simulated acquisition in memory: frames in ADU, and the ground truth per frame.
pub struct Simulated {
    /// Frames (ADU, full frame, rows = y).
    pub frames: Vec<Array2<u16>>,
    /// Emitters of each frame (index = 0-based frame).
    pub truth: Vec<Vec<Emitter>>,
    /// The channel transform used.
    pub transform: ChannelTransform,
    /// The channel regions.
    pub rects: [Rect; 2],
}

fn render_all(
    r: &BiplaneRenderer,
    camera: &Camera,
    per_frame: &[Vec<Emitter>],
    background: f64,
    qe: f64,
    seed: u64,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Vec<Array2<u16>>, SimError> {
    let (fw, fh) = r.frame_size();
    let done = std::sync::atomic::AtomicUsize::new(0);
    per_frame
        .par_iter()
        .enumerate()
        .map_init(
            || (r.scratch(), Array2::<f64>::zeros((fh, fw))),
            |(s, buf), (k, ems)| {
                buf.fill(0.0);
                r.render_frame(ems, background, s, buf)?;
                // Detected photoelectrons → incident photons for the camera model.
                buf.mapv_inplace(|v| v / qe);
                let f = camera
                    .expose_seeded(buf.view(), seed, k as u64)
                    .map_err(|e| SimError::Camera(e.to_string()))?;
                let n = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
                progress(n);
                Ok(f)
            },
        )
        .collect()
}

fn camera_for(setup: &Setup) -> Result<Camera, SimError> {
    Camera::from_spec(&setup.camera, None, None).map_err(|e| SimError::Camera(e.to_string()))
}
