//! Instrument simulator: biplane cubic-mask images of beads and blinking emitters through the camera model.
//!
//! * Channel 1 (the reference channel, first in the setup) sees an emitter at reference position `(x, y)` with
//!   defocus `z − focus_offset(1)`; the PSF model ([`crate::psf`]) includes the cubic mask's translation.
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

use crate::camera::Camera;
use crate::geometry::{Affine2, Rect};
use crate::psf::{PsfError, PsfModel, PsfScratch, PupilParams};
use crate::setup::Setup;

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

/// Pupil parameters of a setup.
pub fn pupil_from_setup(setup: &Setup) -> PupilParams {
    let o = &setup.optics;
    PupilParams::cubic(
        o.numerical_aperture,
        o.immersion_index,
        o.wavelength_nm,
        o.cubic_alpha_waves,
        o.cubic_angle_deg.to_radians(),
    )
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
            let mut last: Option<(f64, crate::psf::PsfSpectrum)> = None;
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
    use crate::setup::RegionSpec;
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
