//! Dense depth maps (thesis §2.6.1, §2.7.1) on simulated extended scenes with the demo calibration
//! profile (`calib/demo`, 2 × 128 × 128 px, 41 planes from −6 to +6 µm, calibrated by `ckm calibrate`).
mod common;

use std::sync::OnceLock;

use ckm::depthmap::output::channels_photons;
use ckm::depthmap::{
    depth_map, single_psf_recovery, DepthCalibration, DepthError, DepthParams, GuidedParams,
    IntensityMode, NsrMode,
};
use ckm::instrument::simulate::{render_scene, Scene, SceneSim};
use ckm::profile::Profile;
use ndarray::Array2;

fn profile() -> &'static Profile {
    static P: OnceLock<Profile> = OnceLock::new();
    P.get_or_init(common::demo_profile)
}

fn cal() -> &'static DepthCalibration {
    static C: OnceLock<DepthCalibration> = OnceLock::new();
    C.get_or_init(|| DepthCalibration::from_profile(profile()).expect("depth calibration"))
}

/// The tilted plane plus bump (−3.5 … +3.9 µm) with a featureless disk, rendered once.
fn scene() -> &'static Scene {
    static S: OnceLock<Scene> = OnceLock::new();
    S.get_or_init(|| render_scene(&profile().setup, &SceneSim::default(), None).expect("scene"))
}

fn channels(snr_db: f64, seed: u64) -> [Array2<f32>; 2] {
    let p = profile();
    let e = scene().expose(&p.setup, snr_db, seed).expect("expose");
    channels_photons(e.frame_adu.view(), &p.rects, &p.setup.camera).expect("channels")
}

/// Pixels at least `margin` px from the border whose whole `(2r+1)²` neighbourhood is fully textured.
fn textured_mask(margin: usize, r: usize) -> Array2<bool> {
    let t = &scene().texture;
    let (h, w) = t.dim();
    Array2::from_shape_fn((h, w), |(y, x)| {
        if y < margin || x < margin || y + margin >= h || x + margin >= w {
            return false;
        }
        let (y0, y1) = (y.saturating_sub(r), (y + r).min(h - 1));
        let (x0, x1) = (x.saturating_sub(r), (x + r).min(w - 1));
        (y0..=y1).all(|yy| (x0..=x1).all(|xx| t[[yy, xx]] >= 0.999))
    })
}

fn rms_error(est: &Array2<f32>, truth: &Array2<f32>, mask: &Array2<bool>) -> (f64, usize) {
    let (mut s, mut n) = (0.0, 0);
    for ((e, t), &m) in est.iter().zip(truth.iter()).zip(mask.iter()) {
        if m {
            s += (f64::from(*e) - f64::from(*t)).powi(2);
            n += 1;
        }
    }
    ((s / n.max(1) as f64).sqrt(), n)
}

