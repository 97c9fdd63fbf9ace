//! Movies of sparse blinking emitters at random positions and depths (`ckm simulate movie`).

use rand::Rng;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::instrument::setup::Setup;
use crate::instrument::simulate::{
    bad, camera_for, frame_size_for, layout, poisson, render_all, BiplaneRenderer,
    ChannelTransform, Emitter, SimError, Simulated,
};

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
