//! `ckm design`: the Cramér–Rao bound over a grid of cubic-mask strengths × biplane plane separations
//! ([`ckm::instrument::design`]), printed as a short table, as JSON, and as a figure.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Args, ValueEnum};

use ckm::instrument::design::{
    current_setup, design_figure, sweep, Aperture, DesignParams, DesignReport,
};
use ckm::instrument::simulate::pupil_from_setup;
use ckm::io::plot::save_image_png;

use super::crlb::noise_for;
use super::{finite, SetupArg};

/// Most values a list or range option expands to.
const MAX_VALUES: usize = 10_000;

/// A list `A,B,C` or an inclusive range `start:stop:step` of finite numbers.
#[derive(Debug, Clone, PartialEq)]
pub struct Values(pub Vec<f64>);

/// Parse [`Values`]: comma-separated numbers, or `start:stop:step` (step > 0, stop included when on the grid).
pub fn parse_values(s: &str) -> Result<Values, String> {
    let s = s.trim();
    if s.contains(':') {
        let parts: Vec<&str> = s.split(':').collect();
        let [a, b, c] = parts[..] else {
            return Err(format!("expected start:stop:step, got {s:?}"));
        };
        let (start, stop, step) = (finite(a)?, finite(b)?, finite(c)?);
        if step <= 0.0 || stop < start {
            return Err(format!("need step > 0 and stop ≥ start in {s:?}"));
        }
        let n = ((stop - start) / step + 1e-9).floor() + 1.0;
        if n > MAX_VALUES as f64 {
            return Err(format!("{s:?} has more than {MAX_VALUES} values"));
        }
        return Ok(Values(
            (0..n as usize).map(|i| start + i as f64 * step).collect(),
        ));
    }
    let v = s
        .split(',')
        .map(finite)
        .collect::<Result<Vec<f64>, String>>()?;
    if v.len() > MAX_VALUES {
        return Err(format!("more than {MAX_VALUES} values"));
    }
    Ok(Values(v))
}

/// Aperture of the designs.
#[derive(ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum ApertureArg {
    /// Aperture centred on the mask.
    Clear,
    /// Aperture decentred along the mask diagonal (thesis §2.1; see --aperture-shift).
    Shifted,
}

/// Options of `ckm design`.
#[derive(Args, Debug, Clone)]
pub struct DesignArgs {
    #[command(flatten)]
    pub setup: SetupArg,
    /// Cubic mask strengths α (waves at the pupil edge, ≥ 0): a list `A1,A2,…` or a range `start:stop:step`.
    #[arg(long, default_value = "1:10:1", value_parser = parse_values, allow_hyphen_values = true)]
    pub alpha_waves: Values,
    /// Distances δ between the two channel focal planes (nm, ≥ 0; planes at −δ/2 and +δ/2 about the nominal
    /// focus): a list or `start:stop:step`. δ/2 on the depth grid lets the designs share PSF work.
    #[arg(long, default_value = "0:19000:1000", value_parser = parse_values, allow_hyphen_values = true)]
    pub separation_nm: Values,
    /// First depth (nm, from the nominal focus).
    #[arg(long, default_value_t = -10000.0, value_parser = finite, allow_negative_numbers = true)]
    pub z_min_nm: f64,
    /// Last depth (nm).
    #[arg(long, default_value_t = 10000.0, value_parser = finite, allow_negative_numbers = true)]
    pub z_max_nm: f64,
    /// Depth step (nm).
    #[arg(long, default_value_t = 500.0, value_parser = finite)]
    pub z_step_nm: f64,
    /// Signal photons per emitter, total over both channels (split 50/50) (e⁻).
    #[arg(long, default_value_t = 4000.0, value_parser = finite)]
    pub photons: f64,
    /// Background photons per pixel, per channel (e⁻).
    #[arg(long, default_value_t = 5.0, value_parser = finite)]
    pub background: f64,
    /// Aperture of every design.
    #[arg(long, value_enum, default_value_t = ApertureArg::Clear)]
    pub aperture: ApertureArg,
    /// Aperture decentre (pupil radii), for --aperture shifted.
    #[arg(long, default_value_t = 0.52, value_parser = finite)]
    pub aperture_shift: f64,
    /// Direction of the decentre in the mask's axes (degrees; 45 = the diagonal that compensates defocus).
    #[arg(long, default_value_t = 45.0, value_parser = finite, allow_negative_numbers = true)]
    pub aperture_shift_angle_deg: f64,
    /// Largest σz (nm) of a depth in the usable range.
    #[arg(long, default_value_t = 150.0, value_parser = finite)]
    pub sigma_z_limit_nm: f64,
    /// Square window (px, ≤ 1024) on the image's main lobe, as `ckm crlb --roi-px`. Default: the infinite plane.
    #[arg(long)]
    pub roi_px: Option<usize>,
    /// Camera read noise (e⁻ rms) in the bound. Default: the setup's `camera.read_noise_e`.
    #[arg(long, value_parser = finite)]
    pub read_noise_e: Option<f64>,
    /// Size of one ADU step (e⁻); 0 leaves the rounding out. Default: the setup's `camera.sensitivity_e_per_adu`.
    #[arg(long, value_parser = finite)]
    pub adu_step_e: Option<f64>,
    /// Shot noise only (the Poisson bound of thesis §2.5 and Table 2.1).
    #[arg(long, conflicts_with_all = ["read_noise_e", "adu_step_e"])]
    pub poisson_only: bool,
    /// Print `{"conditions", "grid", "optimum"}` as JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Write the figure (PNG): heat maps of mean σz and σxy over (δ, α) and σz(z) of the optimum and the setup.
    #[arg(long, value_name = "PNG")]
    pub out: Option<PathBuf>,
}

