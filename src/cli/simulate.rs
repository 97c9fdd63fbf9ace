//! `ckm simulate calibration|movie|scene`.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::{Args, Subcommand};
use serde_json::json;

use ckm::instrument::setup::Setup;
use ckm::instrument::simulate::{self, CalibrationSim, ChannelTransform, MovieSim, Simulated};
use ckm::io::table::TruthRow;

use super::{ensure_dir, finite, parse_size, progress, write_json, SetupArg};

/// What to simulate.
#[derive(Subcommand, Debug)]
pub enum SimulateCommand {
    /// A flat layer of sub-resolution beads scanned through z (the calibration sample, thesis §4.2).
    /// Writes DIR/stack.tif, DIR/setup.json, DIR/truth.csv, DIR/simulation.json.
    Calibration(CalibrationArgs),
    /// Sparse blinking emitters at random x, y, z. Writes DIR/movie.tif, DIR/truth.csv, DIR/setup.json,
    /// DIR/simulation.json.
    Movie(MovieArgs),
    /// A textured extended scene on a known smooth depth surface (tilted plane + bump, with a featureless
    /// patch), rendered by depth-layered convolution through both channels (the dense depth-map mode, thesis
    /// §2.6.1). Writes DIR/frame.tif (32-bit float ADU), DIR/depth_truth.tif (nm), DIR/intensity_truth.tif
    /// (photons), DIR/texture_truth.tif (1 textured … 0 featureless), DIR/setup.json, DIR/simulation.json.
    Scene(SceneArgs),
}

/// The second channel's transform relative to the first.
#[derive(Args, Debug, Clone)]
pub struct TransformArgs {
    /// Rotation of channel 2 relative to channel 1 (degrees, about the field centre).
    #[arg(long, default_value_t = 0.4, value_parser = finite)]
    pub ch2_rotation_deg: f64,
    /// Magnification of channel 2 relative to channel 1.
    #[arg(long, default_value_t = 1.006, value_parser = finite)]
    pub ch2_scale: f64,
    /// Shear of channel 2.
    #[arg(long, default_value_t = 0.001, value_parser = finite)]
    pub ch2_shear: f64,
    /// Shift of channel 2, x (px).
    #[arg(long, default_value_t = 1.3, value_parser = finite, allow_negative_numbers = true)]
    pub ch2_shift_x_px: f64,
    /// Shift of channel 2, y (px).
    #[arg(long, default_value_t = -0.8, value_parser = finite, allow_negative_numbers = true)]
    pub ch2_shift_y_px: f64,
    /// Non-linear distortion amplitude at the field corner (px).
    #[arg(long, default_value_t = 0.3, value_parser = finite)]
    pub ch2_distortion_px: f64,
}

impl TransformArgs {
    fn build(&self, setup: &Setup, channel_px: (usize, usize)) -> ChannelTransform {
        let p = setup.pixel_size_nm;
        ChannelTransform::from_parts(
            channel_px.0 as f64 * p,
            channel_px.1 as f64 * p,
            p,
            self.ch2_rotation_deg,
            self.ch2_scale,
            self.ch2_shear,
            (self.ch2_shift_x_px, self.ch2_shift_y_px),
            self.ch2_distortion_px,
        )
    }
}

/// Options of `ckm simulate calibration`.
#[derive(Args, Debug, Clone)]
pub struct CalibrationArgs {
    #[command(flatten)]
    pub setup: SetupArg,
    /// Output directory.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Size of each channel region (px), WIDTHxHEIGHT.
    #[arg(long, default_value = "128x128", value_parser = parse_size)]
    pub channel_px: (usize, usize),
    /// Number of beads.
    #[arg(long, default_value_t = 30)]
    pub beads: usize,
    /// Depth of the bead layer in the first frame (nm).
    #[arg(long, default_value_t = -10000.0, value_parser = finite, allow_negative_numbers = true)]
    pub z_start_nm: f64,
    /// Depth step between frames (nm).
    #[arg(long, default_value_t = 100.0, value_parser = finite, allow_negative_numbers = true)]
    pub z_step_nm: f64,
    /// Number of frames.
    #[arg(long, default_value_t = 201)]
    pub z_count: usize,
    /// Detected photons per bead per frame, both channels (e⁻).
    #[arg(long, default_value_t = 50000.0, value_parser = finite)]
    pub photons: f64,
    /// Background per pixel per channel (e⁻).
    #[arg(long, default_value_t = 5.0, value_parser = finite)]
    pub background: f64,
    /// Minimum distance between beads (px).
    #[arg(long, default_value_t = 16.0, value_parser = finite)]
    pub min_separation_px: f64,
    /// Keep beads this far inside both channels (px).
    #[arg(long, default_value_t = 8.0, value_parser = finite)]
    pub margin_px: f64,
    /// Random seed (bead layout and camera noise).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Separate seed for the camera noise: the same layout with new noise (repeated acquisitions, Eq. 4.8).
    #[arg(long)]
    pub noise_seed: Option<u64>,
    #[command(flatten)]
    pub transform: TransformArgs,
}

