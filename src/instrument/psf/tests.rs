//! Unit tests of the PSF model: the pupil, the spectrum, rendering, derivatives and the cubic mask's translation.

use super::*;

fn thesis_cubic() -> PupilParams {
    PupilParams::cubic(0.5, 1.0, 532.0, 3.0, 0.0)
}

fn clear() -> PupilParams {
    PupilParams::cubic(0.5, 1.0, 532.0, 0.0, 0.0)
}

/// Brute-force reference: direct pupil integral at point positions, integrated over each pixel by a fine
/// midpoint rule, normalised by Parseval.
fn brute_pixel(p: &PupilParams, pixel: f64, d: f64, x_e: f64, y_e: f64, col: i64, row: i64) -> f64 {
    let kna = p.k_na();
    let kn = p.immersion_index / p.wavelength_nm;
    let m = 40;
    let dk = 2.0 * kna / m as f64;
    let mut pup = Vec::new();
    for i in 0..m {
        for j in 0..m {
            let kx = -kna + (i as f64 + 0.5) * dk;
            let ky = -kna + (j as f64 + 0.5) * dk;
            if kx * kx + ky * ky > kna * kna {
                continue;
            }
            let (ph, _, _) = p.base_phase(kx / kna, ky / kna);
            let kz = (kn * kn - kx * kx - ky * ky).sqrt() - kn;
            pup.push((kx, ky, 2.0 * PI * (ph + kz * d)));
        }
    }
    let energy = pup.len() as f64 * dk * dk;
    let ns = 12;
    let mut acc = 0.0;
    for a in 0..ns {
        for b in 0..ns {
            let x = (col as f64 + (a as f64 + 0.5) / ns as f64) * pixel - x_e;
            let y = (row as f64 + (b as f64 + 0.5) / ns as f64) * pixel - y_e;
            let mut e = Complex64::default();
            for &(kx, ky, ph) in &pup {
                e += Complex64::from_polar(1.0, ph + 2.0 * PI * (kx * x + ky * y));
            }
            acc += (e * dk * dk).norm_sqr();
        }
    }
    acc * (pixel / ns as f64).powi(2) / energy
}

#[test]
fn matches_brute_force_pixel_integral() {
    let p = thesis_cubic();
    let model = PsfModel::new(&p, 162.5, -3000.0, 3000.0, 0).unwrap();
    let mut s = model.scratch();
    let d = 2000.0;
    let spec = model.spectrum(d, false, &mut s);
    let (xe, ye) = (1000.3, 1200.7);
    let roi = Rect {
        x: 0,
        y: 0,
        width: 20,
        height: 20,
    };
    let mut out = vec![0.0; 400];
    model
        .render_roi(&spec, xe, ye, &roi, Deriv::Value, &mut s, &mut out)
        .unwrap();
    // Compare the brightest few pixels to the brute-force integral.
    let mut idx: Vec<usize> = (0..400).collect();
    idx.sort_by(|a, b| out[*b].partial_cmp(&out[*a]).unwrap());
    for &i in idx.iter().take(4) {
        let (c, r) = ((i % 20) as i64, (i / 20) as i64);
        let bf = brute_pixel(&p, 162.5, d, xe, ye, c, r);
        let rel = (out[i] - bf).abs() / bf;
        eprintln!("brute pixel ({c},{r}): rel err {rel:.2e}");
        assert!(
            rel < 0.03,
            "pixel ({c},{r}): model {} brute {} rel {rel}",
            out[i],
            bf
        );
    }
}

