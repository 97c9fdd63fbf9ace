//! Instrument simulator: biplane cubic-mask images of beads and blinking emitters through the camera model.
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
//!   CONVENTIONS.md); the camera model receives `photons / quantum_efficiency` incident photons and applies QE,
//!   shot noise, read noise, gain and offset.
//!
//! Everything is deterministic for a given seed: the emitter layout comes from one ChaCha stream, and the camera
//! noise of frame `k` from `(seed, k)`, so frames can be rendered in parallel reproducibly.

use ndarray::Array2;
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::instrument::camera::Camera;
use crate::instrument::psf::{PsfError, PsfModel, PsfScratch, PupilParams};
use crate::instrument::setup::Setup;
use crate::util::geometry::{Affine2, Rect};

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

/// Map from channel-1 coordinates to channel-2 coordinates (both nm in their own region, pixel (r, c) covering
/// `[c·p, (c+1)·p) × [r·p, (r+1)·p)`): `T(r) = A·r + D(r)` with `D` a smooth distortion.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ChannelTransform {
    /// Affine part (nm → nm).
    pub affine: Affine2,
    /// Distortion amplitude at the field corner (px): a radial (barrel) term plus a quadratic `(u² − v², 2uv)`
    /// term about the field centre.
    pub distortion_px: f64,
    /// Field centre (nm) about which the distortion is defined.
    pub centre_nm: (f64, f64),
    /// Field half-diagonal (nm) that normalises the distortion.
    pub radius_nm: f64,
    /// Pixel size (nm) to convert the distortion amplitude.
    pub pixel_nm: f64,
}

impl ChannelTransform {
    /// The identity transform for a field of `width_nm × height_nm`.
    pub fn identity(width_nm: f64, height_nm: f64, pixel_nm: f64) -> Self {
        Self {
            affine: Affine2::identity(),
            distortion_px: 0.0,
            centre_nm: (width_nm / 2.0, height_nm / 2.0),
            radius_nm: 0.5 * (width_nm * width_nm + height_nm * height_nm).sqrt(),
            pixel_nm,
        }
    }

    /// A transform from its parts: rotation (deg) and scale about the field centre, shear, shift (px) and
    /// distortion amplitude (px).
    #[allow(clippy::too_many_arguments)]
    pub fn from_parts(
        width_nm: f64,
        height_nm: f64,
        pixel_nm: f64,
        rotation_deg: f64,
        scale: f64,
        shear: f64,
        shift_px: (f64, f64),
        distortion_px: f64,
    ) -> Self {
        let mut t = Self::identity(width_nm, height_nm, pixel_nm);
        let (cx, cy) = t.centre_nm;
        // About the centre: r' = c + L·(r − c) + shift.
        let l = Affine2::from_parts(rotation_deg.to_radians(), scale, shear, 0.0, 0.0);
        let (lx, ly) = l.apply(cx, cy);
        let mut m = l.m;
        m[0][2] = cx - lx + shift_px.0 * pixel_nm;
        m[1][2] = cy - ly + shift_px.1 * pixel_nm;
        t.affine = Affine2 { m };
        t.distortion_px = distortion_px;
        t
    }

    /// Apply the transform (nm → nm).
    pub fn apply(&self, x: f64, y: f64) -> (f64, f64) {
        let (ax, ay) = self.affine.apply(x, y);
        if self.distortion_px == 0.0 {
            return (ax, ay);
        }
        let u = (x - self.centre_nm.0) / self.radius_nm;
        let v = (y - self.centre_nm.1) / self.radius_nm;
        let r2 = u * u + v * v;
        // At the corner (r = 1) the radial term has magnitude 1 and the quadratic term ≤ 1; scale by 1/2.
        let k = 0.5 * self.distortion_px * self.pixel_nm;
        (
            ax + k * (u * r2 + (u * u - v * v)),
            ay + k * (v * r2 + 2.0 * u * v),
        )
    }

    /// The default transform of the simulator: rotation 0.4°, scale 1.006, shear 0.001, shift (1.3, −0.8) px,
    /// distortion 0.3 px.
    pub fn simulator_default(width_nm: f64, height_nm: f64, pixel_nm: f64) -> Self {
        Self::from_parts(
            width_nm,
            height_nm,
            pixel_nm,
            0.4,
            1.006,
            0.001,
            (1.3, -0.8),
            0.3,
        )
    }
}

/// One point emitter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Emitter {
    /// Reference-channel position x (nm, geometric, no cubic-mask translation).
    pub x_nm: f64,
    /// Reference-channel position y (nm).
    pub y_nm: f64,
    /// Depth (nm, calibration axial coordinates; defocus in channel c = z − focus_offset(c)).
    pub z_nm: f64,
    /// Detected photons, total over both channels.
    pub photons: f64,
}

/// Renders expected-photon biplane frames for one instrument.
pub struct BiplaneRenderer {
    models: [PsfModel; 2],
    offsets_nm: [f64; 2],
    rects: [Rect; 2],
    frame: (usize, usize),
    pixel_nm: f64,
    transform: ChannelTransform,
    /// Fraction of photons in channel 1 (the rest in channel 2).
    split: f64,
}

