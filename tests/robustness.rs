//! Issue 7, "robust to model error": calibrate on a stack simulated with the nominal optics, then localise bead
//! data simulated with slightly different optics — the cubic mask's α 3 % too strong, or 50 nm of primary
//! spherical aberration (`optics.spherical_aberration_nm`) that the calibration never saw — and measure against
//! the simulator's truth how precision, bias and the goodness-of-fit flag of the joint spline MLE (and, for
//! comparison, the Gaussian pipeline) respond. Numbers: BENCHMARKS.md, spline-MLE section, "Model error".
//!
//! Also checks that the new setup key reaches the simulator's PSF at all, against an independent closed form of
//! the on-axis intensity (so a key that is ignored, has its sign flipped or is read in the wrong units fails).

use std::f64::consts::PI;

use ckm::calibrate::{calibrate, CalibrateParams, ZAxis};
use ckm::geometry::Rect;
use ckm::localize::{LocalizeMethod, LocalizeParams, Localizer};
use ckm::psf::Deriv;
use ckm::setup::Setup;
use ckm::simulate::{
    simulate_calibration, BiplaneRenderer, CalibrationSim, ChannelTransform, Simulated,
};
use rustfft::num_complex::Complex64;

/// The instrument of the experiment: the thesis setup with shot noise only (QE 1, no read noise).
fn nominal() -> Setup {
    let mut s = Setup::demo();
    s.camera.quantum_efficiency = 1.0;
    s.camera.read_noise_e = 0.0;
    s
}

fn frames(s: &Simulated) -> Vec<ndarray::Array2<f32>> {
    s.frames.iter().map(|f| f.mapv(|v| v as f32)).collect()
}

/// `J₀(x)` by the trapezoid rule on its integral `(1/π)∫₀^π cos(x·sin t) dt` (spectrally accurate: the
/// integrand is smooth and π-periodic; 96 nodes are exact to rounding for the `x ≤ 25` used here).
fn bessel_j0(x: f64) -> f64 {
    let m = 96;
    (0..m)
        .map(|i| (x * (PI * i as f64 / m as f64).sin()).cos())
        .sum::<f64>()
        / m as f64
}

/// Intensity at distance `r_nm` from the emitter of a clear circular pupil with primary spherical aberration, per
/// nm² of image plane, for a PSF normalised to unit energy (Hankel transform of the pupil):
/// `I(r) = π·k²·|∫₀¹ exp(iφ(ρ))·J₀(2π·k·ρ·r)·2ρ dρ|²`, `k = NA/λ`, `φ(ρ) = 2π·[W(ρ)/λ + d·Kz(ρ)]` with
/// `W = S·(6ρ⁴ − 6ρ² + 1)` (the setup's definition of the key) and the exact defocus `Kz = √((n/λ)² − (kρ)²)` —
/// a 1-D radial quadrature, independent of the pupil grid and FFTs of `ckm::psf`.
fn radial_closed_form(s_nm: f64, defocus_nm: f64, r_nm: &[f64]) -> Vec<f64> {
    let (na, n, lambda) = (0.5, 1.0, 532.0);
    let k = na / lambda;
    let kn = n / lambda;
    let m = 3000;
    let pupil: Vec<(f64, Complex64)> = (0..m)
        .map(|i| {
            let rho = (i as f64 + 0.5) / m as f64;
            let r2 = rho * rho;
            let w = s_nm * (6.0 * r2 * r2 - 6.0 * r2 + 1.0);
            let kz = (kn * kn - k * k * r2).sqrt();
            let phi = 2.0 * PI * (w / lambda + defocus_nm * kz);
            (rho, Complex64::from_polar(2.0 * rho / m as f64, phi))
        })
        .collect();
    r_nm.iter()
        .map(|&r| {
            let a: Complex64 = pupil
                .iter()
                .map(|&(rho, e)| e * bessel_j0(2.0 * PI * k * rho * r))
                .sum();
            PI * k * k * a.norm_sqr()
        })
        .collect()
}

/// Pixel size of the closed-form comparison (nm): small enough that a pixel's mean is its centre value to
/// < 0.1 % of the peak.
const FINE_PX: f64 = 20.0;
/// Radial samples of the comparison: the row of pixel centres from the emitter's pixel outwards (101 px, 2 µm).
const RADIAL_PX: usize = 101;

