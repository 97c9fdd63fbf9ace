//! `ckm demo`: the main job on built-in defaults — simulate → calibrate → localise → score → render.

use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use ckm::instrument::setup::Setup;

use super::calibrate::CalibrateArgs;
use super::crlb::{ConfigArg, CrlbArgs};
use super::localize::{LateralArg, LocalizeArgs};
use super::score::{RenderArgs, ScoreArgs};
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
    /// Frames of the simulated movie.
    #[arg(long, default_value_t = 200)]
    pub frames: usize,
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
        "ckm demo → {}/ (thesis instrument: 40×, 0.5 NA, 532 nm, α = 3 waves, focal planes at ∓3.85 µm)",
        a.out.display()
    );
    std::fs::create_dir_all(&a.out)?;
    let cal_dir = a.out.join("calibration");
    let cal = CalibrationArgs {
        setup: setup_arg.clone(),
        out: cal_dir.clone(),
        channel_px: (256, 256),
        beads: 30,
        z_start_nm: -10000.0,
        z_step_nm: 100.0,
        z_count: 201,
        photons: 1e6,
        background: 5.0,
        min_separation_px: 40.0,
        margin_px: 26.0,
        seed: a.seed,
        noise_seed: None,
        transform: default_transform(),
    };
    eprintln!("1/5 simulate a calibration bead stack (201 planes, −10 … +10 µm)");
    super::simulate::calibration(&setup, &cal)?;
    eprintln!("2/5 calibrate");
    let profile_dir = a.out.join("profile");
    super::calibrate::run(CalibrateArgs {
        stack: cal_dir.join("stack.tif"),
        setup: Some(cal_dir.join("setup.json")),
        z_start_nm: Some(-10000.0),
        z_step_nm: Some(100.0),
        z_file: None,
        out: profile_dir.clone(),
        force: true,
        json: false,
        nsr: 0.02,
        psf_window_px: None,
        spline_window_px: None,
        fit_window_px: 11,
        sections: (3, 3),
    })?;
    let mov_dir = a.out.join("movie");
    let mov = MovieArgs {
        setup: setup_arg.clone(),
        out: mov_dir.clone(),
        channel_px: (256, 256),
        frames: a.frames,
        density_per_um2: 0.004,
        photons_min: 1000.0,
        photons_max: 5000.0,
        background: 2.0,
        z_min_nm: -8000.0,
        z_max_nm: 8000.0,
        min_separation_px: 12.0,
        margin_px: 20.0,
        seed: a.seed + 1,
        transform: default_transform(),
    };
    eprintln!("3/5 simulate a movie of blinking emitters (z −8 … +8 µm, 1,000–5,000 photons)");
    super::simulate::movie(&setup, &mov)?;
    eprintln!("4/5 localise");
    let locs = a.out.join("localizations.csv");
    super::localize::run_cli(LocalizeArgs {
        movie: vec![mov_dir.join("movie.tif")],
        calibration: profile_dir,
        out: locs.clone(),
        format: None,
        frames: None,
        threads: None,
        z_relative_to_focus: false,
        threshold_sigma: None,
        pair_max_px: 1.5,
        lateral: LateralArg::Weighted,
        max_width_ratio: 1.6,
        ghost_margin: 1.5,
        min_variance_e2: 1.0,
        method: super::localize::MethodArg::Gaussian,
        mle_window_px: ckm::localize::fit::spline_mle::MleOptions::default().window_px,
        mle_mask_pixels: ckm::localize::fit::spline_mle::MleOptions::default().mask_pixels,
        mle_min_llr: ckm::localize::fit::spline_mle::MleOptions::default().min_llr,
        mle_shape_gof_z: ckm::localize::fit::spline_mle::MleOptions::default().shape_gof_z,
        mle_scale_max_z: ckm::localize::fit::spline_mle::MleOptions::default().shape_max_z,
        detect_nsr: None,
        joint_detection: None,
        joint_threshold_sigma: None,
        residual_detection: None,
        residual_threshold_sigma: ckm::localize::RESIDUAL_THRESHOLD_SIGMA,
        residual_nsr: ckm::localize::RESIDUAL_NSR,
    })?;
    eprintln!("5/5 score and render");
    let sa = ScoreArgs {
        truth: mov_dir.join("truth.csv"),
        locs: locs.clone(),
        max_lateral_nm: 250.0,
        max_axial_nm: 500.0,
        remove_lateral_offset: true,
        converged_only: false,
        ideal_setup: None,
        json: false,
    };
    let report = super::score::report(&sa)?;
    let png = a.out.join("render.png");
    super::score::run_render(RenderArgs {
        locs,
        out: png.clone(),
        pixel_nm: 20.0,
        histogram: false,
    })?;
    let cr = CrlbArgs {
        setup: setup_arg,
        photons: 3000.0,
        background: 2.0,
        z_min_nm: -8000.0,
        z_max_nm: 8000.0,
        z_step_nm: 2000.0,
        config: ConfigArg::Biplane,
        astig_separation_nm: 5650.0,
        aperture_shift: 0.52,
        aperture_shift_angle_deg: 45.0,
        roi_px: None,
        nuisance: false,
        read_noise_e: None,
        adu_step_e: None,
        poisson_only: false,
        json: false,
    };
    let r = super::crlb::report(&cr)?;
    println!("Scores against the simulator's ground truth (SMLM Challenge 2016 metrics):");
    print!("{}", report.to_text());
    println!(
        "\nCramér–Rao bound for these conditions (3,000 photons, 2 e⁻/px background per channel):"
    );
    print!("{}", r.to_text());
    println!(
        "\nOutputs in {}: calibration/, profile/, movie/, localizations.csv (+ .json), render.png",
        a.out.display()
    );
    Ok(())
}