/// Per-thread scratch for [`BiplaneRenderer`].
pub struct RenderScratch {
    psf: [PsfScratch; 2],
    chan: [Vec<f64>; 2],
}

/// Pupil parameters of a setup: the cubic mask plus the objective's primary spherical aberration
/// (`optics.spherical_aberration_nm` → [`PupilParams::spherical_waves`]). Every PSF model CKM builds from a setup
/// (simulator, calibration's model PSF, CRLB, depth maps, benchmarks) goes through this function.
pub fn pupil_from_setup(setup: &Setup) -> PupilParams {
    let o = &setup.optics;
    let mut p = PupilParams::cubic(
        o.numerical_aperture,
        o.immersion_index,
        o.wavelength_nm,
        o.cubic_alpha_waves,
        o.cubic_angle_deg.to_radians(),
    );
    p.spherical_waves = o.spherical_aberration_waves();
    p
}

impl BiplaneRenderer {
    /// Plan the renderer for a frame of `frame_width × frame_height` px holding the setup's two regions, emitters
    /// with depths in `[z_min_nm, z_max_nm]`, and the channel transform.
    ///
    /// # Errors
    /// Regions that do not fit the frame, or PSF planning errors.
    pub fn new(
        setup: &Setup,
        frame_width: usize,
        frame_height: usize,
        z_min_nm: f64,
        z_max_nm: f64,
        transform: ChannelTransform,
    ) -> Result<Self, SimError> {
        let rects = setup
            .channel_rects(frame_width, frame_height)
            .map_err(|e| SimError::Parameter {
                name: "setup.channels",
                problem: e.to_string(),
            })?;
        let p = setup.pixel_size_nm;
        let base = pupil_from_setup(setup);
        let offsets_nm = [
            setup.channels[0].focus_offset_nm,
            setup.channels[1].focus_offset_nm,
        ];
        let m1 = PsfModel::new(
            &base,
            p,
            z_min_nm - offsets_nm[0],
            z_max_nm - offsets_nm[0],
            0,
        )?;
        // Channel 2: mask rotated by the transform's rotation, pixels covering p/scale of object space.
        let rot = transform.affine.rotation_rad();
        let scale = transform.affine.mean_scale();
        if !(scale.is_finite() && scale > 0.5 && scale < 2.0) {
            return bad("channel transform", format!("scale {scale} out of range"));
        }
        let mut p2 = base;
        p2.cubic_angle_rad += rot;
        let m2 = PsfModel::new(
            &p2,
            p / scale,
            z_min_nm - offsets_nm[1],
            z_max_nm - offsets_nm[1],
            0,
        )?;
        Ok(Self {
            models: [m1, m2],
            offsets_nm,
            rects,
            frame: (frame_width, frame_height),
            pixel_nm: p,
            transform,
            split: 0.5,
        })
    }

    /// The two channel regions in the frame.
    pub fn rects(&self) -> [Rect; 2] {
        self.rects
    }

    /// The channel transform.
    pub fn transform(&self) -> &ChannelTransform {
        &self.transform
    }

    /// The two PSF models (channel 1, channel 2).
    pub fn models(&self) -> &[PsfModel; 2] {
        &self.models
    }

    /// Allocate per-thread scratch.
    pub fn scratch(&self) -> RenderScratch {
        let n = |r: &Rect| vec![0.0; r.width * r.height];
        RenderScratch {
            psf: [self.models[0].scratch(), self.models[1].scratch()],
            chan: [n(&self.rects[0]), n(&self.rects[1])],
        }
    }

    /// Where an emitter at reference position `(x, y)` appears in channel 2's coordinates (nm), geometric.
    pub fn channel2_position(&self, x_nm: f64, y_nm: f64) -> (f64, f64) {
        self.transform.apply(x_nm, y_nm)
    }

    /// Expected photons per pixel (full frame, rows = y) for `emitters` on a uniform `background` (photons per
    /// pixel per channel). Emitters sharing a depth share one PSF spectrum.
    pub fn render_frame(
        &self,
        emitters: &[Emitter],
        background: f64,
        s: &mut RenderScratch,
        out: &mut Array2<f64>,
    ) -> Result<(), SimError> {
        if out.dim() != (self.frame.1, self.frame.0) {
            return bad(
                "frame",
                format!("buffer {:?} does not match the frame", out.dim()),
            );
        }
        let scale = self.transform.affine.mean_scale();
        for c in 0..2 {
            s.chan[c].iter_mut().for_each(|v| *v = background);
            let local = Rect {
                x: 0,
                y: 0,
                width: self.rects[c].width,
                height: self.rects[c].height,
            };
            let mut last: Option<(f64, crate::instrument::psf::PsfSpectrum)> = None;
            for e in emitters {
                let d = e.z_nm - self.offsets_nm[c];
                let spec = match last.take() {
                    Some((z, sp)) if z == e.z_nm => sp,
                    _ => self.models[c].spectrum(d, false, &mut s.psf[c]),
                };
                let share = if c == 0 { self.split } else { 1.0 - self.split };
                let (x, y) = if c == 0 {
                    (e.x_nm, e.y_nm)
                } else {
                    let (x2, y2) = self.transform.apply(e.x_nm, e.y_nm);
                    (x2 / scale, y2 / scale)
                };
                self.models[c].add_to_image(
                    &spec,
                    x,
                    y,
                    e.photons * share,
                    &local,
                    &mut s.psf[c],
                    &mut s.chan[c],
                )?;
                last = Some((e.z_nm, spec));
            }
            let r = self.rects[c];
            for row in 0..r.height {
                for col in 0..r.width {
                    out[(r.y + row, r.x + col)] = s.chan[c][row * r.width + col];
                }
            }
        }
        Ok(())
    }