/// PSNR (dB, peak = truth range on the mask) and mean SSIM (Gaussian window σ = 1.5 px, on the mask) of `est`
/// after the least-squares gain/offset fit `a·est + b ≈ truth` over the mask.
fn psnr_ssim(est: &Array2<f32>, truth: &Array2<f32>, mask: &Array2<bool>) -> (f64, f64) {
    let pts: Vec<(f64, f64)> = est
        .iter()
        .zip(truth.iter())
        .zip(mask.iter())
        .filter(|(_, &m)| m)
        .map(|((e, t), _)| (f64::from(*e), f64::from(*t)))
        .collect();
    let n = pts.len() as f64;
    let (me, mt) = pts
        .iter()
        .fold((0.0, 0.0), |a, p| (a.0 + p.0 / n, a.1 + p.1 / n));
    let (mut see, mut set) = (0.0, 0.0);
    for &(e, t) in &pts {
        see += (e - me) * (e - me);
        set += (e - me) * (t - mt);
    }
    let a = set / see;
    let b = mt - a * me;
    let fit = est.mapv(|v| (a * f64::from(v) + b) as f32);
    let (mut lo, mut hi, mut mse) = (f64::INFINITY, f64::NEG_INFINITY, 0.0);
    for ((f, t), &m) in fit.iter().zip(truth.iter()).zip(mask.iter()) {
        if m {
            let t = f64::from(*t);
            lo = lo.min(t);
            hi = hi.max(t);
            mse += (f64::from(*f) - t).powi(2) / n;
        }
    }
    let psnr = 10.0 * ((hi - lo).powi(2) / mse).log10();
    // SSIM with a 7×7 Gaussian window (σ = 1.5) at mask pixels whose window is inside the image.
    let (h, w) = truth.dim();
    let l = hi - lo;
    let (c1, c2) = ((0.01 * l).powi(2), (0.03 * l).powi(2));
    let g: Vec<f64> = (-3..=3)
        .map(|d: i32| (-(d * d) as f64 / 4.5).exp())
        .collect();
    let (mut s, mut cnt) = (0.0, 0.0);
    for y in 3..h - 3 {
        for x in 3..w - 3 {
            if !mask[[y, x]] {
                continue;
            }
            let (mut sw, mut mx, mut my) = (0.0, 0.0, 0.0);
            for (i, gy) in g.iter().enumerate() {
                for (j, gx) in g.iter().enumerate() {
                    let wgt = gy * gx;
                    let (yy, xx) = (y + i - 3, x + j - 3);
                    sw += wgt;
                    mx += wgt * f64::from(fit[[yy, xx]]);
                    my += wgt * f64::from(truth[[yy, xx]]);
                }
            }
            mx /= sw;
            my /= sw;
            let (mut vx, mut vy, mut cxy) = (0.0, 0.0, 0.0);
            for (i, gy) in g.iter().enumerate() {
                for (j, gx) in g.iter().enumerate() {
                    let wgt = gy * gx / sw;
                    let (yy, xx) = (y + i - 3, x + j - 3);
                    let (a, b) = (
                        f64::from(fit[[yy, xx]]) - mx,
                        f64::from(truth[[yy, xx]]) - my,
                    );
                    vx += wgt * a * a;
                    vy += wgt * b * b;
                    cxy += wgt * a * b;
                }
            }
            s += ((2.0 * mx * my + c1) * (2.0 * cxy + c2))
                / ((mx * mx + my * my + c1) * (vx + vy + c2));
            cnt += 1.0;
        }
    }
    (psnr, s / cnt)
}

fn params() -> DepthParams {
    DepthParams {
        read_noise_e: profile().setup.camera.read_noise_e,
        ..DepthParams::default()
    }
}

/// Featureless-patch pixels farther than 3σ of the aggregation from any texture.
fn flat_interior() -> Array2<bool> {
    let t = &scene().texture;
    let (h, w) = t.dim();
    let r = 15usize;
    Array2::from_shape_fn((h, w), |(y, x)| {
        let (y0, y1) = (y.saturating_sub(r), (y + r).min(h - 1));
        let (x0, x1) = (x.saturating_sub(r), (x + r).min(w - 1));
        (y0..=y1).all(|yy| {
            (x0..=x1).all(|xx| {
                t[[yy, xx]] <= 0.0 || (yy as f64 - y as f64).hypot(xx as f64 - x as f64) > r as f64
            })
        })
    })
}