#[test]
fn energy_normalised_and_truncation_reported() {
    let model = PsfModel::new(&thesis_cubic(), 162.5, -8000.0, 8000.0, 0).unwrap();
    let mut s = model.scratch();
    for d in [-8000.0, 0.0, 5000.0] {
        let spec = model.spectrum(d, false, &mut s);
        let n = model.domain_px();
        let big = Rect {
            x: 0,
            y: 0,
            width: 3 * n,
            height: 3 * n,
        };
        let mut out = vec![0.0; big.width * big.height];
        let c = 1.5 * n as f64 * 162.5;
        let total = model
            .render_roi(&spec, c, c, &big, Deriv::Value, &mut s, &mut out)
            .unwrap();
        assert!((total - 1.0).abs() < 1e-9, "d={d}: total {total}");
        // A 20×20 window truncates the large cubic PSF.
        let (c0, r0) = ((c / 162.5) as usize - 10, (c / 162.5) as usize - 10);
        let small = Rect {
            x: c0,
            y: r0,
            width: 20,
            height: 20,
        };
        let mut o2 = vec![0.0; 400];
        let part = model
            .render_roi(&spec, c, c, &small, Deriv::Value, &mut s, &mut o2)
            .unwrap();
        let direct: f64 = o2.iter().sum();
        assert!(
            part < 0.9 && part > 0.1 && (part - direct).abs() < 1e-12,
            "{part}"
        );
    }
}

#[test]
fn clear_aperture_fwhm_matches_airy() {
    // Fine pixels so the pixel integration barely widens the spot.
    let p = clear();
    let pix = 20.0;
    let model = PsfModel::new(&p, pix, 0.0, 0.0, 0).unwrap();
    let mut s = model.scratch();
    let spec = model.spectrum(0.0, false, &mut s);
    let w = 80;
    let roi = Rect {
        x: 0,
        y: 0,
        width: w,
        height: w,
    };
    let mut out = vec![0.0; w * w];
    let c = 40.0 * pix; // emitter at a pixel corner → symmetric about x = 40 px
    model
        .render_roi(
            &spec,
            c + pix / 2.0,
            c + pix / 2.0,
            &roi,
            Deriv::Value,
            &mut s,
            &mut out,
        )
        .unwrap();
    let row = &out[40 * w..41 * w];
    let peak = row[40];
    // Linear interpolation of the half-maximum crossing.
    let mut k = 40;
    while row[k] > peak / 2.0 {
        k += 1;
    }
    let frac = (row[k - 1] - peak / 2.0) / (row[k - 1] - row[k]);
    let half_width = (k as f64 - 1.0 + frac - 40.0) * pix;
    let fwhm = 2.0 * half_width;
    // Airy FWHM = 0.5145 λ/NA (paraxial); the pixel box of 20 nm adds < 1 %.
    let airy = 0.5145 * 532.0 / 0.5;
    assert!((fwhm / airy - 1.0).abs() < 0.05, "fwhm {fwhm} airy {airy}");
}

#[test]
fn analytic_derivatives_match_central_differences() {
    let p = thesis_cubic();
    let model = PsfModel::new(&p, 162.5, -6000.0, 6000.0, 0).unwrap();
    let mut s = model.scratch();
    let (xe, ye, d) = (3010.0, 2990.0, 2500.0);
    let roi = Rect {
        x: 5,
        y: 5,
        width: 30,
        height: 30,
    };
    let nn = 900;
    let spec = model.spectrum(d, true, &mut s);
    let mut dx = vec![0.0; nn];
    let mut dy = vec![0.0; nn];
    let mut dz = vec![0.0; nn];
    model
        .render_roi(&spec, xe, ye, &roi, Deriv::X, &mut s, &mut dx)
        .unwrap();
    model
        .render_roi(&spec, xe, ye, &roi, Deriv::Y, &mut s, &mut dy)
        .unwrap();
    model
        .render_roi(&spec, xe, ye, &roi, Deriv::Z, &mut s, &mut dz)
        .unwrap();
    let h = 1.0;
    let mut a = vec![0.0; nn];
    let mut b = vec![0.0; nn];
    let check = |ana: &[f64], a: &[f64], b: &[f64], hh: f64, what: &str| {
        let num: Vec<f64> = a.iter().zip(b).map(|(p, m)| (p - m) / (2.0 * hh)).collect();
        let scale = num.iter().map(|v| v.abs()).fold(0.0, f64::max);
        let err = ana
            .iter()
            .zip(&num)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max);
        assert!(err < 1e-3 * scale, "{what}: max err {err} scale {scale}");
    };
    let s0 = model.spectrum(d, false, &mut s);
    model
        .render_roi(&s0, xe + h, ye, &roi, Deriv::Value, &mut s, &mut a)
        .unwrap();
    model
        .render_roi(&s0, xe - h, ye, &roi, Deriv::Value, &mut s, &mut b)
        .unwrap();
    check(&dx, &a, &b, h, "x");
    model
        .render_roi(&s0, xe, ye + h, &roi, Deriv::Value, &mut s, &mut a)
        .unwrap();
    model
        .render_roi(&s0, xe, ye - h, &roi, Deriv::Value, &mut s, &mut b)
        .unwrap();
    check(&dy, &a, &b, h, "y");
    let hz = 2.0;
    let sp = model.spectrum(d + hz, false, &mut s);
    let sm = model.spectrum(d - hz, false, &mut s);
    model
        .render_roi(&sp, xe, ye, &roi, Deriv::Value, &mut s, &mut a)
        .unwrap();
    model
        .render_roi(&sm, xe, ye, &roi, Deriv::Value, &mut s, &mut b)
        .unwrap();
    check(&dz, &a, &b, hz, "z");
}

