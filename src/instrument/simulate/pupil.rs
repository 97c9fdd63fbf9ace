//! PSF models from a setup file: the pupil of the setup's optics, and model PSF stacks of both channels.

use ndarray::Array2;
use rayon::prelude::*;

use crate::instrument::psf::{Deriv, PsfError, PsfModel, PupilParams};
use crate::instrument::setup::Setup;
use crate::instrument::simulate::ChannelTransform;
use crate::util::geometry::Rect;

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

/// The model PSF of both channels at each depth `z_nm` (nm, calibration z) in a `window_px × window_px` window
/// (rows = y, cols = x, fraction of the emitter's photons per pixel) with the emitter at the window centre:
/// channel 1 with the setup's pupil, channel 2 as the simulator renders it through `transform` (mask rotated
/// by its rotation, pixels covering `p/scale` of object space).
///
/// # Errors
/// PSF planning or rendering errors.
pub fn model_psf_stacks(
    setup: &Setup,
    transform: &ChannelTransform,
    z_nm: &[f64],
    window_px: usize,
) -> Result<[Vec<Array2<f32>>; 2], PsfError> {
    let (zlo, zhi) = z_nm
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &z| {
            (a.min(z), b.max(z))
        });
    let pix = setup.pixel_size_nm;
    let base = pupil_from_setup(setup);
    let off = [
        setup.channels[0].focus_offset_nm,
        setup.channels[1].focus_offset_nm,
    ];
    let scale = transform.affine.mean_scale();
    let mut p2 = base;
    p2.cubic_angle_rad += transform.affine.rotation_rad();
    let models = [
        PsfModel::new(&base, pix, zlo - off[0], zhi - off[0], 0)?,
        PsfModel::new(&p2, pix / scale, zlo - off[1], zhi - off[1], 0)?,
    ];
    let roi = Rect {
        x: 0,
        y: 0,
        width: window_px,
        height: window_px,
    };
    let half = window_px as f64 / 2.0;
    let mut psf: [Vec<Array2<f32>>; 2] = [Vec::new(), Vec::new()];
    for c in 0..2 {
        let m = &models[c];
        let stack: Vec<Array2<f32>> = z_nm
            .par_iter()
            .map_init(
                || (m.scratch(), vec![0.0f64; window_px * window_px]),
                |(s, buf), &z| {
                    let spec = m.spectrum(z - off[c], false, s);
                    let p = m.pixel_nm();
                    m.render_roi(&spec, half * p, half * p, &roi, Deriv::Value, s, buf)?;
                    Ok(Array2::from_shape_fn((window_px, window_px), |(r, cc)| {
                        buf[r * window_px + cc] as f32
                    }))
                },
            )
            .collect::<Result<_, PsfError>>()?;
        psf[c] = stack;
    }
    Ok(psf)
}
