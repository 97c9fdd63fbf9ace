//! Robustness to model error: calibrate on a stack simulated with the nominal optics, then localise bead
//! data simulated with slightly different optics — the cubic mask's α 3 % too strong, or 50 nm of primary
//! spherical aberration (`optics.spherical_aberration_nm`) that the calibration never saw — and measure against
//! the simulator's truth how precision, bias and the goodness-of-fit flag of the joint spline MLE (and, for
//! comparison, the Gaussian pipeline) respond.
//!
//! Also checks that the new setup key reaches the simulator's PSF at all, against an independent closed form of
//! the on-axis intensity (so a key that is ignored, has its sign flipped or is read in the wrong units fails).

use std::f64::consts::PI;

mod common;

use ckm::calibrate::{calibrate, CalibrateParams, ZAxis};
use ckm::instrument::psf::Deriv;
use ckm::instrument::simulate::{
    simulate_calibration, BiplaneRenderer, CalibrationSim, ChannelTransform, Simulated,
};
use ckm::localize::{LocalizeMethod, LocalizeParams, Localizer};
use ckm::util::geometry::Rect;
use common::{frames, shot_noise_setup as nominal};
use rustfft::num_complex::Complex64;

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
/// a 1-D radial quadrature, independent of the pupil grid and FFTs of `ckm::instrument::psf`.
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
        let c =
            a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>() / b.iter().map(|y| y * y).sum::<f64>();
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
                assert!(
                    v > 4.0 * TOL,
                    "defocus {d}: {what} only {v:.4} away: test too weak"
                );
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
        let e = ckm::instrument::simulate::Emitter {
            x_nm: 32.3 * 162.5,
            y_nm: 31.8 * 162.5,
            z_nm: 700.0,
            photons: 1e4,
        };
        r.render_frame(&[e], 0.0, &mut scr, &mut buf)
            .expect("frame");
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
    /// Localisations matched to a bead (status 0 or 7), of `beads`.
    matched: usize,
    /// Bead images in the data (beads × depths).
    beads: usize,
    /// Mean over depths of the per-depth standard deviation of the error (nm), x, y, z.
    sigma: [f64; 3],
    /// Mean error over all matched localisations (nm), x, y, z.
    bias: [f64; 3],
    /// RMS over depths of the per-depth mean error (nm), x, y, z.
    bias_rms: [f64; 3],
    /// RMS over depths of the per-depth mean error after removing the overall mean (nm), x, y, z.
    wobble: [f64; 3],
    /// Std of error / reported uncertainty, x, y, z.
    err_unc: [f64; 3],
    /// Fraction of matched localisations flagged by the goodness of fit (status 7).
    flagged: f64,
    /// The same with only the deviance test (`shape_max_z` off) and with only the PSF-scale test
    /// (`gof_max_z` off); NaN for the Gaussian method.
    flagged_by: [f64; 2],
    /// Mean `chi2` column (the Poisson deviance for spline-MLE rows; residual sum of squares for Gaussian rows).
    mean_chi2: f64,
    /// Per depth: (z, matched, mean z error).
    per_depth: Vec<(f64, usize, f64)>,
    /// `chi2` of each matched bead image, by (frame, bead index).
    chi2: std::collections::BTreeMap<(usize, usize), f64>,
    /// Dataset-level model check of the run (spline MLE only).
    check: Option<ckm::localize::ModelCheck>,
}

fn mean(v: &[f64]) -> f64 {
    v.iter().sum::<f64>() / v.len() as f64
}

fn std(v: &[f64]) -> f64 {
    let m = mean(v);
    (v.iter().map(|e| (e - m).powi(2)).sum::<f64>() / (v.len() as f64 - 1.0)).sqrt()
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|b| b * b).sum::<f64>() / v.len() as f64).sqrt()
}

fn localise(cal: &ckm::profile::Profile, data: &Simulated, method: LocalizeMethod) -> Stats {
    let mut st = localise_with(cal, data, method, |_| {});
    if method == LocalizeMethod::SplineMle {
        // The flags do not change which rows are kept, but a flag replaces the status of a fit at the
        // iteration limit (1, not matched here) by 7: the matched rows can differ by one or two.
        let dev = localise_with(cal, data, method, |o| o.shape_max_z = 1e9);
        let scale = localise_with(cal, data, method, |o| o.gof_max_z = 1e9);
        st.flagged_by = [dev.flagged, scale.flagged];
    }
    st
}

