use std::f64::consts::PI;

use nalgebra::Matrix3;
use rustfft::num_complex::Complex64;

use super::*;

/// The thesis instrument's pupil (0.5 NA, air, 532 nm) with mask strength `alpha` and no other aberration.
fn pupil(alpha: f64) -> PupilParams {
    PupilParams::cubic(0.5, 1.0, 532.0, alpha, 0.0)
}

/// 4,000 photons, background 5, Poisson bound over `z_min … z_max` in steps of `step` (nm).
fn params(alphas: &[f64], seps: &[f64], z: (f64, f64, f64), roi_px: Option<usize>) -> DesignParams {
    DesignParams {
        alphas_waves: alphas.to_vec(),
        separations_nm: seps.to_vec(),
        aperture: Aperture::Clear,
        pixel_nm: 162.5,
        photons: 4000.0,
        background: 5.0,
        z_min_nm: z.0,
        z_max_nm: z.1,
        z_step_nm: z.2,
        roi_px,
        noise: PixelNoise::POISSON,
        sigma_z_limit_nm: 150.0,
    }
}

#[test]
fn alpha_3_has_an_interior_optimum_separation_over_10_um() {
    // δ from 0 (both planes at focus: σz singular at z = 0) to 40 µm (each channel 20 µm out of focus at the
    // centre of the range); the optimum lies in between and both ends are clearly worse.
    let seps: Vec<f64> = (0..=10).map(|i| 4000.0 * i as f64).collect();
    let r = sweep(
        &pupil(3.0),
        &params(&[3.0], &seps, (-10000.0, 10000.0, 2000.0), None),
    )
    .unwrap();
    let sz: Vec<f64> = r
        .points
        .iter()
        .map(|p| p.mean.sigma_z_nm.expect("mean σz"))
        .collect();
    let best = r.optimum.expect("optimum");
    println!("mean σz over δ = 0 … 40 µm: {sz:.1?}");
    assert!(
        best > 0 && best < seps.len() - 1,
        "optimum at the grid's edge: {sz:?}"
    );
    assert!(!r.points[0].complete, "δ = 0 must be singular at z = 0");
    for end in [1, seps.len() - 1] {
        assert!(
            sz[end] > 1.05 * sz[best],
            "end {end} not clearly worse: {sz:?}"
        );
    }
    // Shared work: δ/2 is on the depth grid, so the distinct defocus values are the depths extended by 20 µm.
    assert_eq!(r.defocus_evaluations, 31);
    // The optimum is on the Pareto front, which is ordered by σz and strictly improves σxy along it.
    assert_eq!(r.pareto.first(), Some(&best));
    for w in r.pareto.windows(2) {
        let (a, b) = (&r.points[w[0]], &r.points[w[1]]);
        assert!(a.mean.sigma_z_nm <= b.mean.sigma_z_nm);
        assert!(a.mean_sigma_xy_nm > b.mean_sigma_xy_nm);
    }
}

#[test]
fn thesis_setup_agrees_with_the_crlb_of_ckm_crlb() {
    // α = 3, planes at ∓3850 nm: the sweep's design δ = 7700 nm and `ckm crlb`'s biplane (the same channels,
    // computed by `crlb::compute` with one PSF model per channel).
    let p = params(
        &[2.0, 3.0],
        &[3000.0, 7700.0],
        (-10000.0, 10000.0, 2500.0),
        None,
    );
    let r = sweep(&pupil(3.0), &p).unwrap();
    let crlb = current_setup(&pupil(3.0), [-3850.0, 3850.0], &p).unwrap();
    let q = &r.points[3];
    assert_eq!((q.alpha_waves, q.separation_nm), (3.0, 7700.0));
    // One model over the grid's defocus range vs one per channel: here both plan the same periodic domain, so
    // the pupil sampling and hence the numbers are the same; only the summation order could differ.
    for (i, z) in r.z_nm.iter().enumerate() {
        for (a, b) in [
            (q.sigma_x_nm[i], crlb.sigma_x_nm[i]),
            (q.sigma_y_nm[i], crlb.sigma_y_nm[i]),
            (q.sigma_z_nm[i], crlb.sigma_z_nm[i]),
        ] {
            let (a, b) = (a.unwrap(), b.unwrap());
            println!(
                "z {z}: sweep {a:.4} crlb {b:.4} ({:+.3} %)",
                100.0 * (a / b - 1.0)
            );
            assert!((a / b - 1.0).abs() < 1e-9, "z {z}: sweep {a} vs crlb {b}");
        }
    }
    let (a, b) = (q.mean.sigma_z_nm.unwrap(), crlb.mean.sigma_z_nm.unwrap());
    assert!((a / b - 1.0).abs() < 1e-9, "mean σz {a} vs {b}");
}