#[test]
fn cubic_shift_follows_quadratic_law_and_rotates_with_mask() {
    for angle_deg in [0.0_f64, 30.0] {
        let p = PupilParams::cubic(0.5, 1.0, 532.0, 3.0, angle_deg.to_radians());
        let model = PsfModel::new(&p, 162.5, -12000.0, 12000.0, 0).unwrap();
        let mut ratios = Vec::new();
        for d in [-10000.0, -6000.0, 6000.0, 10000.0] {
            let pred = predicted_cubic_shift_nm(&p, d);
            // The measured shift is along the predicted direction but it includes the defocus-dependent
            // change of shape; use the prediction only as a search start.
            let (mx, my) = model.correlation_shift_nm(d, 0.0, (0.8 * pred.0, 0.8 * pred.1));
            let mag_pred = (pred.0 * pred.0 + pred.1 * pred.1).sqrt();
            let mag = (mx * mx + my * my).sqrt();
            // Direction: within 5° of the rotated diagonal.
            let ang = my.atan2(mx) - pred.1.atan2(pred.0);
            assert!(ang.abs() < 5f64.to_radians(), "d={d} angle off by {ang}");
            ratios.push(mag / mag_pred);
            // Quadratic law: shift is even in d.
        }
        eprintln!("angle {angle_deg}: measured/predicted shift {ratios:?}");
        for r in &ratios {
            assert!(
                (r - 1.0).abs() < 0.10,
                "angle {angle_deg}: ratios {ratios:?}"
            );
        }
    }
}

#[test]
fn exact_defocus_stronger_than_paraxial() {
    // Documented: at NA 0.5 (n = 1) the exact-Kz coefficient is 7.1 % stronger than NA²/(2nλ); at NA 1.4 in
    // oil (n = 1.518) it is 38.6 % stronger (least-squares ρ² fit over the uniformly weighted pupil).
    let c05 = effective_defocus_coefficient(0.5, 1.0, 532.0);
    let par05 = -0.25 / (2.0 * 532.0);
    let r05 = c05 / par05;
    assert!(r05 > 1.06 && r05 < 1.08, "NA 0.5 ratio {r05}");
    let c14 = effective_defocus_coefficient(1.4, 1.518, 650.0);
    let par14 = -1.96 / (2.0 * 1.518 * 650.0);
    let r14 = c14 / par14;
    assert!(r14 > 1.35 && r14 < 1.42, "NA 1.4 ratio {r14}");
    eprintln!("exact/paraxial defocus coefficient: NA0.5 {r05:.4}, NA1.4 {r14:.4}");
}

#[test]
fn rejects_bad_parameters() {
    let mut p = clear();
    p.numerical_aperture = 1.2;
    assert!(PsfModel::new(&p, 100.0, 0.0, 0.0, 0).is_err());
    assert!(PsfModel::new(&clear(), f64::NAN, 0.0, 0.0, 0).is_err());
    assert!(PsfModel::new(&clear(), 100.0, 10.0, -10.0, 0).is_err());
    let mut p = clear();
    p.aperture_shift = (1.2, 0.0);
    assert!(PsfModel::new(&p, 100.0, 0.0, 0.0, 0).is_err());
}