fn localise_with(
    cal: &ckm::profile::Profile,
    data: &Simulated,
    method: LocalizeMethod,
    opts: impl Fn(&mut ckm::localize::fit::spline_mle::MleOptions),
) -> Stats {
    let mut params = LocalizeParams {
        method,
        ..LocalizeParams::default()
    };
    opts(&mut params.mle);
    let loc = Localizer::new(cal, &params).expect("localizer");
    let mut scr = loc.scratch().expect("scratch");
    let (mut sig, mut bias) = ([vec![], vec![], vec![]], [vec![], vec![], vec![]]);
    let mut all: [Vec<f64>; 3] = Default::default();
    let mut norm: [Vec<f64>; 3] = Default::default();
    let (mut matched, mut beads, mut flagged) = (0, 0, 0);
    let mut chi2 = std::collections::BTreeMap::new();
    let mut per_depth = vec![];
    let mut totals = ckm::localize::FrameStats::default();
    for (k, f) in frames(data).iter().enumerate() {
        let r = loc.frame(k as u32, f.view(), &mut scr).expect("frame");
        totals.add(&r.stats);
        let truth = &data.truth[k];
        beads += truth.len();
        let mut err: [Vec<f64>; 3] = Default::default();
        let mut used = vec![false; truth.len()];
        for l in r.locs.iter().filter(|l| l.status == 0 || l.status == 7) {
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
            chi2.insert((k, i), l.chi2);
            let e = [l.x_nm - t.x_nm, l.y_nm - t.y_nm, l.z_nm - t.z_nm];
            let u = [l.uncertainty_x_nm, l.uncertainty_y_nm, l.uncertainty_z_nm];
            for a in 0..3 {
                err[a].push(e[a]);
                all[a].push(e[a]);
                norm[a].push(e[a] / u[a]);
            }
        }
        let z = truth.first().map_or(f64::NAN, |t| t.z_nm);
        if err[0].len() >= 5 {
            per_depth.push((z, err[0].len(), mean(&err[2])));
            for a in 0..3 {
                sig[a].push(std(&err[a]));
                bias[a].push(mean(&err[a]));
            }
        } else {
            per_depth.push((z, err[0].len(), f64::NAN));
        }
    }
    let f3 = |g: &dyn Fn(usize) -> f64| [g(0), g(1), g(2)];
    Stats {
        matched,
        beads,
        sigma: f3(&|a| mean(&sig[a])),
        bias: f3(&|a| mean(&all[a])),
        bias_rms: f3(&|a| rms(&bias[a])),
        wobble: f3(&|a| {
            let m = mean(&bias[a]);
            rms(&bias[a].iter().map(|b| b - m).collect::<Vec<_>>())
        }),
        err_unc: f3(&|a| std(&norm[a])),
        flagged: flagged as f64 / matched.max(1) as f64,
        flagged_by: [f64::NAN; 2],
        mean_chi2: mean(&chi2.values().copied().collect::<Vec<_>>()),
        per_depth,
        chi2,
        check: totals.model_check(),
    }
}