#[test]
fn responsivity_follows_the_quadratic_shift_law() {
    // Thesis Eq. 2.16: each channel's image moves by λW²/(3αNA) per axis along the mask diagonal, W = c·d, so
    // the disparity t(z − δ/2) − t(z + δ/2) is −2λc²δz/(3αNA) per axis: ∝ δ/α, and √2 times that along the
    // diagonal. The measured correlation shifts follow it within 5 % at these mild defocus values.
    let mut p = params(
        &[2.0, 4.0],
        &[4000.0, 8000.0],
        (-6000.0, 6000.0, 1000.0),
        None,
    );
    p.sigma_z_limit_nm = 1e6;
    let r = sweep(&pupil(3.0), &p).unwrap();
    let c = crate::instrument::psf::effective_defocus_coefficient(0.5, 1.0, 532.0);
    for q in &r.points {
        let law = 2.0 * 532.0 * c * c * q.separation_nm / (3.0 * q.alpha_waves * 0.5) * 2f64.sqrt();
        let got = q.responsivity.expect("responsivity");
        println!(
            "α {} δ {}: responsivity {got:.5}, law {law:.5}",
            q.alpha_waves, q.separation_nm
        );
        assert!(
            (got / law - 1.0).abs() < 0.05,
            "α {} δ {}: {got} vs law {law}",
            q.alpha_waves,
            q.separation_nm
        );
        // Disparity grows monotonically through the whole ±6 µm for these gentle designs.
        let d = &q.disparity_nm;
        let sign = (d[d.len() - 1] - d[0]).signum();
        assert!(d.windows(2).all(|w| (w[1] - w[0]) * sign > 0.0), "{d:?}");
        assert_eq!(q.usable_range_nm, Some([-6000.0, 6000.0]));
    }
    // Twice δ, twice the responsivity; twice α, half.
    let resp = |i: usize| r.points[i].responsivity.unwrap();
    assert!(
        (resp(1) / resp(0) / 2.0 - 1.0).abs() < 0.03,
        "{} {}",
        resp(0),
        resp(1)
    );
    assert!(
        (resp(0) / resp(2) / 2.0 - 1.0).abs() < 0.05,
        "{} {}",
        resp(0),
        resp(2)
    );
}

