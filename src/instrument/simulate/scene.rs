//! Extended scenes for the dense depth-map mode (thesis §2.6.1, `ckm simulate scene`): a textured object on a
//! smooth depth surface, rendered through both channels by depth-layered convolution, and its noisy exposures.

use ndarray::Array2;
use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::instrument::psf::{Deriv, PsfModel};
use crate::instrument::setup::Setup;
use crate::instrument::simulate::transform::inverse_transform;
use crate::instrument::simulate::{
    bad, frame_size_for, poisson, BiplaneRenderer, ChannelTransform, SimError,
};
use crate::util::fft::fft2_square;
use crate::util::geometry::Rect;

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
    p.check()?;
    let (cw, ch) = p.channel_px;
    let (fw, fh) = frame_size_for(setup, cw, ch)?;
    let pix = setup.pixel_size_nm;
    let t = transform.unwrap_or_else(|| {
        ChannelTransform::simulator_default(cw as f64 * pix, ch as f64 * pix, pix)
    });
    let ext = 0.5 * cw.max(ch) as f64;
    let (zlo, zhi) = p.depth_range(ext);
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
    let grid = LayerGrid {
        margin,
        extended_px: (ew, eh),
        n: crate::instrument::psf::fast_size(ew.max(eh) + n_dom),
        layers: ((zhi - zlo) / p.layer_nm).ceil() as usize + 2,
        z0_nm: zlo,
        layer_nm: p.layer_nm,
    };
    let mut planner = rustfft::FftPlanner::<f64>::new();
    let fwd = planner.plan_fft_forward(grid.n);
    let inv = planner.plan_fft_inverse(grid.n);
    let mut expected: Vec<Array2<f64>> = Vec::new();
    for c in 0..2 {
        let share = if c == 0 { r.split } else { 1.0 - r.split };
        let layers = grid.samples(c, p, &t, pix, share, &object)?;
        expected.push(grid.convolve(
            &r.models[c],
            r.offsets_nm[c],
            &layers,
            (cw, ch),
            (fwd.as_ref(), inv.as_ref()),
        )?);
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

impl SceneSim {
    /// Check the parameters (finite, layer spacing ≥ 1 nm, texture 0.3 … 50 px, contrast 0 … 1, bump σ > 0,
    /// featureless radius ≥ 0).
    fn check(&self) -> Result<(), SimError> {
        let p = self;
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
        Ok(())
    }

    /// Smallest and largest depth (nm) over the channel extended by `ext` px on every side (sampled on a
    /// 65 × 65 grid).
    fn depth_range(&self, ext: f64) -> (f64, f64) {
        let (cw, ch) = self.channel_px;
        let mut zlo = f64::INFINITY;
        let mut zhi = f64::NEG_INFINITY;
        let steps = 64;
        for i in 0..=steps {
            for j in 0..=steps {
                let x = -ext + (cw as f64 + 2.0 * ext) * j as f64 / steps as f64;
                let y = -ext + (ch as f64 + 2.0 * ext) * i as f64 / steps as f64;
                let z = self.depth_at(x, y);
                zlo = zlo.min(z);
                zhi = zhi.max(z);
            }
        }
        (zlo, zhi)
    }
}

/// The grid of the layered convolution: the channel extended by `margin` px on every side, embedded in an
/// `n × n` FFT canvas, and the depth layers `z0_nm + k·layer_nm`.
struct LayerGrid {
    margin: usize,
    /// Extended grid (width, height) px.
    extended_px: (usize, usize),
    n: usize,
    layers: usize,
    z0_nm: f64,
    layer_nm: f64,
}

/// Samples of one depth layer: (canvas index, photons).
type LayerSamples = Vec<(usize, f64)>;

impl LayerGrid {
    /// The photons of channel `c` (its `share` of the object `object`, per extended-grid pixel) split
    /// linearly between the two layers bracketing each sample's depth; channel 2 samples the object through
    /// the inverse of `t` with the pixel-area factor `1/det A` (`pix`: pixel size, nm).
    fn samples(
        &self,
        c: usize,
        p: &SceneSim,
        t: &ChannelTransform,
        pix: f64,
        share: f64,
        object: &dyn Fn(f64, f64) -> f64,
    ) -> Result<Vec<LayerSamples>, SimError> {
        let (ew, eh) = self.extended_px;
        let (margin, n, nl) = (self.margin, self.n, self.layers);
        let det = t.affine.det().abs();
        let mut layers: Vec<LayerSamples> = vec![Vec::new(); nl];
        for gy in 0..eh {
            for gx in 0..ew {
                let px = gx as f64 - margin as f64 + 0.5;
                let py = gy as f64 - margin as f64 + 0.5;
                let (qx, qy, area) = if c == 0 {
                    (px, py, 1.0)
                } else {
                    let Some((ux, uy)) = inverse_transform(t, px * pix, py * pix) else {
                        return bad("channel transform", "is singular".into());
                    };
                    (ux / pix, uy / pix, 1.0 / det)
                };
                let photons = object(qx, qy) * share * area;
                let f = (p.depth_at(qx, qy) - self.z0_nm) / self.layer_nm;
                let k = (f.floor().max(0.0) as usize).min(nl - 2);
                let w1 = (f - k as f64).clamp(0.0, 1.0);
                let idx = gy * n + gx;
                layers[k].push((idx, photons * (1.0 - w1)));
                layers[k + 1].push((idx, photons * w1));
            }
        }
        Ok(layers)
    }

    /// Every non-empty layer convolved with `model`'s PSF at its depth (defocus = depth − `offset_nm`), summed,
    /// and cropped to the channel (`channel_px` = (width, height)): expected photons per pixel, rows = y.
    fn convolve(
        &self,
        model: &PsfModel,
        offset_nm: f64,
        layers: &[LayerSamples],
        (cw, ch): (usize, usize),
        (fwd, inv): (&dyn rustfft::Fft<f64>, &dyn rustfft::Fft<f64>),
    ) -> Result<Array2<f64>, SimError> {
        use rustfft::num_complex::Complex64;
        let (n, margin) = (self.n, self.margin);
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
                    let z = self.z0_nm + k as f64 * self.layer_nm;
                    let spec = model.spectrum(z - offset_nm, false, s);
                    let pm = model.pixel_nm();
                    let centre = (half as f64 + 0.5) * pm;
                    model.render_roi(&spec, centre, centre, &roi, Deriv::Value, s, kbuf)?;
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
                    fft2_square(&mut kern, n, fwd);
                    fft2_square(&mut img, n, fwd);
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
        fft2_square(&mut acc, n, inv);
        let norm = 1.0 / (n * n) as f64;
        Ok(Array2::from_shape_fn((ch, cw), |(row, col)| {
            (acc[(row + margin) * n + col + margin].re * norm).max(0.0)
        }))
    }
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