/// Options of `ckm simulate movie`.
#[derive(Args, Debug, Clone)]
pub struct MovieArgs {
    #[command(flatten)]
    pub setup: SetupArg,
    /// Output directory.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Size of each channel region (px), WIDTHxHEIGHT.
    #[arg(long, default_value = "128x128", value_parser = parse_size)]
    pub channel_px: (usize, usize),
    /// Number of frames.
    #[arg(long, default_value_t = 100)]
    pub frames: usize,
    /// Emitters per µm² of the reference channel per frame (Poisson mean).
    #[arg(long, default_value_t = 0.01, value_parser = finite)]
    pub density_per_um2: f64,
    /// Minimum detected photons per emitter (uniform between min and max, e⁻).
    #[arg(long, default_value_t = 1000.0, value_parser = finite)]
    pub photons_min: f64,
    /// Maximum detected photons per emitter (e⁻).
    #[arg(long, default_value_t = 5000.0, value_parser = finite)]
    pub photons_max: f64,
    /// Background per pixel per channel (e⁻).
    #[arg(long, default_value_t = 5.0, value_parser = finite)]
    pub background: f64,
    /// Minimum depth (nm).
    #[arg(long, default_value_t = -8000.0, value_parser = finite, allow_negative_numbers = true)]
    pub z_min_nm: f64,
    /// Maximum depth (nm).
    #[arg(long, default_value_t = 8000.0, value_parser = finite, allow_negative_numbers = true)]
    pub z_max_nm: f64,
    /// Minimum distance between emitters of one frame (px).
    #[arg(long, default_value_t = 12.0, value_parser = finite)]
    pub min_separation_px: f64,
    /// Keep emitters this far inside both channels (px).
    #[arg(long, default_value_t = 10.0, value_parser = finite)]
    pub margin_px: f64,
    /// Random seed.
    #[arg(long, default_value_t = 2)]
    pub seed: u64,
    #[command(flatten)]
    pub transform: TransformArgs,
}

/// Options of `ckm simulate scene`.
#[derive(Args, Debug, Clone)]
pub struct SceneArgs {
    #[command(flatten)]
    pub setup: SetupArg,
    /// Output directory.
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Size of each channel region (px), WIDTHxHEIGHT.
    #[arg(long, default_value = "128x128", value_parser = parse_size)]
    pub channel_px: (usize, usize),
    /// Signal-to-noise ratio, 20·log10(mean / noise σ) of a channel (thesis Eq. 4.5; Poisson + read noise).
    #[arg(long, default_value_t = 60.0, value_parser = finite)]
    pub snr_db: f64,
    /// Depth at the field centre before the bump (nm, calibration z).
    #[arg(long, default_value_t = 0.0, value_parser = finite, allow_negative_numbers = true)]
    pub z_centre_nm: f64,
    /// Depth change across the field along x (nm).
    #[arg(long, default_value_t = 7000.0, value_parser = finite, allow_negative_numbers = true)]
    pub tilt_nm: f64,
    /// Height of the Gaussian bump at (0.7 w, 0.35 h) (nm).
    #[arg(long, default_value_t = 2500.0, value_parser = finite, allow_negative_numbers = true)]
    pub bump_nm: f64,
    /// Bump σ as a fraction of the channel width.
    #[arg(long, default_value_t = 0.15, value_parser = finite)]
    pub bump_sigma: f64,
    /// Texture blob σ (px).
    #[arg(long, default_value_t = 1.2, value_parser = finite)]
    pub texture_px: f64,
    /// Texture contrast (0…1).
    #[arg(long, default_value_t = 0.6, value_parser = finite)]
    pub contrast: f64,
    /// Radius of the featureless patch at (0.25 w, 0.72 h) (px); 0 = none.
    #[arg(long, default_value_t = 22.0, value_parser = finite)]
    pub flat_radius_px: f64,
    /// Depth-layer spacing of the layered convolution (nm).
    #[arg(long, default_value_t = 50.0, value_parser = finite)]
    pub layer_nm: f64,
    /// Random seed (texture and camera noise).
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
    #[command(flatten)]
    pub transform: TransformArgs,
}

