//! Simulator acceptance: frames agree with the truth and the camera model; biplane disparity is linear in z.
mod common;

use ckm::instrument::psf::{predicted_cubic_shift_nm, Deriv, PsfModel};
use ckm::instrument::setup::Setup;
use ckm::instrument::simulate::{
    pupil_from_setup, simulate_calibration, simulate_movie, CalibrationSim, ChannelTransform,
    MovieSim,
};
use ckm::util::geometry::Rect;
use common::shot_noise_setup;

#[test]
fn frame_photons_match_truth_and_psf_energy() {
    // One bright bead per frame, several depths; the background-subtracted sum over each channel equals the
    // bead's photons × 1/2 × the fraction of its PSF inside the channel (from the model), within shot noise.
    let setup = shot_noise_setup();
    let p = CalibrationSim {
        channel_px: (96, 96),
        beads: 1,
        z_start_nm: -6000.0,
        z_step_nm: 3000.0,
        z_count: 5,
        photons: 200_000.0,
        background: 4.0,
        margin_px: 30.0,
        seed: 7,
        ..CalibrationSim::default()
    };
    let sim = simulate_calibration(&setup, &p, None, &|_| {}).expect("simulate");
    let cam = (setup.camera.offset_adu, setup.camera.sensitivity_e_per_adu);
    let pix = setup.pixel_size_nm;
    let base = pupil_from_setup(&setup);
    let m1 = PsfModel::new(&base, pix, -12000.0, 6000.0, 0).unwrap();
    let mut s = m1.scratch();
    for (k, frame) in sim.frames.iter().enumerate() {
        let e = sim.truth[k][0];
        let r = sim.rects[0];
        let mut sum = 0.0;
        for row in 0..r.height {
            for col in 0..r.width {
                sum += (frame[(r.y + row, r.x + col)] as f64 - cam.0) * cam.1 - p.background;
            }
        }
        let spec = m1.spectrum(e.z_nm - setup.channels[0].focus_offset_nm, false, &mut s);
        let local = Rect {
            x: 0,
            y: 0,
            width: r.width,
            height: r.height,
        };
        let mut buf = vec![0.0; r.width * r.height];
        let frac = m1
            .render_roi(
                &spec,
                e.x_nm,
                e.y_nm,
                &local,
                Deriv::Value,
                &mut s,
                &mut buf,
            )
            .unwrap();
        let expect = 0.5 * e.photons * frac;
        // Shot noise of the sum plus rounding of the ADU (0.5 e⁻ per pixel, uniform).
        let sd = (expect + p.background * (r.width * r.height) as f64).sqrt()
            + 0.3 * (r.width * r.height) as f64;
        assert!(
            (sum - expect).abs() < 5.0 * sd,
            "frame {k}: sum {sum:.0} expected {expect:.0} ± {sd:.0}"
        );
        assert!(frac > 0.5 && frac < 1.0, "window fraction {frac}");
    }
}

#[test]
fn background_frames_match_camera_statistics() {
    let setup = Setup::demo();
    let p = MovieSim {
        channel_px: (64, 64),
        frames: 20,
        density_per_um2: 0.0,
        background: 20.0,
        seed: 3,
        ..MovieSim::default()
    };
    let sim = simulate_movie(&setup, &p, None, &|_| {}).expect("simulate");
    let c = &setup.camera;
    let vals: Vec<f64> = sim
        .frames
        .iter()
        .flat_map(|f| f.iter().map(|&v| v as f64))
        .collect();
    let n = vals.len() as f64;
    let mean = vals.iter().sum::<f64>() / n;
    let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    // Detected background 20 e⁻: ADU mean = offset + 20/sens; variance = (20 + σr²)/sens² + 1/12.
    let m_exp = c.offset_adu + 20.0 / c.sensitivity_e_per_adu;
    let v_exp = (20.0 + c.read_noise_e.powi(2)) / c.sensitivity_e_per_adu.powi(2) + 1.0 / 12.0;
    assert!(
        (mean - m_exp).abs() < 4.0 * (v_exp / n).sqrt(),
        "mean {mean} vs {m_exp}"
    );
    assert!(
        (var / v_exp - 1.0).abs() < 4.0 * (2.0 / n).sqrt(),
        "var {var} vs {v_exp}"
    );
}

