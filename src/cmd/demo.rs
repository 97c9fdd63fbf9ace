//! `ckm demo`: the main job on built-in defaults.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use ckm::setup::Setup;

use super::crlb::{ConfigArg, CrlbArgs};
use super::simulate::{CalibrationArgs, MovieArgs, TransformArgs};
use super::SetupArg;

/// Options of `ckm demo`.
#[derive(Args, Debug)]
pub struct DemoArgs {
    /// Output directory.
    #[arg(long, default_value = "ckm-demo")]
    pub out: PathBuf,
    /// Random seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
}

fn default_transform() -> TransformArgs {
    TransformArgs {
        ch2_rotation_deg: 0.4,
        ch2_scale: 1.006,
        ch2_shear: 0.001,
        ch2_shift_x_px: 1.3,
        ch2_shift_y_px: -0.8,
        ch2_distortion_px: 0.3,
    }
}

/// Run the demo.
pub fn run(a: DemoArgs) -> Result<()> {
    let setup = Setup::demo();
    let setup_arg = SetupArg { setup: None };
    eprintln!(
        "ckm demo → {}/ (thesis instrument: 40×, 0.5 NA, 532 nm, α = 3 waves, ±3.85 µm planes)",
        a.out.display()
    );
    let cal = CalibrationArgs {
        setup: setup_arg.clone(),
        out: a.out.join("calibration"),
        channel_px: (128, 128),
        beads: 30,
        z_start_nm: -10000.0,
        z_step_nm: 100.0,
        z_count: 201,
        photons: 50000.0,
        background: 5.0,
        min_separation_px: 16.0,
        margin_px: 8.0,
        seed: a.seed,
        transform: default_transform(),
    };
    super::simulate::calibration(&setup, &cal)?;
    let mov = MovieArgs {
        setup: setup_arg.clone(),
        out: a.out.join("movie"),
        channel_px: (128, 128),
        frames: 200,
        density_per_um2: 0.01,
        photons_min: 1000.0,
        photons_max: 5000.0,
        background: 5.0,
        z_min_nm: -8000.0,
        z_max_nm: 8000.0,
        min_separation_px: 12.0,
        margin_px: 10.0,
        seed: a.seed + 1,
        transform: default_transform(),
    };
    super::simulate::movie(&setup, &mov)?;
    let cr = CrlbArgs {
        setup: setup_arg,
        photons: 3000.0,
        background: 5.0,
        z_min_nm: -8000.0,
        z_max_nm: 8000.0,
        z_step_nm: 1000.0,
        config: ConfigArg::Biplane,
        astig_separation_nm: 5650.0,
        aperture_shift: 0.52,
        aperture_shift_angle_deg: 45.0,
        roi_px: None,
        nuisance: false,
        json: false,
    };
    let r = super::crlb::report(&cr)?;
    println!(
        "Cramér–Rao bound for the demo movie (3,000 photons, 5 e⁻/px background per channel):"
    );
    print!("{}", r.to_text());
    Ok(())
}