/// Simulate an extended scene into `a.out`.
pub fn scene(setup: &Setup, a: &SceneArgs) -> Result<()> {
    let p = simulate::SceneSim {
        channel_px: a.channel_px,
        z_centre_nm: a.z_centre_nm,
        tilt_nm: a.tilt_nm,
        bump_nm: a.bump_nm,
        bump_sigma: a.bump_sigma,
        texture_px: a.texture_px,
        contrast: a.contrast,
        flat_radius_px: a.flat_radius_px,
        layer_nm: a.layer_nm,
        seed: a.seed,
    };
    ensure_dir(&a.out)?;
    let t = a.transform.build(setup, a.channel_px);
    let sc = simulate::render_scene(setup, &p, Some(t))?;
    let ex = sc.expose(setup, a.snr_db, a.seed)?;
    let w = |name: &str, img: &ndarray::Array2<f32>| -> Result<()> {
        let path = a.out.join(name);
        ckm::io::tiff::write_stack_f32(&path, std::slice::from_ref(img))
            .with_context(|| format!("writing {}", path.display()))
    };
    w("frame.tif", &ex.frame_adu)?;
    w("depth_truth.tif", &sc.depth_nm)?;
    let level = ex.object_mean as f32;
    w("intensity_truth.tif", &sc.intensity.mapv(|v| v * level))?;
    w("texture_truth.tif", &sc.texture)?;
    ckm::util::write_atomic(&a.out.join("setup.json"), setup.to_json_pretty().as_bytes())
        .context("writing setup.json")?;
    let (zlo, zhi) = sc
        .depth_nm
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &v| {
            (l.min(v), h.max(v))
        });
    write_json(
        &a.out.join("simulation.json"),
        &json!({
            "schema": "ckm-simulation/1",
            "kind": "scene",
            "ckm_version": env!("CARGO_PKG_VERSION"),
            "params": serde_json::to_value(&p)?,
            "snr_db": a.snr_db,
            "mean_photons_per_channel_px": simulate::mean_photons_for_snr(a.snr_db, setup.camera.read_noise_e),
            "object_mean_photons_per_px": ex.object_mean,
            "depth_range_nm": [zlo, zhi],
            "frame_size_px": [sc.frame_size.0, sc.frame_size.1],
            "channel_rects": sc.rects,
            "channel_transform": sc.transform,
            "frame_convention": "frame.tif is 32-bit float ADU = photons / sensitivity + offset, not rounded or \
                clipped (high SNRs exceed 16 bits)",
            "truth_convention": "depth_truth.tif (nm, calibration z), intensity_truth.tif (photons channel 1 \
                collects per pixel in focus) and texture_truth.tif are per pixel of the reference channel region",
            "setup": serde_json::from_str::<serde_json::Value>(&setup.to_json_pretty())?,
        }),
    )?;
    eprintln!(
        "simulated scene: {}×{} px channels, depth {zlo:.0} … {zhi:.0} nm, {} dB → {}",
        a.channel_px.0,
        a.channel_px.1,
        a.snr_db,
        a.out.join("frame.tif").display()
    );
    Ok(())
}

/// Run a simulate subcommand.
pub fn run(c: SimulateCommand) -> Result<()> {
    match c {
        SimulateCommand::Calibration(a) => {
            let setup = a.setup.load()?;
            calibration(&setup, &a)?;
        }
        SimulateCommand::Movie(a) => {
            let setup = a.setup.load()?;
            movie(&setup, &a)?;
        }
        SimulateCommand::Scene(a) => {
            let setup = a.setup.load()?;
            scene(&setup, &a)?;
        }
    }
    Ok(())
}