/// Run the sweep for parsed options, with the current setup's bound under the same conditions.
pub fn report(a: &DesignArgs) -> Result<(DesignReport, ckm::instrument::crlb::CrlbReport)> {
    let setup = a.setup.load()?;
    let base = pupil_from_setup(&setup);
    let aperture = match a.aperture {
        ApertureArg::Clear => Aperture::Clear,
        ApertureArg::Shifted => Aperture::Shifted {
            shift: a.aperture_shift,
            angle_rad: a.aperture_shift_angle_deg.to_radians(),
        },
    };
    let params = DesignParams {
        alphas_waves: a.alpha_waves.0.clone(),
        separations_nm: a.separation_nm.0.clone(),
        aperture,
        pixel_nm: setup.pixel_size_nm,
        photons: a.photons,
        background: a.background,
        z_min_nm: a.z_min_nm,
        z_max_nm: a.z_max_nm,
        z_step_nm: a.z_step_nm,
        roi_px: a.roi_px,
        noise: noise_for(&setup, a.poisson_only, a.read_noise_e, a.adu_step_e),
        sigma_z_limit_nm: a.sigma_z_limit_nm,
    };
    let r = sweep(&base, &params)?;
    let offsets = [
        setup.channels[0].focus_offset_nm,
        setup.channels[1].focus_offset_nm,
    ];
    let current = current_setup(&base, offsets, &params)?;
    Ok((r, current))
}

/// Run `ckm design`.
pub fn run(a: DesignArgs) -> Result<()> {
    let (r, current) = report(&a)?;
    if a.json {
        println!("{}", serde_json::to_string(&r.summary())?);
    } else {
        let setup = a.setup.load()?;
        let name = format!(
            "α {} waves, planes at {} / {} nm",
            setup.optics.cubic_alpha_waves,
            setup.channels[0].focus_offset_nm,
            setup.channels[1].focus_offset_nm
        );
        print!("{}", r.to_text(Some((&name, &current.mean))));
    }
    if let Some(out) = &a.out {
        let img = design_figure(&r, Some(&current));
        save_image_png(&img, out).with_context(|| format!("writing {}", out.display()))?;
        if !a.json {
            println!("Figure: {}", out.display());
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lists_and_ranges_parse() {
        assert_eq!(parse_values("3").unwrap().0, vec![3.0]);
        assert_eq!(parse_values("2, 3.5,5").unwrap().0, vec![2.0, 3.5, 5.0]);
        assert_eq!(
            parse_values("0:2000:500").unwrap().0,
            vec![0.0, 500.0, 1000.0, 1500.0, 2000.0]
        );
        assert_eq!(parse_values("-1:1:0.75").unwrap().0, vec![-1.0, -0.25, 0.5]);
        for bad in [
            "", "1,,2", "1:2", "0:1:0", "2:1:1", "a:1:1", "1:2:3:4", "nan", "0:1e9:1",
        ] {
            assert!(parse_values(bad).is_err(), "{bad:?}");
        }
    }
}