/// Paired change of the `chi2` column of the same bead images between two runs: (mean, standard error).
fn chi2_excess(a: &Stats, nominal: &Stats) -> (f64, f64) {
    let d: Vec<f64> = a
        .chi2
        .iter()
        .filter_map(|(k, v)| nominal.chi2.get(k).map(|n| v - n))
        .collect();
    (mean(&d), std(&d) / (d.len() as f64).sqrt())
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
    eprintln!(
        "calibrated in {:.1} s, usable z range {:?} nm",
        t0.elapsed().as_secs_f64(),
        cal.summary.usable_z_range_nm
    );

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
    let mut sph_neg = setup.clone();
    sph_neg.optics.spherical_aberration_nm = -50.0;
    // (name, optics, photons, methods): the 4,000-photon beads of the acceptance case with both methods, and bright
    // (40,000-photon) beads where the model error, not the shot noise, dominates the deviance.
    let both = &[LocalizeMethod::SplineMle, LocalizeMethod::Gaussian][..];
    let mle = &[LocalizeMethod::SplineMle][..];
    let cases = [
        ("nominal", &setup, 4000.0, both),
        ("alpha x1.03", &alpha, 4000.0, both),
        ("SA +50 nm", &sph, 4000.0, both),
        ("SA -50 nm", &sph_neg, 4000.0, mle),
        ("nominal 40k", &setup, 40_000.0, mle),
        ("alpha x1.03 40k", &alpha, 40_000.0, mle),
        ("SA +50 nm 40k", &sph, 40_000.0, mle),
    ];
    let mut res = Vec::new();
    for (name, s, photons, methods) in cases {
        // Same bead layout, same channel transform as the calibration stack, same noise seed.
        let sim = CalibrationSim {
            photons,
            ..data_sim.clone()
        };
        let data = simulate_calibration(s, &sim, Some(stack.transform), &|_| {}).expect("sim");
        for &method in methods {
            let st = localise(&cal, &data, method);
            res.push((name, method, st));
        }
    }
    let get = |name: &str, m: LocalizeMethod| {
        res.iter()
            .find(|r| r.0 == name && r.1 == m)
            .map(|r| r.2.clone())
            .expect("case")
    };
    eprintln!(
        "| data | method | matched | σx / σy / σz (nm) | bias x / y / z (nm) | rms per-depth bias x / y / z | wobble x / y / z | err/unc. x / y / z | flagged (deviance / scale) | mean chi2 (Δ paired ± s.e.) |"
    );
    for (name, method, st) in &res {
        let nominal = if name.ends_with("40k") {
            "nominal 40k"
        } else {
            "nominal"
        };
        let (dm, ds) = chi2_excess(st, &get(nominal, *method));
        let v = |a: [f64; 3]| format!("{:.1} / {:.1} / {:.1}", a[0], a[1], a[2]);
        eprintln!(
            "| {name} | {method:?} | {}/{} | {} | {} | {} | {} | {:.2} / {:.2} / {:.2} | {:.1} % ({:.1} / {:.1}) | {:.0} ({dm:+.1} ± {ds:.1}) |",
            st.matched,
            st.beads,
            v(st.sigma),
            v(st.bias),
            v(st.bias_rms),
            v(st.wobble),
            st.err_unc[0],
            st.err_unc[1],
            st.err_unc[2],
            100.0 * st.flagged,
            100.0 * st.flagged_by[0],
            100.0 * st.flagged_by[1],
            st.mean_chi2
        );
        let pd: Vec<String> = st
            .per_depth
            .iter()
            .map(|(z, n, e)| format!("{:.0}:{n}:{e:.0}", z / 1000.0))
            .collect();
        eprintln!("    per depth (µm:matched:mean z err nm) {}", pd.join(" "));
        if let Some(m) = st.check {
            eprintln!(
                "    model check: mean gof_z {:+.2} ± {:.2} (t = {:.1}); mean shape_z {:+.2} ± {:.2}, sd {:.2} (t = {:.1})",
                m.mean_gof_z,
                m.sd_gof_z / (m.localizations as f64).sqrt(),
                m.t,
                m.mean_shape_z,
                m.sd_shape_z / (m.shape_localizations as f64).sqrt(),
                m.sd_shape_z,
                m.shape_t,
            );
        }
    }
    eprintln!("total {:.1} s", t0.elapsed().as_secs_f64());
    let nom = get("nominal", LocalizeMethod::SplineMle);
    let nom40 = get("nominal 40k", LocalizeMethod::SplineMle);
    assert!(nom.matched * 10 >= nom.beads * 6, "nominal: {nom:?}");
    // Graceful degradation at 4,000 photons (measured: σ ≤ 1.25× nominal on every axis, both signs of SA).
    for name in ["alpha x1.03", "SA +50 nm", "SA -50 nm"] {
        let s = get(name, LocalizeMethod::SplineMle);
        assert!(s.matched * 10 >= s.beads * 6, "{name}: {s:?}");
        for a in 0..3 {
            assert!(
                s.sigma[a] <= 1.5 * nom.sigma[a],
                "{name}: axis {a} σ {:.1} vs nominal {:.1}",
                s.sigma[a],
                nom.sigma[a]
            );
        }
        // Lateral biases stay small. Measured with the default 95 px spline of this 40 px bead layout:
        // α × 1.03 −33.5 / −32.6 nm, a uniform shift (wobble 2.8 / 3.5 nm: the 3 % larger PSF moves its bulk,
        // which sits ≈ 17 px from the emitter, by ≈ 80 nm, and the fit follows it part-way; with a 63 px
        // spline −12 nm); SA ±50 nm ≤ 6 nm; ≤ 34 nm rms over depths.
        assert!(
            s.bias[0].abs() <= 45.0 && s.bias[1].abs() <= 45.0,
            "{name}: lateral bias {:?}",
            s.bias
        );
        assert!(
            s.bias_rms[0] <= 50.0 && s.bias_rms[1] <= 50.0,
            "{name}: {:?}",
            s.bias_rms
        );
        // The flag does not fall below the matched model's count beyond Poisson noise (a handful of flags at
        // 4,000 photons: shot noise hides model errors this small).
        let count = |st: &Stats| st.flagged * st.matched as f64;
        assert!(
            count(&s) + 3.0 >= count(&nom),
            "{name}: flagged {} vs nominal {}",
            count(&s),
            count(&nom)
        );
    }

    // α 3 % too strong: the cubic PSF's translation ∝ 1/α (thesis Eq. 2.16), so the disparity and with it z are
    // scaled by 1/1.03 about the nominal focus — a z error of (1/1.03 − 1)·z = −2.9 % of z. Measured slope of the
    // per-depth mean z error: −3.7 % (spline MLE, which also reads the PSF's shape), −2.9 % (Gaussian, which
    // reads only the disparity); nominal −0.2 % / −0.6 %. Ignoring α or dividing by it would give 0 or +3 %.
    let slope = |st: &Stats| {
        let pts: Vec<(f64, f64)> = st
            .per_depth
            .iter()
            .filter(|p| p.2.is_finite())
            .map(|p| (p.0, p.2))
            .collect();
        let mz = pts.iter().map(|p| p.0).sum::<f64>() / pts.len() as f64;
        let me = pts.iter().map(|p| p.1).sum::<f64>() / pts.len() as f64;
        pts.iter().map(|p| (p.0 - mz) * (p.1 - me)).sum::<f64>()
            / pts.iter().map(|p| (p.0 - mz).powi(2)).sum::<f64>()
    };
    let predicted = 1.0 / 1.03 - 1.0;
    for method in [LocalizeMethod::SplineMle, LocalizeMethod::Gaussian] {
        let (n, a) = (
            slope(&get("nominal", method)),
            slope(&get("alpha x1.03", method)),
        );
        eprintln!("{method:?}: z error slope nominal {n:+.4}, α × 1.03 {a:+.4} (predicted {predicted:+.4})");
        assert!(n.abs() < 0.01, "{method:?}: nominal z scale error {n}");
        match method {
            LocalizeMethod::Gaussian => assert!(
                (a - predicted).abs() < 0.015,
                "{method:?}: α × 1.03 z scale error {a}, predicted {predicted}"
            ),
            // The spline MLE also reads the PSF's shape (the arms' length ∝ α), which pulls z back towards
            // the truth the more of the PSF its spline holds: −3.7 % with a 63 px spline, −0.66 % with the
            // default 95 px one. It must lie between the disparity-only value and no error.
            LocalizeMethod::SplineMle => assert!(
                (predicted - 0.015..0.005).contains(&a),
                "{method:?}: α × 1.03 z scale error {a}, disparity-only {predicted}"
            ),
        }
    }

    // Spherical aberration shifts the apparent focus: a z offset of ≈ +0.26 µm for S = +50 nm (spline MLE with
    // its default 61 px windows; +0.56 µm with 31 px; Gaussian ≈ +0.83 µm). The PSF of −S at defocus −d is the point mirror of +S at +d (complex conjugate
    // field, odd cubic phase), and the channel planes are symmetric about the focus, so −S must give the
    // opposite offset (measured −0.27 µm). Ignoring the key gives 0; a sign error swaps the two.
    let (zp, zm) = (
        get("SA +50 nm", LocalizeMethod::SplineMle).bias[2],
        get("SA -50 nm", LocalizeMethod::SplineMle).bias[2],
    );
    assert!(
        (150.0..1000.0).contains(&zp) && (-1000.0..-150.0).contains(&zm),
        "SA z offsets {zp:.0} / {zm:.0} nm"
    );
    assert!(
        (zp + zm).abs() <= 0.25 * (zp - zm) / 2.0,
        "SA z offsets not antisymmetric: {zp:.0} / {zm:.0} nm"
    );
    for name in ["SA +50 nm", "SA -50 nm"] {
        let s = get(name, LocalizeMethod::SplineMle);
        // Beyond the offset the z error varies by ≈ 0.15–0.17 µm rms over the depths.
        assert!(s.wobble[2] <= 350.0, "{name}: z wobble {:.0}", s.wobble[2]);
        // The deviance rises, but at 4,000 photons only by ≈ 2 standard errors (+14 ± 7, +17 ± 7).
        let (dm, ds) = chi2_excess(&s, &nom);
        assert!(dm > 0.0, "{name}: deviance change {dm:.1} ± {ds:.1}");
    }

    // With 40,000 photons the model error, not the shot noise, dominates: the deviance of the same bead images
    // rises significantly (measured with the 95 px spline α: +187 ± 11, SA: +1,165 ± 18; 63 px: +38 / +464).
    // (The flag itself is saturated there: the calibrated spline of this crowded stack already flags 98 % of
    // the matched-optics bright beads.)
    let (da, sa) = chi2_excess(&get("alpha x1.03 40k", LocalizeMethod::SplineMle), &nom40);
    let (dsph, ssph) = chi2_excess(&get("SA +50 nm 40k", LocalizeMethod::SplineMle), &nom40);
    assert!(da > 2.0 * sa, "α 40k: deviance change {da:.1} ± {sa:.1}");
    assert!(
        dsph > 10.0 * ssph,
        "SA 40k: deviance change {dsph:.1} ± {ssph:.1}"
    );
    // The dataset-level model check reports it (measured mean gof_z with the default 95 px spline: nominal
    // +0.25 ± 0.07, SA +0.68 ± 0.06 at 4k; with a 63 px spline of this crowded stack +1.04 / +1.35).
    let c = |name: &str| {
        get(name, LocalizeMethod::SplineMle)
            .check
            .expect("model check")
    };
    let (n4, s4) = (c("nominal"), c("SA +50 nm"));
    let se = |m: &ckm::localize::ModelCheck| m.sd_gof_z / (m.localizations as f64).sqrt();
    assert!(
        s4.mean_gof_z > n4.mean_gof_z + 2.0 * se(&n4).hypot(se(&s4)),
        "model check SA {s4:?} vs nominal {n4:?}"
    );

    // The PSF-scale score sees the α error that the deviance cannot (a 3 % stronger mask makes every spot
    // ≈ 1–3 % wider; the rest of the change is absorbed by z and x, y). Measured: mean shape_z nominal
    // −0.15 ± 0.06 (sd 1.03: calibrated), α × 1.03 +2.02 ± 0.06 (t = 35) at 4,000 photons, where the mean
    // gof_z moves by +0.02.
    let a4 = c("alpha x1.03");
    let se_s = |m: &ckm::localize::ModelCheck| m.sd_shape_z / (m.shape_localizations as f64).sqrt();
    assert!(
        (0.8..1.25).contains(&n4.sd_shape_z) && n4.mean_shape_z.abs() < 0.5,
        "nominal shape_z {n4:?}"
    );
    assert!(
        a4.mean_shape_z > n4.mean_shape_z + 10.0 * se_s(&n4).hypot(se_s(&a4)),
        "model check α {a4:?} vs nominal {n4:?}"
    );
    // Per localisation, at 4,000 photons the α signal (≈ 2σ per spot) stays below the flag; spherical
    // aberration raises the scale flag (measured 0.0 % nominal → 6.3 % / 6.8 % for ±50 nm). At 40,000
    // photons the scale flag separates the α error where the deviance flag is saturated by this crowded
    // calibration's own error (measured scale flag: nominal 2.1 %, α 100 %, SA 81 %; deviance 96–100 %).
    let scale = |name: &str| get(name, LocalizeMethod::SplineMle).flagged_by[1];
    assert!(
        scale("nominal") <= 0.02,
        "nominal scale flags {}",
        scale("nominal")
    );
    for name in ["SA +50 nm", "SA -50 nm"] {
        assert!(
            scale(name) >= scale("nominal") + 0.025,
            "{name}: scale flags {} vs nominal {}",
            scale(name),
            scale("nominal")
        );
    }
    assert!(
        scale("nominal 40k") <= 0.1 && scale("alpha x1.03 40k") >= 0.8,
        "40k scale flags: nominal {}, α {}",
        scale("nominal 40k"),
        scale("alpha x1.03 40k")
    );
}
