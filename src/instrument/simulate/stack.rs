//! Calibration z-stacks: a flat layer of sub-resolution beads scanned through focus (`ckm simulate calibration`).

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::instrument::setup::Setup;
use crate::instrument::simulate::{
    bad, camera_for, frame_size_for, layout, render_all, BiplaneRenderer, ChannelTransform,
    Emitter, SimError, Simulated,
};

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