/// Acceptance on the tilted plane + bump (−3.5 … +3.9 µm) with the default parameters (automatic
/// depth-dependent NSR, σ = 6 px, noise-adaptive smoothing): depth rms of the product's depth map over
/// confident textured pixels ≤ 150 nm at 60 dB and ≤ 300 nm at 30 dB (noise seed 3), the featureless patch
/// low-confidence and ≥ 90 % of the textured pixels confident, and the composed (two-channel Wiener fused)
/// intensity closer to the true scene (PSNR and SSIM after a gain/offset fit) than single-PSF recovery of
/// either channel and than picking the more in-focus channel (Eq. 2.84). Other seeds: see
/// `depth_error_over_noise_seeds`.
#[test]
fn depth_intensity_and_confidence_on_a_tilted_scene() {
    let truth = &scene().depth_nm;
    let m = textured_mask(16, 6);
    let flat = flat_interior();
    let nflat = flat.iter().filter(|&&b| b).count();
    assert!(nflat >= 20, "{nflat} featureless pixels");
    for &(snr, max_rms) in &[(60.0, 150.0), (30.0, 300.0)] {
        let [c1, c2] = channels(snr, 3);
        let r = depth_map(cal(), c1.view(), c2.view(), &params()).expect("depth map");
        let n_tex = m.iter().filter(|&&b| b).count();
        let confident = Array2::from_shape_fn(m.dim(), |ij| m[ij] && r.confidence[ij] >= 0.5);
        let (rms, n) = rms_error(&r.depth_nm, truth, &confident);
        let (rms_all, _) = rms_error(&r.depth_nm, truth, &m);
        let (rms_raw, _) = rms_error(&r.raw_depth_nm, truth, &confident);
        let mean_over = |mask: &Array2<bool>| {
            let (s, k) = r
                .confidence
                .iter()
                .zip(mask.iter())
                .filter(|(_, &b)| b)
                .fold((0.0, 0usize), |(s, k), (c, _)| (s + f64::from(*c), k + 1));
            s / k.max(1) as f64
        };
        let (conf_tex, conf_flat) = (mean_over(&m), mean_over(&flat));
        let (ps, ss) = psnr_ssim(&r.intensity, &scene().intensity, &m);
        let eq284 = DepthParams {
            intensity: IntensityMode::InFocusChannel,
            ..params()
        };
        let r84 = depth_map(cal(), c1.view(), c2.view(), &eq284).expect("depth map, Eq. 2.84");
        let (ps84, ss84) = psnr_ssim(&r84.intensity, &scene().intensity, &m);
        let single: Vec<(f64, f64)> = [1, 2]
            .iter()
            .map(|&ch| {
                let s = single_psf_recovery(cal(), c1.view(), c2.view(), ch, 1e-3).expect("single");
                psnr_ssim(&s, &scene().intensity, &m)
            })
            .collect();
        eprintln!(
            "{snr} dB: depth rms {rms:.0} nm over {n} of {n_tex} textured px with confidence ≥ 0.5 \
             ({rms_all:.0} nm over all; unsmoothed {rms_raw:.0} nm); confidence textured {conf_tex:.2}, featureless {conf_flat:.2} \
             ({nflat} px); composed PSNR {ps:.2} dB SSIM {ss:.3} (Eq. 2.84: {ps84:.2} dB / {ss84:.3}); \
             single-PSF ch1 {:.2} dB / {:.3}, ch2 {:.2} dB / {:.3}; NSR ch1 {:.1e} … {:.1e}",
            single[0].0,
            single[0].1,
            single[1].0,
            single[1].1,
            r.nsr[0].iter().copied().fold(f64::INFINITY, f64::min),
            r.nsr[0].iter().copied().fold(0.0, f64::max),
        );
        assert!(
            rms <= max_rms,
            "{snr} dB: depth rms {rms:.0} nm > {max_rms}"
        );
        assert!(
            n as f64 >= 0.9 * n_tex as f64,
            "{snr} dB: only {n} of {n_tex} textured pixels confident"
        );
        assert!(
            conf_tex > 0.8,
            "{snr} dB: textured confidence {conf_tex:.2}"
        );
        assert!(
            conf_flat < 0.5,
            "{snr} dB: featureless confidence {conf_flat:.2}"
        );
        assert!(
            ps > ps84 && ss > ss84,
            "{snr} dB: fused {ps:.2} dB / {ss:.3} not better than Eq. 2.84 {ps84:.2} dB / {ss84:.3}"
        );
        for (ch, &(sp, sss)) in single.iter().enumerate() {
            assert!(
                ps > sp && ss > sss,
                "{snr} dB: composed {ps:.2} dB / {ss:.3} not better than single-PSF ch{} {sp:.2} dB / {sss:.3}",
                ch + 1
            );
        }
    }
}