/// The simulator's channel-1 PSF along the row of pixels through an emitter on a pixel centre, per nm², for a
/// clear-aperture setup (NA 0.5 in air, 532 nm, 20 nm pixels) whose `optics.spherical_aberration_nm` is `s_nm`.
fn simulator_radial(s_nm: f64, defocus_nm: f64) -> Vec<f64> {
    let mut setup = nominal();
    setup.pixel_size_nm = FINE_PX;
    setup.optics.cubic_alpha_waves = 0.0;
    setup.optics.spherical_aberration_nm = s_nm;
    setup.channels[0].focus_offset_nm = -500.0;
    setup.channels[1].focus_offset_nm = 500.0;
    setup.validate().expect("valid setup");
    let z = defocus_nm - 500.0;
    let t = ChannelTransform::identity(256.0 * FINE_PX, 256.0 * FINE_PX, FINE_PX);
    let r = BiplaneRenderer::new(&setup, 512, 256, z - 1.0, z + 1.0, t).expect("renderer");
    let m = &r.models()[0];
    let mut s = m.scratch();
    let roi = Rect {
        x: 20,
        y: 20,
        width: RADIAL_PX,
        height: 1,
    };
    let mut out = vec![0.0; RADIAL_PX];
    let spec = m.spectrum(defocus_nm, false, &mut s);
    m.render_roi(
        &spec,
        20.5 * FINE_PX,
        20.5 * FINE_PX,
        &roi,
        Deriv::Value,
        &mut s,
        &mut out,
    )
    .expect("render");
    out.iter().map(|v| v / (FINE_PX * FINE_PX)).collect()
}

#[test]
fn spherical_aberration_key_reaches_the_simulated_psf() {
    let r: Vec<f64> = (0..RADIAL_PX).map(|j| j as f64 * FINE_PX).collect();
    // `a ≈ c·b` by least squares: (c, largest residual relative to the peak of c·b). The scale is left free
    // because the model's sampled pupil carries ≈ 1 % more on-axis energy than the continuous disc (measured
    // 1.010–1.014, also at S = 0); the shape is what the aberration changes.
    let fit = |a: &[f64], b: &[f64]| {
        let c = a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>() / b.iter().map(|y| y * y).sum::<f64>();
        let peak = c * b.iter().cloned().fold(0.0, f64::max);
        let res = a
            .iter()
            .zip(b)
            .map(|(x, y)| (x - c * y).abs())
            .fold(0.0, f64::max);
        (c, res / peak)
    };
    const TOL: f64 = 0.005;
    for d in [-1500.0, 0.0, 1500.0] {
        let truth = radial_closed_form(50.0, d, &r);
        let (scale, err) = fit(&simulator_radial(50.0, d), &truth);
        let (scale0, err0) = fit(&simulator_radial(0.0, d), &radial_closed_form(0.0, d, &r));
        // What a wrongly wired key would give: ignored (S = 0), sign flipped, or read as a Noll (rms) value.
        let ignored = fit(&radial_closed_form(0.0, d, &r), &truth).1;
        let flipped = fit(&radial_closed_form(-50.0, d, &r), &truth).1;
        let noll = fit(&radial_closed_form(50.0 * 5f64.sqrt(), d, &r), &truth).1;
        eprintln!(
            "defocus {d:6.0} nm: simulator vs closed form, S = 50 nm: scale {scale:.4}, shape {err:.4} of the \
             peak (S = 0: {scale0:.4}, {err0:.4}); a wrong key would be off by {ignored:.3} (ignored), \
             {flipped:.3} (sign), {noll:.3} (√5 units)"
        );
        for (what, c, e) in [("S = 50 nm", scale, err), ("S = 0", scale0, err0)] {
            assert!(
                e < TOL && (c - 1.0).abs() < 0.03,
                "defocus {d}, {what}: simulator off the closed form (scale {c}, shape {e})"
            );
        }
        // At focus ±S give the same intensity (complex-conjugate fields) and S mostly scales the peak (Strehl
        // ratio); out of focus the shapes differ by ≥ 4 % of the peak, 8× the tolerance.
        if d != 0.0 {
            for (what, v) in [("ignored", ignored), ("sign", flipped), ("√5 units", noll)] {
                assert!(v > 4.0 * TOL, "defocus {d}: {what} only {v:.4} away: test too weak");
            }
        }
    }

    // The biplane cubic-mask frames of the thesis setup change too (both channels).
    let render = |s_nm: f64| {
        let mut setup = nominal();
        setup.optics.spherical_aberration_nm = s_nm;
        let t = ChannelTransform::identity(64.0 * 162.5, 64.0 * 162.5, 162.5);
        let r = BiplaneRenderer::new(&setup, 128, 64, -2000.0, 2000.0, t).expect("renderer");
        let mut scr = r.scratch();
        let mut buf = ndarray::Array2::<f64>::zeros((64, 128));
        let e = ckm::simulate::Emitter {
            x_nm: 32.3 * 162.5,
            y_nm: 31.8 * 162.5,
            z_nm: 700.0,
            photons: 1e4,
        };
        r.render_frame(&[e], 0.0, &mut scr, &mut buf).expect("frame");
        buf
    };
    let (a, b) = (render(0.0), render(50.0));
    for (c, cols) in [(0, 0..64), (1, 64..128)] {
        let sa = a.slice(ndarray::s![.., cols.clone()]);
        let sb = b.slice(ndarray::s![.., cols]);
        let diff = sa
            .iter()
            .zip(sb.iter())
            .map(|(x, y)| (x - y).powi(2))
            .sum::<f64>()
            .sqrt();
        let norm = sa.iter().map(|x| x * x).sum::<f64>().sqrt();
        eprintln!("channel {}: relative L2 change {:.3}", c + 1, diff / norm);
        assert!(diff / norm > 0.03, "channel {}: {}", c + 1, diff / norm);
    }
}