/// Disparity (nm, along the mask diagonal) between the channels for an emitter at depth z, from the PSF model.
fn disparity_curve(offsets: [f64; 2], zs: &[f64]) -> Vec<f64> {
    let setup = Setup::demo();
    let base = pupil_from_setup(&setup);
    let models: Vec<PsfModel> = offsets
        .iter()
        .map(|o| PsfModel::new(&base, setup.pixel_size_nm, -12000.0 - o, 12000.0 - o, 0).unwrap())
        .collect();
    let u = std::f64::consts::FRAC_1_SQRT_2;
    zs.iter()
        .map(|&z| {
            let s: Vec<(f64, f64)> = models
                .iter()
                .zip(offsets)
                .map(|(m, o)| {
                    let g = predicted_cubic_shift_nm(&base, z - o);
                    m.correlation_shift_nm(z - o, 0.0, (0.9 * g.0, 0.9 * g.1))
                })
                .collect();
            u * (s[1].0 - s[0].0) + u * (s[1].1 - s[0].1)
        })
        .collect()
}

#[test]
fn biplane_disparity_is_linear_in_z_and_flips_with_offsets() {
    let zs: Vec<f64> = (-4..=4).map(|i| i as f64 * 2000.0).collect();
    let d = disparity_curve([-3850.0, 3850.0], &zs);
    // Straight-line fit.
    let n = zs.len() as f64;
    let (mz, md) = (zs.iter().sum::<f64>() / n, d.iter().sum::<f64>() / n);
    let sxx: f64 = zs.iter().map(|z| (z - mz).powi(2)).sum();
    let sxy: f64 = zs.iter().zip(&d).map(|(z, v)| (z - mz) * (v - md)).sum();
    let slope = sxy / sxx;
    let resid: f64 = zs
        .iter()
        .zip(&d)
        .map(|(z, v)| (v - md - slope * (z - mz)).powi(2))
        .sum::<f64>()
        / n;
    let span = slope.abs() * 16000.0;
    // Eq. 2.70: linear; the residual of the line is a small fraction of the disparity span.
    assert!(
        resid.sqrt() < 0.02 * span,
        "rms {:.1} nm vs span {span:.0} nm, d = {d:?}",
        resid.sqrt()
    );
    // Quadratic law ⇒ slope = 4·δ·c²·λ/(3αNA)·√2 along the diagonal (c the effective defocus coefficient).
    let c = ckm::instrument::psf::effective_defocus_coefficient(0.5, 1.0, 532.0);
    let pred = 4.0 * 3850.0 * c * c * 532.0 / (3.0 * 3.0 * 0.5) * std::f64::consts::SQRT_2;
    assert!(
        (slope.abs() / pred - 1.0).abs() < 0.1,
        "slope {slope} vs predicted {pred}"
    );
    let flipped = disparity_curve([3850.0, -3850.0], &zs);
    for (a, b) in d.iter().zip(&flipped) {
        assert!(
            (a + b).abs() < 0.02 * span,
            "swapping the offsets negates the disparity: {a} vs {b}"
        );
    }
}

#[test]
fn channel_transform_is_not_affine() {
    // The default distortion cannot be absorbed by an affine fit: residual of a least-squares affine on a grid.
    let p = 162.5;
    let t = ChannelTransform::simulator_default(128.0 * p, 128.0 * p, p);
    let mut src = Vec::new();
    let mut dst = Vec::new();
    for i in 0..9 {
        for j in 0..9 {
            let (x, y) = (i as f64 * 16.0 * p, j as f64 * 16.0 * p);
            src.push((x, y));
            dst.push(t.apply(x, y));
        }
    }
    let a = ckm::util::geometry::Affine2::fit(&src, &dst).unwrap();
    let rms = (src
        .iter()
        .zip(&dst)
        .map(|(s, d)| {
            let m = a.apply(s.0, s.1);
            (m.0 - d.0).powi(2) + (m.1 - d.1).powi(2)
        })
        .sum::<f64>()
        / src.len() as f64)
        .sqrt();
    assert!(rms > 0.05 * p && rms < 0.5 * p, "affine residual {rms} nm");
}