/// Simulate a calibration stack into `a.out`; returns the simulation.
pub fn calibration(setup: &Setup, a: &CalibrationArgs) -> Result<Simulated> {
    let p = CalibrationSim {
        channel_px: a.channel_px,
        beads: a.beads,
        z_start_nm: a.z_start_nm,
        z_step_nm: a.z_step_nm,
        z_count: a.z_count,
        photons: a.photons,
        background: a.background,
        min_separation_px: a.min_separation_px,
        margin_px: a.margin_px,
        seed: a.seed,
        noise_seed: a.noise_seed,
    };
    ensure_dir(&a.out)?;
    let t = a.transform.build(setup, a.channel_px);
    let pb = progress(p.z_count as u64, "calibration");
    let sim = simulate::simulate_calibration(setup, &p, Some(t), &|n| pb.set_position(n as u64))?;
    pb.finish_and_clear();
    write_outputs(
        setup,
        &sim,
        &a.out,
        "stack.tif",
        "calibration",
        serde_json::to_value(&p)?,
        p.background,
    )?;
    eprintln!(
        "simulated calibration stack: {} frames, {} beads → {}",
        sim.frames.len(),
        sim.truth.first().map_or(0, |f| f.len()),
        a.out.join("stack.tif").display()
    );
    Ok(sim)
}

/// Simulate a movie into `a.out`; returns the simulation.
pub fn movie(setup: &Setup, a: &MovieArgs) -> Result<Simulated> {
    let p = MovieSim {
        channel_px: a.channel_px,
        frames: a.frames,
        density_per_um2: a.density_per_um2,
        photons_min: a.photons_min,
        photons_max: a.photons_max,
        background: a.background,
        z_min_nm: a.z_min_nm,
        z_max_nm: a.z_max_nm,
        min_separation_px: a.min_separation_px,
        margin_px: a.margin_px,
        seed: a.seed,
    };
    ensure_dir(&a.out)?;
    let t = a.transform.build(setup, a.channel_px);
    let pb = progress(p.frames as u64, "movie");
    let sim = simulate::simulate_movie(setup, &p, Some(t), &|n| pb.set_position(n as u64))?;
    pb.finish_and_clear();
    write_outputs(
        setup,
        &sim,
        &a.out,
        "movie.tif",
        "movie",
        serde_json::to_value(&p)?,
        p.background,
    )?;
    let n: usize = sim.truth.iter().map(|f| f.len()).sum();
    eprintln!(
        "simulated movie: {} frames, {n} emitters → {}",
        sim.frames.len(),
        a.out.join("movie.tif").display()
    );
    Ok(sim)
}

fn write_outputs(
    setup: &Setup,
    sim: &Simulated,
    dir: &Path,
    tif: &str,
    kind: &str,
    params: serde_json::Value,
    background: f64,
) -> Result<()> {
    let path = dir.join(tif);
    ckm::io::tiff::write_stack_u16(&path, &sim.frames)
        .with_context(|| format!("writing {}", path.display()))?;
    let rows: Vec<TruthRow> = sim
        .truth
        .iter()
        .enumerate()
        .flat_map(|(k, ems)| {
            ems.iter().map(move |e| TruthRow {
                frame: k as u32,
                x_nm: e.x_nm,
                y_nm: e.y_nm,
                z_nm: e.z_nm,
                photons: e.photons,
                background,
            })
        })
        .collect();
    let truth = dir.join("truth.csv");
    ckm::io::table::write_truth_csv(&truth, &rows)
        .with_context(|| format!("writing {}", truth.display()))?;
    ckm::util::write_atomic(&dir.join("setup.json"), setup.to_json_pretty().as_bytes())
        .context("writing setup.json")?;
    let (fw, fh) = (
        sim.frames.first().map_or(0, |f| f.ncols()),
        sim.frames.first().map_or(0, |f| f.nrows()),
    );
    write_json(
        &dir.join("simulation.json"),
        &json!({
            "schema": "ckm-simulation/1",
            "kind": kind,
            "ckm_version": env!("CARGO_PKG_VERSION"),
            "params": params,
            "frame_size_px": [fw, fh],
            "channel_rects": sim.rects,
            "channel_transform": sim.transform,
            "photon_convention": "photons and background are detected photoelectrons (e⁻); the camera model \
                receives photons / quantum_efficiency incident photons",
            "truth_convention": "truth.csv positions are geometric emitter positions in the reference channel \
                (first channel of the setup), nm; frame 1-based",
            "setup": serde_json::from_str::<serde_json::Value>(&setup.to_json_pretty())?,
        }),
    )
}