    /// Frame size (width, height) in px.
    pub fn frame_size(&self) -> (usize, usize) {
        self.frame
    }

    /// Pixel size (nm).
    pub fn pixel_nm(&self) -> f64 {
        self.pixel_nm
    }

    /// Reference-channel area where an emitter's geometric position lies at least `margin_px` inside channel 1
    /// and whose mapped position lies at least `margin_px` inside channel 2 (test helper for layouts).
    pub fn inside(&self, x_nm: f64, y_nm: f64, margin_px: f64) -> bool {
        let p = self.pixel_nm;
        let m = margin_px * p;
        let ok = |x: f64, y: f64, r: &Rect| {
            x >= m && y >= m && x <= r.width as f64 * p - m && y <= r.height as f64 * p - m
        };
        let (x2, y2) = self.transform.apply(x_nm, y_nm);
        ok(x_nm, y_nm, &self.rects[0]) && ok(x2, y2, &self.rects[1])
    }
}

/// Frame size (width, height) holding two channel regions of `w × h` px as the setup lays them out (halves
/// side by side or stacked; explicit rectangles: their bounding box).
pub fn frame_size_for(setup: &Setup, w: usize, h: usize) -> Result<(usize, usize), SimError> {
    use crate::instrument::setup::RegionSpec;
    let mut fw = 0;
    let mut fh = 0;
    let mut halves_h = false;
    let mut halves_v = false;
    for ch in &setup.channels {
        match &ch.region {
            RegionSpec::Left | RegionSpec::Right => halves_h = true,
            RegionSpec::Top | RegionSpec::Bottom => halves_v = true,
            RegionSpec::Rect(r) => {
                if r.width != w || r.height != h {
                    return bad(
                        "--channel-px",
                        format!(
                            "setup region {}×{} px does not match --channel-px {w}x{h}",
                            r.width, r.height
                        ),
                    );
                }
                fw = fw.max(r.x + r.width);
                fh = fh.max(r.y + r.height);
            }
        }
    }
    if halves_h && halves_v {
        return bad(
            "setup.channels",
            "mixes left/right with top/bottom halves".into(),
        );
    }
    if halves_h {
        fw = fw.max(2 * w);
        fh = fh.max(h);
    } else if halves_v {
        fw = fw.max(w);
        fh = fh.max(2 * h);
    }
    Ok((fw, fh))
}

/// Parameters of `ckm simulate calibration`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CalibrationSim {
    /// Channel size (px): width, height.
    pub channel_px: (usize, usize),
    /// Number of beads.
    pub beads: usize,
    /// Depth of the bead layer in the first frame (nm).
    pub z_start_nm: f64,
    /// Depth step per frame (nm).
    pub z_step_nm: f64,
    /// Number of frames.
    pub z_count: usize,
    /// Detected photons per bead per frame, both channels.
    pub photons: f64,
    /// Background photons per pixel per channel.
    pub background: f64,
    /// Minimum distance between beads (px).
    pub min_separation_px: f64,
    /// Keep beads this far inside both channels (px).
    pub margin_px: f64,
    /// Random seed.
    pub seed: u64,
    /// Seed of the camera noise if different from `seed` (same layout, new noise: repeated acquisitions).
    #[serde(default)]
    pub noise_seed: Option<u64>,
}

impl Default for CalibrationSim {
    fn default() -> Self {
        Self {
            channel_px: (128, 128),
            beads: 30,
            z_start_nm: -10000.0,
            z_step_nm: 100.0,
            z_count: 201,
            photons: 50000.0,
            background: 5.0,
            min_separation_px: 16.0,
            margin_px: 8.0,
            seed: 1,
            noise_seed: None,
        }
    }
}

/// Parameters of `ckm simulate movie`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MovieSim {
    /// Channel size (px): width, height.
    pub channel_px: (usize, usize),
    /// Number of frames.
    pub frames: usize,
    /// Emitters per µm² of the reference channel per frame (Poisson).
    pub density_per_um2: f64,
    /// Minimum detected photons per emitter (uniform between min and max).
    pub photons_min: f64,
    /// Maximum detected photons per emitter.
    pub photons_max: f64,
    /// Background photons per pixel per channel.
    pub background: f64,
    /// Minimum depth (nm).
    pub z_min_nm: f64,
    /// Maximum depth (nm).
    pub z_max_nm: f64,
    /// Keep emitters this far inside both channels (px).
    pub margin_px: f64,
    /// Minimum distance between emitters of one frame (px); 0 = none.
    pub min_separation_px: f64,
    /// Random seed.
    pub seed: u64,
}