/// Accuracy and goodness of fit of one method on one data set, against the truth.
#[derive(Debug, Clone)]
struct Stats {
    /// Localisations matched to a bead (status 0 or 7).
    matched: usize,
    /// Beads without a matched localisation, and MLE failures (status 8).
    missed: usize,
    /// Mean over depths of the per-depth standard deviation of the error (nm), x, y, z.
    sigma: [f64; 3],
    /// RMS over depths of the per-depth mean error (nm), x, y, z.
    bias_rms: [f64; 3],
    /// Largest per-depth |mean error| (nm), x, y, z.
    bias_max: [f64; 3],
    /// Std of error / reported uncertainty, x, y, z.
    err_unc: [f64; 3],
    /// Fraction of matched localisations flagged by the goodness of fit (status 7).
    flagged: f64,
    /// Mean `chi2` column (the Poisson deviance for spline-MLE rows; residual sum of squares for Gaussian rows).
    mean_chi2: f64,
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

fn std(v: &[f64]) -> f64 {
    let m = mean(v);
    (v.iter().map(|e| (e - m).powi(2)).sum::<f64>() / (v.len() as f64 - 1.0)).sqrt()
}

fn localise(cal: &ckm::profile::Profile, data: &Simulated, method: LocalizeMethod) -> Stats {
    let params = LocalizeParams {
        method,
        ..LocalizeParams::default()
    };
    let loc = Localizer::new(cal, &params).expect("localizer");
    let mut scr = loc.scratch().expect("scratch");
    let (mut sig, mut bias) = ([vec![], vec![], vec![]], [vec![], vec![], vec![]]);
    let mut norm: [Vec<f64>; 3] = Default::default();
    let (mut matched, mut missed, mut flagged, mut chi2) = (0, 0, 0, vec![]);
    for (k, f) in frames(data).iter().enumerate() {
        let r = loc.frame(k as u32, f.view(), &mut scr).expect("frame");
        let truth = &data.truth[k];
        let mut err: [Vec<f64>; 3] = Default::default();
        let mut used = vec![false; truth.len()];
        for l in r.locs.iter() {
            if l.status == 8 {
                missed += 1;
                continue;
            }
            if l.status != 0 && l.status != 7 {
                continue;
            }
            let Some((i, t)) = truth.iter().enumerate().min_by(|a, b| {
                let da = (a.1.x_nm - l.x_nm).hypot(a.1.y_nm - l.y_nm);
                let db = (b.1.x_nm - l.x_nm).hypot(b.1.y_nm - l.y_nm);
                da.total_cmp(&db)
            }) else {
                continue;
            };
            if used[i] || (t.x_nm - l.x_nm).hypot(t.y_nm - l.y_nm) > 500.0 {
                continue;
            }
            used[i] = true;
            matched += 1;
            flagged += usize::from(l.status == 7);
            chi2.push(l.chi2);
            let e = [l.x_nm - t.x_nm, l.y_nm - t.y_nm, l.z_nm - t.z_nm];
            let u = [l.uncertainty_x_nm, l.uncertainty_y_nm, l.uncertainty_z_nm];
            for a in 0..3 {
                err[a].push(e[a]);
                norm[a].push(e[a] / u[a]);
            }
        }
        missed += used.iter().filter(|u| !**u).count();
        if err[0].len() >= 5 {
            for a in 0..3 {
                sig[a].push(std(&err[a]));
                bias[a].push(mean(&err[a]));
            }
        }
    }
    let f3 = |g: &dyn Fn(usize) -> f64| [g(0), g(1), g(2)];
    Stats {
        matched,
        missed,
        sigma: f3(&|a| mean(&sig[a])),
        bias_rms: f3(&|a| (bias[a].iter().map(|b| b * b).sum::<f64>() / bias[a].len() as f64).sqrt()),
        bias_max: f3(&|a| bias[a].iter().map(|b| b.abs()).fold(0.0, f64::max)),
        err_unc: f3(&|a| std(&norm[a])),
        flagged: flagged as f64 / matched.max(1) as f64,
        mean_chi2: mean(&chi2),
    }
}

/// Calibration stack: 30 beads, 1e6 photons, −8 … +8 µm in 100 nm steps (as `tests/calibrate.rs`).
const CAL_Z0: f64 = -8000.0;
const CAL_DZ: f64 = 100.0;
const CAL_NZ: usize = 161;
/// Bead data: 4,000 photons, background 5 e⁻/px, depths −6 … +6 µm in 1 µm steps.
const DATA_Z0: f64 = -6000.0;
const DATA_DZ: f64 = 1000.0;
const DATA_NZ: usize = 13;

#[test]
fn model_error_degrades_precision_gracefully_and_raises_the_gof_flag() {
    let t0 = std::time::Instant::now();
    let setup = nominal();
    let cal_sim = CalibrationSim {
        channel_px: (256, 256),
        beads: 30,
        z_start_nm: CAL_Z0,
        z_step_nm: CAL_DZ,
        z_count: CAL_NZ,
        photons: 1e6,
        background: 5.0,
        min_separation_px: 40.0,
        margin_px: 26.0,
        seed: 11,
        noise_seed: None,
    };
    let stack = simulate_calibration(&setup, &cal_sim, None, &|_| {}).expect("simulate stack");
    let cal = calibrate(
        &setup,
        &frames(&stack),
        &ZAxis::Uniform {
            start_nm: CAL_Z0,
            step_nm: CAL_DZ,
        },
        &CalibrateParams::default(),
        (None, None),
        &|_, _, _| {},
    )
    .expect("calibrate");
    eprintln!("calibrated in {:.1} s", t0.elapsed().as_secs_f64());

    let data_sim = CalibrationSim {
        z_start_nm: DATA_Z0,
        z_step_nm: DATA_DZ,
        z_count: DATA_NZ,
        photons: 4000.0,
        seed: 41,
        noise_seed: Some(7),
        ..cal_sim
    };
    let mut alpha = setup.clone();
    alpha.optics.cubic_alpha_waves *= 1.03;
    let mut sph = setup.clone();
    sph.optics.spherical_aberration_nm = 50.0;
    let cases = [("nominal", &setup), ("alpha x1.03", &alpha), ("SA 50 nm", &sph)];
    let mut res = Vec::new();
    for (name, s) in cases {
        // Same bead layout, same channel transform as the calibration stack, same noise seed.
        let data = simulate_calibration(s, &data_sim, Some(stack.transform), &|_| {}).expect("sim");
        for method in [LocalizeMethod::SplineMle, LocalizeMethod::Gaussian] {
            let st = localise(&cal, &data, method);
            eprintln!("{name:12} {method:?}: {st:.2?}");
            res.push((name, method, st));
        }
    }
    eprintln!("total {:.1} s", t0.elapsed().as_secs_f64());
    let get = |name: &str, m: LocalizeMethod| {
        res.iter()
            .find(|r| r.0 == name && r.1 == m)
            .map(|r| r.2.clone())
            .expect("case")
    };
    let n_beads = DATA_NZ * 30;
    let nom = get("nominal", LocalizeMethod::SplineMle);
    assert!(nom.matched * 10 >= n_beads * 9, "nominal: {nom:?}");
    for name in ["alpha x1.03", "SA 50 nm"] {
        let s = get(name, LocalizeMethod::SplineMle);
        assert!(s.matched * 10 >= n_beads * 8, "{name}: {s:?}");
        for a in 0..3 {
            assert!(
                s.sigma[a] <= 1.5 * nom.sigma[a],
                "{name}: axis {a} σ {:.1} vs nominal {:.1}",
                s.sigma[a],
                nom.sigma[a]
            );
        }
        assert!(
            s.flagged > nom.flagged && s.mean_chi2 > nom.mean_chi2,
            "{name}: flagged {:.3} vs nominal {:.3}, mean deviance {:.0} vs {:.0}",
            s.flagged,
            nom.flagged,
            s.mean_chi2,
            nom.mean_chi2
        );
    }
}