/// Depth rms (confident textured pixels) over noise seeds 3 … 7 with the defaults and with the prior-aligned
/// second pass switched off. The targets (≤ 150 nm at 60 dB, ≤ 300 nm at 30 dB) must hold on every seed, and
/// the second pass must lower the error clearly on every seed.
#[test]
fn depth_error_over_noise_seeds() {
    let truth = &scene().depth_nm;
    let m = textured_mask(16, 6);
    let n_tex = m.iter().filter(|&&b| b).count();
    let first_pass = DepthParams {
        aligned_sigma_px: 0.0,
        ..params()
    };
    for &snr in &[60.0, 30.0] {
        for seed in 3..=7u64 {
            let [c1, c2] = channels(snr, seed);
            let r = depth_map(cal(), c1.view(), c2.view(), &params()).expect("depth map");
            let confident = Array2::from_shape_fn(m.dim(), |ij| m[ij] && r.confidence[ij] >= 0.5);
            let (rms, n) = rms_error(&r.depth_nm, truth, &confident);
            let (raw, _) = rms_error(&r.raw_depth_nm, truth, &confident);
            let r1 = depth_map(cal(), c1.view(), c2.view(), &first_pass).expect("depth map");
            let (rms1, _) = rms_error(&r1.depth_nm, truth, &confident);
            eprintln!(
                "{snr} dB seed {seed}: depth rms {rms:.0} nm (unsmoothed {raw:.0} nm; first pass only \
                 {rms1:.0} nm) over {n} of {n_tex} px"
            );
            assert!(
                n as f64 >= 0.9 * n_tex as f64,
                "{snr} dB seed {seed}: only {n} of {n_tex} textured pixels confident"
            );
            let target = if snr >= 60.0 { 150.0 } else { 300.0 };
            assert!(
                rms <= target,
                "{snr} dB seed {seed}: depth rms {rms:.0} nm > {target} nm"
            );
            assert!(
                rms <= rms1 - 20.0,
                "{snr} dB seed {seed}: second pass {rms:.0} nm vs first pass {rms1:.0} nm"
            );
        }
    }
}

#[test]
fn bad_inputs_give_clear_errors() {
    let [c1, c2] = channels(40.0, 1);
    let small = Array2::<f32>::zeros((100, 128));
    let e = depth_map(cal(), small.view(), c2.view(), &params()).unwrap_err();
    assert!(
        matches!(
            e,
            DepthError::FrameSize {
                channel: 1,
                got_rows: 100,
                ..
            }
        ),
        "{e}"
    );
    assert!(e.to_string().contains("100×128"), "{e}");
    let p = DepthParams {
        z_min_nm: Some(-9000.0),
        z_max_nm: Some(0.0),
        ..params()
    };
    let e = depth_map(cal(), c1.view(), c2.view(), &p).unwrap_err();
    assert!(
        matches!(e, DepthError::RangeOutsideCalibration { .. }),
        "{e}"
    );
    assert!(e.to_string().contains("-9000"), "{e}");
    let p = DepthParams {
        sigma_px: 0.0,
        ..params()
    };
    assert!(matches!(
        depth_map(cal(), c1.view(), c2.view(), &p),
        Err(DepthError::Parameter {
            name: "sigma_px",
            ..
        })
    ));
    let p = DepthParams {
        nsr: NsrMode::Constant(-1.0),
        ..params()
    };
    assert!(depth_map(cal(), c1.view(), c2.view(), &p).is_err());
    let p = DepthParams {
        fit_half_width_nm: f64::NAN,
        ..params()
    };
    assert!(matches!(
        depth_map(cal(), c1.view(), c2.view(), &p),
        Err(DepthError::Parameter {
            name: "fit_half_width_nm",
            ..
        })
    ));
    let mut nan = c1.clone();
    nan[[5, 7]] = f32::NAN;
    let e = depth_map(cal(), nan.view(), c2.view(), &params()).unwrap_err();
    assert!(
        matches!(
            e,
            DepthError::NonFinite {
                channel: 1,
                row: 5,
                col: 7
            }
        ),
        "{e}"
    );
    let g = DepthParams {
        guided: Some(GuidedParams {
            radius_px: 0,
            eps: 0.01,
        }),
        ..params()
    };
    assert!(depth_map(cal(), c1.view(), c2.view(), &g).is_err());
}
