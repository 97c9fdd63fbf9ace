//! `ckm crlb`.

use anyhow::Result;
use clap::{Args, ValueEnum};
use serde_json::json;

use ckm::instrument::crlb::{
    channels_for, compute, CrlbConfig, CrlbParams, CrlbReport, PixelNoise,
};
use ckm::instrument::setup::Setup;
use ckm::instrument::simulate::pupil_from_setup;

use super::{finite, SetupArg};

/// Optical configuration to bound.
#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum ConfigArg {
    /// The setup's two cubic-mask channels (photons split equally).
    Biplane,
    /// One cubic-mask channel focused at z = 0.
    Single,
    /// Clear aperture (α = 0), focused at z = 0.
    Clear,
    /// Clear aperture plus astigmatism (see --astig-separation-nm).
    Astigmatic,
    /// Biplane with a decentred aperture (see --aperture-shift).
    BiplaneShiftedAperture,
}

/// Options of `ckm crlb`.
#[derive(Args, Debug, Clone)]
pub struct CrlbArgs {
    #[command(flatten)]
    pub setup: SetupArg,
    /// Signal photons per emitter, total over channels (e⁻).
    #[arg(long, default_value_t = 4000.0, value_parser = finite)]
    pub photons: f64,
    /// Background photons per pixel, per channel (e⁻).
    #[arg(long, default_value_t = 5.0, value_parser = finite)]
    pub background: f64,
    /// First depth (nm).
    #[arg(long, default_value_t = -20000.0, value_parser = finite, allow_negative_numbers = true)]
    pub z_min_nm: f64,
    /// Last depth (nm).
    #[arg(long, default_value_t = 20000.0, value_parser = finite, allow_negative_numbers = true)]
    pub z_max_nm: f64,
    /// Depth step (nm).
    #[arg(long, default_value_t = 500.0, value_parser = finite)]
    pub z_step_nm: f64,
    /// Configuration.
    #[arg(long, value_enum, default_value_t = ConfigArg::Biplane)]
    pub config: ConfigArg,
    /// Distance between the astigmatic line foci (nm), for --config astigmatic.
    #[arg(long, default_value_t = 5650.0, value_parser = finite)]
    pub astig_separation_nm: f64,
    /// Aperture decentre (pupil radii) along the mask diagonal, for --config biplane-shifted-aperture.
    #[arg(long, default_value_t = 0.52, value_parser = finite)]
    pub aperture_shift: f64,
    /// Direction of the decentre in the mask's axes (degrees; 45 = the diagonal that compensates defocus).
    #[arg(long, default_value_t = 45.0, value_parser = finite, allow_negative_numbers = true)]
    pub aperture_shift_angle_deg: f64,
    /// Square window (px, ≤ 1024) centred on the brightest pixel (main lobe) of the image at each depth, where
    /// `ckm localize --method spline-mle --mle-window-px` centres its fit windows: the bound of that window.
    /// Default: the PSF model's domain, which contains the PSF over the whole range (the infinite plane).
    #[arg(long)]
    pub roi_px: Option<usize>,
    /// Treat photons and per-channel backgrounds as unknown nuisance parameters.
    #[arg(long)]
    pub nuisance: bool,
    /// Camera read noise (e⁻ rms) in the bound. Default: the setup's `camera.read_noise_e`.
    #[arg(long, value_parser = finite)]
    pub read_noise_e: Option<f64>,
    /// Size of one ADU step (e⁻); rounding to whole ADU adds step²/12 e⁻² per pixel; 0 leaves it out.
    /// Default: the setup's `camera.sensitivity_e_per_adu`.
    #[arg(long, value_parser = finite)]
    pub adu_step_e: Option<f64>,
    /// Shot noise only: leave out the camera's read noise, ADU rounding and EM excess noise (the Poisson
    /// bound of thesis §2.5 and Table 2.1).
    #[arg(long, conflicts_with_all = ["read_noise_e", "adu_step_e"])]
    pub poisson_only: bool,
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// Compute the bound for parsed options.
pub fn report(a: &CrlbArgs) -> Result<CrlbReport> {
    let setup = a.setup.load()?;
    let base = pupil_from_setup(&setup);
    let config = match a.config {
        ConfigArg::Biplane => CrlbConfig::Biplane,
        ConfigArg::Single => CrlbConfig::Single,
        ConfigArg::Clear => CrlbConfig::Clear,
        ConfigArg::Astigmatic => CrlbConfig::Astigmatic {
            separation_nm: a.astig_separation_nm,
        },
        ConfigArg::BiplaneShiftedAperture => CrlbConfig::BiplaneShiftedAperture {
            shift: a.aperture_shift,
            angle_rad: a.aperture_shift_angle_deg.to_radians(),
        },
    };
    let offsets = [
        setup.channels[0].focus_offset_nm,
        setup.channels[1].focus_offset_nm,
    ];
    let channels = channels_for(config, &base, offsets);
    let noise = noise_for(&setup, a.poisson_only, a.read_noise_e, a.adu_step_e);
    let params = CrlbParams {
        pixel_nm: setup.pixel_size_nm,
        photons: a.photons,
        background: a.background,
        z_min_nm: a.z_min_nm,
        z_max_nm: a.z_max_nm,
        z_step_nm: a.z_step_nm,
        roi_px: a.roi_px,
        nuisance: a.nuisance,
        noise,
    };
    Ok(compute(config.name(), &channels, &params)?)
}

/// Pixel noise of the bound: shot noise only with `poisson_only`, else the setup camera's with the read noise
/// (e⁻) and ADU step (e⁻) overridden where given. Notes on stderr that an sCMOS variance map is not used.
pub fn noise_for(
    setup: &Setup,
    poisson_only: bool,
    read_noise_e: Option<f64>,
    adu_step_e: Option<f64>,
) -> PixelNoise {
    if poisson_only {
        return PixelNoise::POISSON;
    }
    if setup.camera.variance_map.is_some() && read_noise_e.is_none() {
        eprintln!(
            "note: the bound uses the uniform camera.read_noise_e ({} e⁻), not the sCMOS variance map \
             (pass --read-noise-e for another value)",
            setup.camera.read_noise_e
        );
    }
    let mut n = PixelNoise::from_camera(&setup.camera);
    if let Some(r) = read_noise_e {
        n.read_noise_e = r;
    }
    if let Some(q) = adu_step_e {
        n.adu_step_e = q;
    }
    n
}

/// JSON form of a report (as documented in `ckm crlb --help`).
pub fn to_json(r: &CrlbReport) -> serde_json::Value {
    json!({
        "config": r.config,
        "z_nm": r.z_nm,
        "sigma_x_nm": r.sigma_x_nm,
        "sigma_y_nm": r.sigma_y_nm,
        "sigma_z_nm": r.sigma_z_nm,
        "mean": r.mean,
        "roi_px": r.roi_px,
        "noise": {
            "read_noise_e": r.noise.read_noise_e,
            "adu_step_e": r.noise.adu_step_e,
            "em_excess_factor": r.noise.excess_factor,
            "added_variance_e2": r.noise.added_variance_e2(),
        },
    })
}

/// Run `ckm crlb`.
pub fn run(a: CrlbArgs) -> Result<()> {
    let r = report(&a)?;
    if a.json {
        println!("{}", serde_json::to_string(&to_json(&r))?);
    } else {
        print!("{}", r.to_text());
    }
    Ok(())
}