#[test]
fn usable_range_pareto_and_slope_on_synthetic_curves() {
    let zs = [0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
    let sz = [
        Some(50.0),
        Some(60.0),
        None,
        Some(10.0),
        Some(20.0),
        Some(30.0),
        Some(200.0),
    ];
    let disp = [0.0, 1.0, 2.0, 3.0, 4.0, 3.5, 6.0];
    // Depth 2 has no bound, depth 6 is above the limit, 4 → 5 is not monotonic: the longest run is 0 … 1
    // and 3 … 4 (equal length: the first one stays).
    assert_eq!(
        usable_range(&zs, &sz, &disp, Some(1.0), 100.0),
        Some([0.0, 1.0])
    );
    let sz = [Some(5.0); 7];
    assert_eq!(
        usable_range(&zs, &sz, &disp, Some(1.0), 100.0),
        Some([0.0, 4.0])
    );
    // A falling disparity with a negative slope is monotonic too.
    let fall: Vec<f64> = disp.iter().map(|v| -v).collect();
    assert_eq!(
        usable_range(&zs, &sz, &fall, Some(-1.0), 100.0),
        Some([0.0, 4.0])
    );
    assert_eq!(usable_range(&zs, &sz, &disp, Some(1.0), 1.0), None);
    let slope = ls_slope(&zs, &zs.map(|z| 3.0 * z - 1.0)).unwrap();
    assert!((slope - 3.0).abs() < 1e-12);
    assert_eq!(ls_slope(&zs[..1], &[1.0]), None);

    let mk = |z: f64, xy: f64, complete: bool| DesignPoint {
        alpha_waves: 1.0,
        separation_nm: 1.0,
        sigma_x_nm: vec![],
        sigma_y_nm: vec![],
        sigma_z_nm: vec![],
        mean: CrlbMean {
            sigma_x_nm: Some(xy),
            sigma_y_nm: Some(xy),
            sigma_z_nm: Some(z),
        },
        mean_sigma_xy_nm: Some(xy),
        disparity_nm: vec![],
        responsivity: None,
        usable_range_nm: None,
        complete,
    };
    // (σz, σxy): 1 dominates 3; 4 is incomplete; the front is 0 (best σz), 1, 2 (best σxy).
    let pts = [
        mk(10.0, 30.0, true),
        mk(20.0, 20.0, true),
        mk(40.0, 10.0, true),
        mk(30.0, 25.0, true),
        mk(5.0, 5.0, false),
    ];
    assert_eq!(pareto_front(&pts), vec![0, 1, 2]);
}

#[test]
fn invalid_grids_are_errors() {
    let ok = params(&[3.0], &[7700.0], (0.0, 0.0, 1000.0), None);
    for change in [
        |p: &mut DesignParams| p.alphas_waves.clear(),
        |p: &mut DesignParams| p.separations_nm = vec![-1.0],
        |p: &mut DesignParams| p.alphas_waves = vec![f64::NAN],
        |p: &mut DesignParams| p.sigma_z_limit_nm = 0.0,
        |p: &mut DesignParams| p.photons = 0.0,
        |p: &mut DesignParams| p.roi_px = Some(0),
        |p: &mut DesignParams| p.separations_nm = vec![1.0; MAX_SEPARATIONS + 1],
        // 100,001 depths × 2 off-grid defocus values each: too many distinct values.
        |p: &mut DesignParams| {
            p.z_max_nm = 100_000.0;
            p.z_step_nm = 1.0;
            p.separations_nm = vec![0.3];
        },
    ] {
        let mut p = ok.clone();
        change(&mut p);
        assert!(sweep(&pupil(3.0), &p).is_err(), "{p:?}");
    }
}

/// Independent bound (agrees within ≈ 1 %: the two pupil discretisations differ): the PSF by a direct (non-FFT) Fourier sum over a hard-edged pupil sampled on its own
/// grid, pixel integration by 8 × 8 sub-samples per pixel, derivatives by central differences of that PSF,
/// the Poisson Fisher matrix of each channel summed and inverted as a 3 × 3 matrix.
struct Brute {
    /// Pupil samples (kx, ky in cycles/nm, u, v normalised).
    k: Vec<f64>,
    na: f64,
    lambda: f64,
    pixel: f64,
}

const NK: usize = 100;
const OS: usize = 8;

impl Brute {
    fn new() -> Self {
        let (na, lambda) = (0.5, 532.0);
        let kna = na / lambda;
        let dk = 2.0 * kna / NK as f64;
        let k = (0..NK)
            .map(|i| (i as f64 + 0.5 - NK as f64 / 2.0) * dk)
            .collect();
        Brute {
            k,
            na,
            lambda,
            pixel: 162.5,
        }
    }

    /// Pupil coefficients `A[j][i]` (ky index j, kx index i) at defocus `d` nm for mask strength `alpha`.
    fn pupil(&self, alpha: f64, d: f64) -> Vec<Complex64> {
        let kna = self.na / self.lambda;
        let kn = 1.0 / self.lambda;
        let mut a = vec![Complex64::default(); NK * NK];
        for (j, &ky) in self.k.iter().enumerate() {
            for (i, &kx) in self.k.iter().enumerate() {
                if kx * kx + ky * ky > kna * kna {
                    continue;
                }
                let (u, v) = (kx / kna, ky / kna);
                let kz = (kn * kn - kx * kx - ky * ky).sqrt() - kn;
                a[j * NK + i] = Complex64::from_polar(
                    1.0,
                    2.0 * PI * (alpha * (u * u * u + v * v * v) + d * kz),
                );
            }
        }
        a
    }

    /// Fraction of the photons of an emitter at (xe, ye) nm in each pixel of the `w × w` window whose first
    /// pixel is (x0, y0) (pixel c covers [c·p, (c+1)·p)); row-major.
    fn image(&self, a: &[Complex64], xe: f64, ye: f64, x0: i64, y0: i64, w: usize) -> Vec<f64> {
        let n = w * OS;
        let p = self.pixel;
        let pos = |c0: i64, e: f64| -> Vec<f64> {
            (0..n)
                .map(|s| (c0 as f64 + (s as f64 + 0.5) / OS as f64) * p - e)
                .collect()
        };
        let (xs, ys) = (pos(x0, xe), pos(y0, ye));
        let ramp = |pts: &[f64]| -> Vec<Complex64> {
            let mut r = vec![Complex64::default(); NK * n];
            for (i, &k) in self.k.iter().enumerate() {
                for (s, &x) in pts.iter().enumerate() {
                    r[i * n + s] = Complex64::from_polar(1.0, 2.0 * PI * k * x);
                }
            }
            r
        };
        let (ex, ey) = (ramp(&xs), ramp(&ys));
        // B[j][s] = Σ_i A[j][i]·e^{2πi kx_i x_s}; E[t][s] = Σ_j e^{2πi ky_j y_t}·B[j][s].
        let mut bm = vec![Complex64::default(); NK * n];
        for j in 0..NK {
            for i in 0..NK {
                let c = a[j * NK + i];
                if c == Complex64::default() {
                    continue;
                }
                let row = &ex[i * n..(i + 1) * n];
                for (b, e) in bm[j * n..(j + 1) * n].iter_mut().zip(row) {
                    *b += c * e;
                }
            }
        }
        let energy: f64 = a.iter().map(|c| c.norm_sqr()).sum();
        let dk = self.k[1] - self.k[0];
        // ∫ over one period of |E|² = Σ|A|²/dk²: unit energy; each sub-sample stands for (p/OS)².
        let scale = dk * dk / energy * (p / OS as f64).powi(2);
        let mut out = vec![0.0; w * w];
        let mut e = vec![Complex64::default(); n];
        for t in 0..n {
            e.iter_mut().for_each(|v| *v = Complex64::default());
            for j in 0..NK {
                let f = ey[j * n + t];
                for (v, b) in e.iter_mut().zip(&bm[j * n..(j + 1) * n]) {
                    *v += f * b;
                }
            }
            let r = t / OS;
            for (s, v) in e.iter().enumerate() {
                out[r * w + s / OS] += v.norm_sqr() * scale;
            }
        }
        out
    }

    /// Fisher matrix (x, y, z) of one channel: emitter at defocus `d`, `nc` photons, background `bg`, on the
    /// 31 px window centred on the brightest pixel of its image (as `ckm crlb --roi-px 31`).
    fn channel_fisher(&self, alpha: f64, d: f64, nc: f64, bg: f64) -> Matrix3<f64> {
        let p = self.pixel;
        let (xe, ye) = (0.5 * p, 0.5 * p);
        let a = self.pupil(alpha, d);
        let search = 48usize;
        let half_s = (search / 2) as i64;
        let img = self.image(&a, xe, ye, -half_s, -half_s, search);
        let mut best = (0usize, f64::NEG_INFINITY);
        for (i, &v) in img.iter().enumerate() {
            if v > best.1 {
                best = (i, v);
            }
        }
        let (col, row) = (
            (best.0 % search) as i64 - half_s,
            (best.0 / search) as i64 - half_s,
        );
        let w = 31usize;
        let (x0, y0) = (col - 15, row - 15);
        let f0 = self.image(&a, xe, ye, x0, y0, w);
        let (h, hz) = (1.0, 2.0);
        let diff = |plus: Vec<f64>, minus: Vec<f64>, step: f64| -> Vec<f64> {
            plus.iter()
                .zip(&minus)
                .map(|(a, b)| nc * (a - b) / (2.0 * step))
                .collect()
        };
        let dx = diff(
            self.image(&a, xe + h, ye, x0, y0, w),
            self.image(&a, xe - h, ye, x0, y0, w),
            h,
        );
        let dy = diff(
            self.image(&a, xe, ye + h, x0, y0, w),
            self.image(&a, xe, ye - h, x0, y0, w),
            h,
        );
        let dz = diff(
            self.image(&self.pupil(alpha, d + hz), xe, ye, x0, y0, w),
            self.image(&self.pupil(alpha, d - hz), xe, ye, x0, y0, w),
            hz,
        );
        let mut m = Matrix3::zeros();
        for k in 0..w * w {
            let nu = nc * f0[k] + bg;
            let g = [dx[k], dy[k], dz[k]];
            for i in 0..3 {
                for j in 0..3 {
                    m[(i, j)] += g[i] * g[j] / nu;
                }
            }
        }
        m
    }
}

#[test]
fn grid_points_match_a_brute_force_fisher_matrix() {
    let p = params(
        &[3.0, 5.0],
        &[7700.0, 12000.0],
        (-6000.0, 2000.0, 8000.0),
        Some(31),
    );
    let r = sweep(&pupil(3.0), &p).unwrap();
    let brute = Brute::new();
    // (α, δ, depth index): (3, 7.7 µm, +2 µm) and (5, 12 µm, −6 µm).
    for (ia, id, iz) in [(0usize, 0usize, 1usize), (1, 1, 0)] {
        let q = &r.points[ia * 2 + id];
        let (alpha, sep, z) = (q.alpha_waves, q.separation_nm, r.z_nm[iz]);
        let f = brute.channel_fisher(alpha, z + sep / 2.0, 2000.0, 5.0)
            + brute.channel_fisher(alpha, z - sep / 2.0, 2000.0, 5.0);
        let inv = f.try_inverse().expect("invertible");
        let want = [inv[(0, 0)].sqrt(), inv[(1, 1)].sqrt(), inv[(2, 2)].sqrt()];
        let got = [q.sigma_x_nm[iz], q.sigma_y_nm[iz], q.sigma_z_nm[iz]].map(|v| v.expect("bound"));
        println!("α {alpha} δ {sep} z {z}: sweep {got:?}, brute force {want:?}");
        for k in 0..3 {
            assert!(
                (got[k] / want[k] - 1.0).abs() < 0.015,
                "α {alpha} δ {sep} z {z} axis {k}: sweep {got:?} vs brute force {want:?}"
            );
        }
    }
}

/// Main-lobe position (nm, lab axes) and peak intensity of the PSF of the cubic pupil (mask angle 0, 0.5 NA,
/// air, 532 nm) decentred by `shift` pupil radii at defocus `d` nm: the field by a direct Fourier sum over a
/// hard-edged pupil on its own 80 × 80 grid, the intensity's maximum over one period on a 100 nm grid, then
/// on a 10 nm grid about it, refined by a parabola per axis. A translation measured without the correlation
/// or the PSF model of the sweep.
fn lobe(alpha: f64, shift: (f64, f64), d: f64) -> ((f64, f64), f64) {
    let (na, lambda) = (0.5, 532.0);
    let (kna, kn) = (na / lambda, 1.0 / lambda);
    let nk = 80;
    let dk = 2.0 * kna / nk as f64;
    let axis = |c: f64| -> Vec<f64> {
        (0..nk)
            .map(|i| c * kna + (i as f64 + 0.5 - nk as f64 / 2.0) * dk)
            .collect()
    };
    let (kxs, kys) = (axis(shift.0), axis(shift.1));
    let mut a = vec![Complex64::default(); nk * nk];
    for (j, &ky) in kys.iter().enumerate() {
        for (i, &kx) in kxs.iter().enumerate() {
            let (u, v) = (kx / kna, ky / kna);
            if (u - shift.0).powi(2) + (v - shift.1).powi(2) > 1.0 {
                continue;
            }
            let kz = (kn * kn - kx * kx - ky * ky).sqrt() - kn;
            a[j * nk + i] =
                Complex64::from_polar(1.0, 2.0 * PI * (alpha * (u * u * u + v * v * v) + d * kz));
        }
    }
    let intensity = |xs: &[f64], ys: &[f64]| -> Vec<f64> {
        // B[j][s] = Σ_i A[j][i]·e^{2πi kx_i x_s}; E[t][s] = Σ_j e^{2πi ky_j y_t}·B[j][s].
        let nx = xs.len();
        let ex: Vec<Complex64> = kxs
            .iter()
            .flat_map(|&kx| {
                xs.iter()
                    .map(move |&x| Complex64::from_polar(1.0, 2.0 * PI * kx * x))
            })
            .collect();
        let mut bm = vec![Complex64::default(); nk * nx];
        for j in 0..nk {
            for i in 0..nk {
                let c = a[j * nk + i];
                if c == Complex64::default() {
                    continue;
                }
                for (b, e) in bm[j * nx..(j + 1) * nx]
                    .iter_mut()
                    .zip(&ex[i * nx..(i + 1) * nx])
                {
                    *b += c * e;
                }
            }
        }
        let mut out = vec![0.0; xs.len() * ys.len()];
        let mut e = vec![Complex64::default(); xs.len()];
        for (t, &y) in ys.iter().enumerate() {
            e.fill(Complex64::default());
            for (j, &ky) in kys.iter().enumerate() {
                let f = Complex64::from_polar(1.0, 2.0 * PI * ky * y);
                for (v, b) in e.iter_mut().zip(&bm[j * xs.len()..(j + 1) * xs.len()]) {
                    *v += f * b;
                }
            }
            for (o, v) in out[t * xs.len()..(t + 1) * xs.len()].iter_mut().zip(&e) {
                *o = v.norm_sqr();
            }
        }
        out
    };
    let argmax = |v: &[f64]| {
        v.iter().enumerate().fold(
            (0, f64::NEG_INFINITY),
            |b, (i, &x)| if x > b.1 { (i, x) } else { b },
        )
    };
    // One period of the sampled pupil is 1/dk ≈ 42.6 µm: the whole PSF.
    let period = 1.0 / dk;
    let coarse: Vec<f64> = (0..(period / 100.0) as usize)
        .map(|i| -0.5 * period + 100.0 * i as f64)
        .collect();
    let img = intensity(&coarse, &coarse);
    let (k, _) = argmax(&img);
    let (cx, cy) = (coarse[k % coarse.len()], coarse[k / coarse.len()]);
    let fine = |c: f64| -> Vec<f64> { (-15..=15).map(|i| c + 10.0 * i as f64).collect() };
    let (fx, fy) = (fine(cx), fine(cy));
    let img = intensity(&fx, &fy);
    let (k, peak) = argmax(&img);
    let (ix, iy) = ((k % 31).clamp(1, 29), (k / 31).clamp(1, 29));
    let vertex = |m: f64, c: f64, p: f64| {
        let den = m - 2.0 * c + p;
        if den < 0.0 {
            0.5 * (m - p) / den
        } else {
            0.0
        }
    };
    let at = |i: usize, j: usize| img[j * 31 + i];
    let x = fx[ix] + 10.0 * vertex(at(ix - 1, iy), at(ix, iy), at(ix + 1, iy));
    let y = fy[iy] + 10.0 * vertex(at(ix, iy - 1), at(ix, iy), at(ix, iy + 1));
    ((x, y), peak)
}

#[test]
fn shifted_aperture_disparity_follows_the_main_lobes() {
    // The default decentre (0.52 radii along the mask diagonal), α = 3, δ = 7.7 µm, depths about the
    // compensated defocus (12 µm), where the shifted aperture is used (thesis Table 2.1: +2 … +32 µm).
    for (shift, z0) in [(0.52, 9000.0)] {
        let mut p = params(&[3.0], &[7700.0], (z0, z0 + 8000.0, 1000.0), None);
        p.aperture = Aperture::Shifted {
            shift,
            angle_rad: PI / 4.0,
        };
        p.sigma_z_limit_nm = 1e6;
        let r = sweep(&pupil(3.0), &p).unwrap();
        let q = &r.points[0];
        let d_ref = r.reference_defocus_nm[0];
        let t = shift * std::f64::consts::FRAC_1_SQRT_2;
        // The reference is more compact than the PSF at the channel's focal plane (d = 0, where the fold of
        // the rays lies off the aperture's centre): its main lobe is brighter.
        let [at_ref, at_0] = [d_ref, 0.0].map(|d| lobe(3.0, (t, t), d).1);
        println!(
            "shift {shift:.3}: reference {d_ref:.0} nm; peak there {at_ref:.4e}, at 0 {at_0:.4e}"
        );
        assert!(at_ref > 1.1 * at_0, "shift {shift}");
        // Disparity of the main lobes (channel 2 at z − δ/2 minus channel 1 at z + δ/2, along the diagonal).
        let diag = std::f64::consts::FRAC_1_SQRT_2;
        let brute: Vec<f64> = r
            .z_nm
            .iter()
            .map(|&z| {
                let p2 = lobe(3.0, (t, t), z - 3850.0).0;
                let p1 = lobe(3.0, (t, t), z + 3850.0).0;
                (p2.0 - p1.0) * diag + (p2.1 - p1.1) * diag
            })
            .collect();
        for (i, z) in r.z_nm.iter().enumerate() {
            println!(
                "  z {z}: sweep disparity {:.1} nm, main lobes {:.1} nm",
                q.disparity_nm[i], brute[i]
            );
        }
        assert!(at_ref > 1.1 * at_0, "shift {shift}");
        let slope = ls_slope(&r.z_nm, &brute).unwrap().abs();
        let got = q.responsivity.expect("responsivity");
        println!("  responsivity: sweep {got:.5}, main lobes {slope:.5}");
        // The brightest lobe jumps by ±200–400 nm at some depths: 10 % on the slope over 8 µm.
        assert!(
            (got / slope - 1.0).abs() < 0.1,
            "shift {shift}: responsivity {got} vs main lobes {slope}"
        );
        // The values agree too (the reference cancels in the disparity), up to the lobe peaks' scatter.
        let offset = q
            .disparity_nm
            .iter()
            .zip(&brute)
            .map(|(a, b)| a - b)
            .sum::<f64>()
            / brute.len() as f64;
        assert!(
            offset.abs() < 150.0,
            "shift {shift}: mean offset {offset} nm"
        );
    }
}