impl Default for MovieSim {
    fn default() -> Self {
        Self {
            channel_px: (128, 128),
            frames: 100,
            density_per_um2: 0.01,
            photons_min: 1000.0,
            photons_max: 5000.0,
            background: 5.0,
            z_min_nm: -8000.0,
            z_max_nm: 8000.0,
            margin_px: 10.0,
            min_separation_px: 12.0,
            seed: 2,
        }
    }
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

/// Simulate a calibration z-stack: a flat layer of sub-resolution beads scanned through z (thesis §4.2).
///
/// # Errors
/// Invalid parameters or setup.
pub fn simulate_calibration(
    setup: &Setup,
    p: &CalibrationSim,
    transform: Option<ChannelTransform>,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Simulated, SimError> {
    if p.z_count == 0 {
        return bad("--z-count", "must be ≥ 1".into());
    }
    for (name, v) in [
        ("--z-start-nm", p.z_start_nm),
        ("--z-step-nm", p.z_step_nm),
        ("--photons", p.photons),
        ("--background", p.background),
    ] {
        if !v.is_finite() {
            return bad(name, format!("must be finite, got {v}"));
        }
    }
    if p.photons < 0.0 || p.background < 0.0 {
        return bad("--photons/--background", "must be ≥ 0".into());
    }
    let (fw, fh) = frame_size_for(setup, p.channel_px.0, p.channel_px.1)?;
    let pix = setup.pixel_size_nm;
    let t = transform.unwrap_or_else(|| {
        ChannelTransform::simulator_default(
            p.channel_px.0 as f64 * pix,
            p.channel_px.1 as f64 * pix,
            pix,
        )
    });
    let z_end = p.z_start_nm + p.z_step_nm * (p.z_count - 1) as f64;
    let r = BiplaneRenderer::new(
        setup,
        fw,
        fh,
        p.z_start_nm.min(z_end),
        p.z_start_nm.max(z_end),
        t,
    )?;
    let mut rng = ChaCha8Rng::seed_from_u64(p.seed);
    let pts = layout(&r, p.beads, p.min_separation_px, p.margin_px, &mut rng);
    let truth: Vec<Vec<Emitter>> = (0..p.z_count)
        .map(|k| {
            let z = p.z_start_nm + k as f64 * p.z_step_nm;
            pts.iter()
                .map(|&(x, y)| Emitter {
                    x_nm: x,
                    y_nm: y,
                    z_nm: z,
                    photons: p.photons,
                })
                .collect()
        })
        .collect();
    let camera = camera_for(setup)?;
    let qe = setup.camera.quantum_efficiency;
    let frames = render_all(
        &r,
        &camera,
        &truth,
        p.background,
        qe,
        p.noise_seed.unwrap_or(p.seed),
        progress,
    )?;
    Ok(Simulated {
        frames,
        truth,
        transform: t,
        rects: r.rects(),
    })
}

/// Simulate a movie of sparse blinking emitters at random x, y, z.
///
/// # Errors
/// Invalid parameters or setup.
pub fn simulate_movie(
    setup: &Setup,
    p: &MovieSim,
    transform: Option<ChannelTransform>,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Simulated, SimError> {
    for (name, v) in [
        ("--density-per-um2", p.density_per_um2),
        ("--photons-min", p.photons_min),
        ("--photons-max", p.photons_max),
        ("--background", p.background),
        ("--z-min-nm", p.z_min_nm),
        ("--z-max-nm", p.z_max_nm),
    ] {
        if !v.is_finite() || v < 0.0 && !name.starts_with("--z") {
            return bad(name, format!("must be finite and ≥ 0, got {v}"));
        }
    }
    if p.photons_min > p.photons_max {
        return bad("--photons-min", "must be ≤ --photons-max".into());
    }
    if p.z_min_nm > p.z_max_nm {
        return bad("--z-min-nm", "must be ≤ --z-max-nm".into());
    }
    let (fw, fh) = frame_size_for(setup, p.channel_px.0, p.channel_px.1)?;
    let pix = setup.pixel_size_nm;
    let t = transform.unwrap_or_else(|| {
        ChannelTransform::simulator_default(
            p.channel_px.0 as f64 * pix,
            p.channel_px.1 as f64 * pix,
            pix,
        )
    });
    let r = BiplaneRenderer::new(setup, fw, fh, p.z_min_nm, p.z_max_nm, t)?;
    let mut rng = ChaCha8Rng::seed_from_u64(p.seed);
    let area_um2 = (p.channel_px.0 as f64 * pix / 1000.0) * (p.channel_px.1 as f64 * pix / 1000.0);
    let truth: Vec<Vec<Emitter>> = (0..p.frames)
        .map(|_| {
            let n = poisson(&mut rng, p.density_per_um2 * area_um2);
            let pts = layout(&r, n, p.min_separation_px, p.margin_px, &mut rng);
            pts.into_iter()
                .map(|(x, y)| Emitter {
                    x_nm: x,
                    y_nm: y,
                    z_nm: p.z_min_nm + rng.gen::<f64>() * (p.z_max_nm - p.z_min_nm),
                    photons: p.photons_min + rng.gen::<f64>() * (p.photons_max - p.photons_min),
                })
                .collect()
        })
        .collect();
    let camera = camera_for(setup)?;
    let qe = setup.camera.quantum_efficiency;
    let frames = render_all(&r, &camera, &truth, p.background, qe, p.seed, progress)?;
    Ok(Simulated {
        frames,
        truth,
        transform: t,
        rects: r.rects(),
    })
}

// ---------------------------------------------------------------------------------------------------------
// Extended scenes (dense depth-map mode, thesis §2.6.1).

/// Parameters of `ckm simulate scene`: a textured extended object on a smooth depth surface.
///
/// Depth (nm, calibration z) at reference position `(x, y)` px of a `w × h` channel:
/// `z = z_centre + tilt·(x/w − ½) + bump·exp(−|(x, y) − (0.7w, 0.35h)|² / (2 (bump_sigma·w)²))`.
/// Texture: random ±1 Gaussian blobs (σ = `texture_px`, density 0.5 per px²) normalised to unit variance,
/// `object = mean·(1 + contrast·tanh(t))`; inside a disk of radius `flat_radius_px` at `(0.25w, 0.72h)` the
/// texture fades out (over 2 px) to a featureless patch at the mean level.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneSim {
    /// Channel size (px): width, height.
    pub channel_px: (usize, usize),
    /// Depth at the field centre before the bump (nm).
    pub z_centre_nm: f64,
    /// Depth change across the field along x (nm).
    pub tilt_nm: f64,
    /// Height of the Gaussian bump (nm).
    pub bump_nm: f64,
    /// Bump σ as a fraction of the channel width.
    pub bump_sigma: f64,
    /// Texture blob σ (px).
    pub texture_px: f64,
    /// Texture contrast (0…1).
    pub contrast: f64,
    /// Radius of the featureless patch (px); 0 = none.
    pub flat_radius_px: f64,
    /// Depth-layer spacing of the layered convolution (nm).
    pub layer_nm: f64,
    /// Random seed of the texture.
    pub seed: u64,
}

impl Default for SceneSim {
    fn default() -> Self {
        Self {
            channel_px: (128, 128),
            z_centre_nm: 0.0,
            tilt_nm: 7000.0,
            bump_nm: 2500.0,
            bump_sigma: 0.15,
            texture_px: 1.2,
            contrast: 0.6,
            flat_radius_px: 22.0,
            layer_nm: 50.0,
            seed: 7,
        }
    }
}

/// A rendered scene: noise-free channel images for an object of mean 1 photon per reference pixel (both
/// channels together), and the ground truth in the reference channel's frame.
pub struct Scene {
    /// Expected photons per pixel of each channel region (rows = y) for unit object mean.
    pub expected: [Array2<f64>; 2],
    /// True depth per reference-channel pixel (nm).
    pub depth_nm: Array2<f32>,
    /// True intensity per reference-channel pixel: the photons channel 1 would collect in focus, for unit
    /// object mean (i.e. object × channel-1 share).
    pub intensity: Array2<f32>,
    /// Texture weight per pixel (1 = fully textured, 0 = featureless patch).
    pub texture: Array2<f32>,
    /// The channel transform used.
    pub transform: ChannelTransform,
    /// The channel regions in the frame.
    pub rects: [Rect; 2],
    /// Full frame size (width, height) px.
    pub frame_size: (usize, usize),
}

/// A noisy exposure of a [`Scene`].
pub struct SceneExposure {
    /// Full frame in ADU (32-bit float, not rounded or clipped, so that high SNRs are representable).
    pub frame_adu: Array2<f32>,
    /// Object mean level used (photons per reference pixel, both channels).
    pub object_mean: f64,
}

/// Texture field: random ±1 Gaussian blobs, bucketed for evaluation at arbitrary points (px).
pub(crate) struct BlobField {
    blobs: Vec<(f64, f64, f64)>,
    cell: f64,
    nx: usize,
    ny: usize,
    x0: f64,
    y0: f64,
    buckets: Vec<Vec<u32>>,
    sigma: f64,
    norm: f64,
}

impl BlobField {
    /// Blobs of σ `sigma` px at density 0.5 px⁻² over `[x0, x1) × [y0, y1)` px, seeded.
    pub(crate) fn new(x0: f64, y0: f64, x1: f64, y1: f64, sigma: f64, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let density = 0.5;
        let area = (x1 - x0) * (y1 - y0);
        let n = poisson(&mut rng, density * area);
        let cell = (4.0 * sigma).max(1.0);
        let nx = ((x1 - x0) / cell).ceil() as usize + 1;
        let ny = ((y1 - y0) / cell).ceil() as usize + 1;
        let mut buckets = vec![Vec::new(); nx * ny];
        let mut blobs = Vec::with_capacity(n);
        for i in 0..n {
            let x = x0 + rng.gen::<f64>() * (x1 - x0);
            let y = y0 + rng.gen::<f64>() * (y1 - y0);
            let a = if rng.gen::<bool>() { 1.0 } else { -1.0 };
            blobs.push((x, y, a));
            let (cx, cy) = (((x - x0) / cell) as usize, ((y - y0) / cell) as usize);
            buckets[cy.min(ny - 1) * nx + cx.min(nx - 1)].push(i as u32);
        }
        // Variance of a ±1 shot-noise field of Gaussians: density · ∫g² = density · π σ².
        let norm = 1.0 / (density * std::f64::consts::PI * sigma * sigma).sqrt();
        Self {
            blobs,
            cell,
            nx,
            ny,
            x0,
            y0,
            buckets,
            sigma,
            norm,
        }
    }

    /// Field value at `(x, y)` px (unit variance).
    pub(crate) fn eval(&self, x: f64, y: f64) -> f64 {
        let cx = ((x - self.x0) / self.cell).floor() as i64;
        let cy = ((y - self.y0) / self.cell).floor() as i64;
        let inv = 1.0 / (2.0 * self.sigma * self.sigma);
        let mut s = 0.0;
        for by in cy - 1..=cy + 1 {
            for bx in cx - 1..=cx + 1 {
                if bx < 0 || by < 0 || bx >= self.nx as i64 || by >= self.ny as i64 {
                    continue;
                }
                for &i in &self.buckets[by as usize * self.nx + bx as usize] {
                    let (u, v, a) = self.blobs[i as usize];
                    let d2 = (u - x).powi(2) + (v - y).powi(2);
                    s += a * (-d2 * inv).exp();
                }
            }
        }
        s * self.norm
    }
}

impl SceneSim {
    /// Depth (nm) at reference position `(x, y)` px.
    pub fn depth_at(&self, x: f64, y: f64) -> f64 {
        let (w, h) = (self.channel_px.0 as f64, self.channel_px.1 as f64);
        let s = self.bump_sigma * w;
        let d2 = (x - 0.7 * w).powi(2) + (y - 0.35 * h).powi(2);
        self.z_centre_nm + self.tilt_nm * (x / w - 0.5) + self.bump_nm * (-d2 / (2.0 * s * s)).exp()
    }

    /// Texture weight (1 textured … 0 featureless) at reference position `(x, y)` px.
    pub fn texture_at(&self, x: f64, y: f64) -> f64 {
        if self.flat_radius_px <= 0.0 {
            return 1.0;
        }
        let (w, h) = (self.channel_px.0 as f64, self.channel_px.1 as f64);
        let r = ((x - 0.25 * w).powi(2) + (y - 0.72 * h).powi(2)).sqrt();
        ((r - self.flat_radius_px) / 2.0).clamp(0.0, 1.0)
    }
}

/// Inverse of the channel transform (nm → nm) by fixed-point iteration on the distortion.
fn inverse_transform(t: &ChannelTransform, x: f64, y: f64) -> Option<(f64, f64)> {
    let inv = t.affine.inverse()?;
    let mut q = inv.apply(x, y);
    for _ in 0..8 {
        let (fx, fy) = t.apply(q.0, q.1);
        let (dx, dy) = inv.apply_linear(x - fx, y - fy);
        q = (q.0 + dx, q.1 + dy);
    }
    Some(q)
}

/// Render an extended scene through both channels by depth-layered convolution (noise free).
///
/// Each channel's pixel grid, extended by the PSF domain on every side so that light from outside the field
/// enters as it would, is sampled at pixel centres (channel 2 through the inverse channel transform, with the
/// pixel-area factor `1/det A`). Each sample's photons are split linearly between the two depth layers
/// bracketing its depth, each layer is convolved with that channel's PSF at the layer depth (FFT), and the
/// layers are summed.
///
/// # Errors
/// Bad parameters, a setup without two equal regions, PSF planning errors.
pub fn render_scene(
    setup: &Setup,
    p: &SceneSim,
    transform: Option<ChannelTransform>,
) -> Result<Scene, SimError> {
    for (name, v) in [
        ("--z-centre-nm", p.z_centre_nm),
        ("--tilt-nm", p.tilt_nm),
        ("--bump-nm", p.bump_nm),
        ("--bump-sigma", p.bump_sigma),
        ("--texture-px", p.texture_px),
        ("--contrast", p.contrast),
        ("--flat-radius-px", p.flat_radius_px),
        ("--layer-nm", p.layer_nm),
    ] {
        if !v.is_finite() {
            return bad(name, format!("must be finite, got {v}"));
        }
    }
    if p.layer_nm < 1.0 {
        return bad("--layer-nm", format!("must be ≥ 1 nm, got {}", p.layer_nm));
    }
    if !(p.texture_px >= 0.3 && p.texture_px <= 50.0) {
        return bad(
            "--texture-px",
            format!("must be 0.3 … 50, got {}", p.texture_px),
        );
    }
    if !(0.0..=1.0).contains(&p.contrast) {
        return bad("--contrast", format!("must be 0 … 1, got {}", p.contrast));
    }
    if p.bump_sigma <= 0.0 || p.flat_radius_px < 0.0 {
        return bad("--bump-sigma/--flat-radius-px", "must be > 0 / ≥ 0".into());
    }
    let (cw, ch) = p.channel_px;
    let (fw, fh) = frame_size_for(setup, cw, ch)?;
    let pix = setup.pixel_size_nm;
    let t = transform.unwrap_or_else(|| {
        ChannelTransform::simulator_default(cw as f64 * pix, ch as f64 * pix, pix)
    });
    // Depth range over the extended field.
    let mut zlo = f64::INFINITY;
    let mut zhi = f64::NEG_INFINITY;
    let ext = 0.5 * cw.max(ch) as f64;
    let steps = 64;
    for i in 0..=steps {
        for j in 0..=steps {
            let x = -ext + (cw as f64 + 2.0 * ext) * j as f64 / steps as f64;
            let y = -ext + (ch as f64 + 2.0 * ext) * i as f64 / steps as f64;
            let z = p.depth_at(x, y);
            zlo = zlo.min(z);
            zhi = zhi.max(z);
        }
    }
    let r = BiplaneRenderer::new(setup, fw, fh, zlo - p.layer_nm, zhi + p.layer_nm, t)?;
    let n_dom = r.models[0].domain_px().max(r.models[1].domain_px());
    let margin = n_dom / 2 + 2;
    let field = BlobField::new(
        -(margin as f64) - 8.0 - ext,
        -(margin as f64) - 8.0 - ext,
        cw as f64 + margin as f64 + 8.0 + ext,
        ch as f64 + margin as f64 + 8.0 + ext,
        p.texture_px,
        p.seed,
    );
    let object =
        |x: f64, y: f64| -> f64 { 1.0 + p.contrast * p.texture_at(x, y) * field.eval(x, y).tanh() };
    let (ew, eh) = (cw + 2 * margin, ch + 2 * margin);
    let n = crate::instrument::psf::fast_size(ew.max(eh) + n_dom);
    let nl = ((zhi - zlo) / p.layer_nm).ceil() as usize + 2;
    let det = t.affine.det().abs();
    let scale = t.affine.mean_scale();
    let mut expected: Vec<Array2<f64>> = Vec::new();
    let mut planner = rustfft::FftPlanner::<f64>::new();
    let fwd = planner.plan_fft_forward(n);
    let inv = planner.plan_fft_inverse(n);
    use rustfft::num_complex::Complex64;
    for c in 0..2 {
        let share = if c == 0 { r.split } else { 1.0 - r.split };
        // Samples of the extended grid: (layer, weight-split photons).
        let mut layers: Vec<Vec<(usize, f64)>> = vec![Vec::new(); nl];
        for gy in 0..eh {
            for gx in 0..ew {
                let px = gx as f64 - margin as f64 + 0.5;
                let py = gy as f64 - margin as f64 + 0.5;
                let (qx, qy, area) = if c == 0 {
                    (px, py, 1.0)
                } else {
                    let Some((ux, uy)) = inverse_transform(&t, px * pix, py * pix) else {
                        return bad("channel transform", "is singular".into());
                    };
                    (ux / pix, uy / pix, 1.0 / det)
                };
                let photons = object(qx, qy) * share * area;
                let f = (p.depth_at(qx, qy) - zlo) / p.layer_nm;
                let k = (f.floor().max(0.0) as usize).min(nl - 2);
                let w1 = (f - k as f64).clamp(0.0, 1.0);
                let idx = gy * n + gx;
                layers[k].push((idx, photons * (1.0 - w1)));
                layers[k + 1].push((idx, photons * w1));
            }
        }
        let model = &r.models[c];
        let nd = model.domain_px();
        let roi = Rect {
            x: 0,
            y: 0,
            width: nd,
            height: nd,
        };
        let half = nd / 2;
        let parts: Vec<Vec<Complex64>> = layers
            .par_iter()
            .enumerate()
            .filter(|(_, l)| !l.is_empty())
            .map_init(
                || (model.scratch(), vec![0.0f64; nd * nd]),
                |(s, kbuf), (k, l)| -> Result<Vec<Complex64>, SimError> {
                    let z = zlo + k as f64 * p.layer_nm;
                    let spec = model.spectrum(z - r.offsets_nm[c], false, s);
                    let pm = model.pixel_nm();
                    let centre = (half as f64 + 0.5) * pm;
                    model.render_roi(
                        &spec,
                        centre,
                        centre,
                        &roi,
                        crate::instrument::psf::Deriv::Value,
                        s,
                        kbuf,
                    )?;
                    let mut kern = vec![Complex64::new(0.0, 0.0); n * n];
                    for i in 0..nd {
                        for j in 0..nd {
                            let rr = (i as i64 - half as i64).rem_euclid(n as i64) as usize;
                            let cc = (j as i64 - half as i64).rem_euclid(n as i64) as usize;
                            kern[rr * n + cc] += Complex64::new(kbuf[i * nd + j], 0.0);
                        }
                    }
                    let mut img = vec![Complex64::new(0.0, 0.0); n * n];
                    for &(idx, v) in l {
                        img[idx].re += v;
                    }
                    crate::util::fft::fft2_square(&mut kern, n, fwd.as_ref());
                    crate::util::fft::fft2_square(&mut img, n, fwd.as_ref());
                    for (a, b) in img.iter_mut().zip(&kern) {
                        *a *= *b;
                    }
                    Ok(img)
                },
            )
            .collect::<Result<_, SimError>>()?;
        let mut acc = vec![Complex64::new(0.0, 0.0); n * n];
        for part in &parts {
            for (a, b) in acc.iter_mut().zip(part) {
                *a += *b;
            }
        }
        crate::util::fft::fft2_square(&mut acc, n, inv.as_ref());
        let norm = 1.0 / (n * n) as f64;
        let _ = scale;
        expected.push(Array2::from_shape_fn((ch, cw), |(row, col)| {
            (acc[(row + margin) * n + col + margin].re * norm).max(0.0)
        }));
    }
    let depth_nm = Array2::from_shape_fn((ch, cw), |(y, x)| {
        p.depth_at(x as f64 + 0.5, y as f64 + 0.5) as f32
    });
    let intensity = Array2::from_shape_fn((ch, cw), |(y, x)| {
        (object(x as f64 + 0.5, y as f64 + 0.5) * r.split) as f32
    });
    let texture = Array2::from_shape_fn((ch, cw), |(y, x)| {
        p.texture_at(x as f64 + 0.5, y as f64 + 0.5) as f32
    });
    let mut it = expected.into_iter();
    let (e1, e2) = match (it.next(), it.next()) {
        (Some(a), Some(b)) => (a, b),
        _ => return bad("scene", "rendering failed".into()),
    };
    Ok(Scene {
        expected: [e1, e2],
        depth_nm,
        intensity,
        texture,
        transform: t,
        rects: r.rects(),
        frame_size: (fw, fh),
    })
}

/// Mean photons per channel pixel `m` with `20·log10(m / √(m + read_noise²)) = snr_db` (thesis Eq. 4.5 for
/// Poisson plus read noise).
pub fn mean_photons_for_snr(snr_db: f64, read_noise_e: f64) -> f64 {
    let s2 = 10f64.powf(snr_db / 10.0);
    let r2 = read_noise_e * read_noise_e;
    0.5 * (s2 + (s2 * s2 + 4.0 * s2 * r2).sqrt())
}

impl Scene {
    /// Expose the scene at `snr_db` (thesis Eq. 4.5 on the mean channel level): Poisson shot noise on the
    /// expected photons, Gaussian read noise, conversion to ADU with the setup's offset and sensitivity.
    ///
    /// # Errors
    /// Non-finite SNR or a non-positive sensitivity.
    pub fn expose(&self, setup: &Setup, snr_db: f64, seed: u64) -> Result<SceneExposure, SimError> {
        if !(snr_db.is_finite() && (0.0..=100.0).contains(&snr_db)) {
            return bad("--snr-db", format!("must be 0 … 100 dB, got {snr_db}"));
        }
        let cam = &setup.camera;
        if !(cam.sensitivity_e_per_adu.is_finite() && cam.sensitivity_e_per_adu > 0.0) {
            return bad(
                "camera.sensitivity_e_per_adu",
                format!("must be > 0, got {}", cam.sensitivity_e_per_adu),
            );
        }
        let m = mean_photons_for_snr(snr_db, cam.read_noise_e);
        let mean_ch = self.expected[0].mean().unwrap_or(0.0);
        if mean_ch.is_nan() || mean_ch <= 0.0 {
            return bad("scene", "renders no light".into());
        }
        let level = m / mean_ch;
        let (fw, fh) = self.frame_size;
        let mut frame = Array2::<f32>::from_elem((fh, fw), cam.offset_adu as f32);
        use rand_distr::{Distribution, Normal, Poisson};
        let normal = Normal::new(0.0, cam.read_noise_e.max(0.0))
            .map_err(|e| SimError::Camera(e.to_string()))?;
        for c in 0..2 {
            let rect = self.rects[c];
            let exp = &self.expected[c];
            let rows: Vec<Vec<f32>> = (0..rect.height)
                .into_par_iter()
                .map(|row| {
                    let mut rng = ChaCha8Rng::seed_from_u64(
                        seed ^ ((c as u64 + 1) << 40) ^ (row as u64).wrapping_mul(0x9E37_79B9),
                    );
                    (0..rect.width)
                        .map(|col| {
                            let lam = exp[[row, col]] * level;
                            let e = match Poisson::new(lam) {
                                Ok(d) => d.sample(&mut rng),
                                Err(_) => 0.0,
                            } + normal.sample(&mut rng);
                            (e / cam.sensitivity_e_per_adu + cam.offset_adu) as f32
                        })
                        .collect()
                })
                .collect();
            for (row, vals) in rows.iter().enumerate() {
                for (col, &v) in vals.iter().enumerate() {
                    frame[[rect.y + row, rect.x + col]] = v;
                }
            }
        }
        Ok(SceneExposure {
            frame_adu: frame,
            object_mean: level,
        })
    }
}
