//! Tests of the spline PSF: interpolation, cleaning, run masks, derivatives against finite differences.

use super::build::{clean_plane, interpolate_line};
use super::*;

#[test]
fn line_interpolation_passes_through_samples_and_is_natural() {
    let f: Vec<f64> = (0..9)
        .map(|i| ((i as f64) * 0.7).sin() + 0.1 * i as f64)
        .collect();
    let mut c = vec![0.0; 11];
    let mut w = vec![0.0; 9];
    interpolate_line(&f, &mut c, &mut w);
    for i in 0..9 {
        let v = (c[i] + 4.0 * c[i + 1] + c[i + 2]) / 6.0;
        assert!((v - f[i]).abs() < 1e-12, "sample {i}: {v} vs {}", f[i]);
    }
    assert!((c[0] - 2.0 * c[1] + c[2]).abs() < 1e-12);
    assert!((c[8] - 2.0 * c[9] + c[10]).abs() < 1e-12);
}

#[test]
fn reproduces_a_bilinear_field_and_zeroes_a_noise_free_pedestal() {
    // The natural spline reproduces linear functions exactly; planes are renormalised to unit sum, so
    // use a field that does not change with z and compare with it normalised.
    let (nx, ny, nz) = (7, 6, 5);
    let g = |u: f64, v: f64| 2.0 + 0.3 * u - 0.2 * v + 0.01 * u * v;
    let sum: f64 = (0..ny)
        .flat_map(|r| (0..nx).map(move |c| g(c as f64, r as f64)))
        .sum();
    let planes: Vec<Array2<f32>> = (0..nz)
        .map(|_| Array2::from_shape_fn((ny, nx), |(r, c)| (g(c as f64, r as f64) / sum) as f32))
        .collect();
    let z: Vec<f64> = (0..nz).map(|k| -100.0 + 50.0 * k as f64).collect();
    let s = SplinePsf::build(&planes, &z, (0.5, 0.5), 0.0).unwrap();
    // Offsets: sample (c, r) is at Δ = c + 0.5 − ox = c.
    for &(u, v, w) in &[
        (1.3, 2.7, 1.5),
        (0.0, 0.0, 0.0),
        (5.9, 4.2, 3.99),
        (3.0, 3.0, 2.0),
    ] {
        let got = s.value(u, v, -100.0 + 50.0 * w);
        let want = g(u, v) / sum;
        assert!((got - want).abs() < 1e-6, "{u},{v},{w}: {got} vs {want}");
    }
    assert_eq!(s.value(-0.5, 1.0, 0.0), 0.0);
    assert_eq!(s.value(6.5, 1.0, 0.0), 0.0);
    // A noise-free plane with a negative pedestal: the pedestal goes, the spot keeps its shape.
    let mut p: Vec<f64> = (0..400)
        .map(|i| if i < 40 { 0.02 } else { -1e-4 })
        .collect();
    clean_plane(&mut p, 20, 20);
    assert!(p[100].abs() < 1e-12 && (p.iter().sum::<f64>() - 1.0).abs() < 1e-12);
    assert!((p[0] - 0.025).abs() < 1e-9, "{}", p[0]);
}

#[test]
fn cleaned_planes_keep_the_spot_and_drop_noise_and_pedestal() {
    use rand::SeedableRng;
    use rand_distr::{Distribution, Normal};
    // A 95² unit-sum Gaussian spot (σ 3 px) with the noise of a few averaged 10⁶-photon beads and a
    // pedestal of either sign. Clipping the noise (the previous rule: 5th percentile as pedestal, negatives
    // at 0) scaled the spot by 1 / (1 + 95² · ≈ 2σ) ≈ 0.96 here.
    let n = 95;
    let truth: Vec<f64> = (0..n * n)
        .map(|i| {
            let (r, c) = ((i / n) as f64 - 40.3, (i % n) as f64 - 51.6);
            (-(r * r + c * c) / 18.0).exp() / (18.0 * std::f64::consts::PI)
        })
        .collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let noise = Normal::new(0.0, 2e-6).unwrap();
    for ped in [-3e-6, 0.0, 3e-6] {
        let mut p: Vec<f64> = truth
            .iter()
            .map(|&t| t + ped + noise.sample(&mut rng))
            .collect();
        clean_plane(&mut p, n, n);
        assert!((p.iter().sum::<f64>() - 1.0).abs() < 1e-9);
        let core =
            |v: &[f64]| -> f64 { (0..n * n).filter(|&i| truth[i] > 1e-4).map(|i| v[i]).sum() };
        let ratio = core(&p) / core(&truth);
        assert!(
            (ratio - 1.0).abs() < 0.005,
            "pedestal {ped}: core ratio {ratio}"
        );
        let far = (0..n * n)
            .filter(|&i| truth[i] < 1e-9)
            .map(|i| p[i].abs())
            .sum::<f64>();
        assert!(far < 2e-3, "pedestal {ped}: far field keeps {far}");
    }
}

#[test]
fn run_masks_give_the_window_values_of_their_pixels() {
    let (nx, ny, nz) = (11, 9, 6);
    let planes: Vec<Array2<f32>> = (0..nz)
        .map(|k| {
            Array2::from_shape_fn((ny, nx), |(r, c)| {
                let (dx, dy) = (c as f64 - 5.0 - 0.3 * k as f64, r as f64 - 4.0);
                (-(dx * dx + 0.7 * dy * dy) / (2.0 * (1.2 + 0.1 * k as f64))).exp() as f32
            })
        })
        .collect();
    let z: Vec<f64> = (0..nz).map(|k| 100.0 * k as f64).collect();
    let s = SplinePsf::build(&planes, &z, (4.5, 5.5), 0.0).unwrap();
    let mut sc = SplineScratch::default();
    let (x, y, zz) = (5.37, 4.21, 230.0);
    for (col0, row0, w, h) in [(0i64, 0i64, 9usize, 7usize), (-3, 2, 10, 9)] {
        let mut full = PsfWindow::default();
        s.eval_window(x, y, zz, col0, row0, w, h, &mut full, &mut sc);
        // Runs covering the window: identical values.
        let mut runs = Vec::new();
        full_runs(w, h, &mut runs);
        let mut o = PsfWindow::default();
        s.eval_runs_inline::<true>(x, y, zz, col0, row0, w, h, &runs, &mut o, &mut sc);
        assert_eq!(
            (&o.v, &o.dx, &o.dy, &o.dz),
            (&full.v, &full.dx, &full.dy, &full.dz)
        );
        // A sparse mask (several runs per row, rows skipped), into buffers holding other values.
        let runs = vec![
            Run {
                row: 0,
                c0: 1,
                c1: 3,
            },
            Run {
                row: 0,
                c0: 6,
                c1: 7,
            },
            Run {
                row: 2,
                c0: 0,
                c1: w as u32,
            },
            Run {
                row: 3,
                c0: 2,
                c1: 5,
            },
            Run {
                row: (h - 1) as u32,
                c0: 4,
                c1: w as u32,
            },
        ];
        let n: usize = runs.iter().map(|r| r.len()).sum();
        for derivs in [true, false] {
            let mut o = PsfWindow {
                v: vec![9.0; n],
                dx: vec![9.0; n],
                dy: vec![9.0; n],
                dz: vec![9.0; n],
            };
            if derivs {
                s.eval_runs_inline::<true>(x, y, zz, col0, row0, w, h, &runs, &mut o, &mut sc);
            } else {
                s.eval_runs_inline::<false>(x, y, zz, col0, row0, w, h, &runs, &mut o, &mut sc);
            }
            let mut k = 0;
            for r in &runs {
                for c in r.c0..r.c1 {
                    let i = r.row as usize * w + c as usize;
                    assert_eq!(o.v[k], full.v[i], "{col0} {row0}: pixel ({}, {c})", r.row);
                    if derivs {
                        assert_eq!(
                            (o.dx[k], o.dy[k], o.dz[k]),
                            (full.dx[i], full.dy[i], full.dz[i])
                        );
                    }
                    k += 1;
                }
            }
            assert_eq!(o.v.len(), n);
            if !derivs {
                // The public values-only entry (the AVX2 instance on CPUs that have it) agrees.
                let mut p = PsfWindow {
                    v: vec![7.0; n + 3],
                    ..PsfWindow::default()
                };
                s.eval_values_runs(x, y, zz, col0, row0, w, h, &runs, &mut p, &mut sc);
                assert_eq!(p.v, o.v, "{col0} {row0}: eval_values_runs");
            }
        }
    }
}

#[test]
fn derivatives_match_finite_differences() {
    let (nx, ny, nz) = (9, 9, 7);
    let planes: Vec<Array2<f32>> = (0..nz)
        .map(|k| {
            Array2::from_shape_fn((ny, nx), |(r, c)| {
                let (dx, dy) = (c as f64 - 4.0 - 0.2 * k as f64, r as f64 - 4.0);
                (-(dx * dx + dy * dy) / (2.0 * (1.0 + 0.1 * k as f64))).exp() as f32
            })
        })
        .collect();
    let z: Vec<f64> = (0..nz).map(|k| 100.0 * k as f64).collect();
    let s = SplinePsf::build(&planes, &z, (4.5, 4.5), 0.0).unwrap();
    let mut out = PsfWindow::default();
    let mut sc = SplineScratch::default();
    let (x, y, zz) = (3.37, 4.81, 270.0);
    s.eval_window(x, y, zz, 0, 0, 7, 7, &mut out, &mut sc);
    // The value-only evaluation gives the same values, also on a window reaching outside the box.
    let mut vo = PsfWindow::default();
    s.eval_values(x, y, zz, 0, 0, 7, 7, &mut vo, &mut sc);
    assert_eq!(vo.v, out.v);
    // Columns 0 and 1 of this window lie left of the sampled box (u = c − 1.87): zero even in a buffer
    // that held other values.
    let (mut a, mut b) = (PsfWindow::default(), PsfWindow::default());
    b.v = vec![7.0; 81];
    s.eval_window(x, y, zz, -3, 2, 9, 9, &mut a, &mut sc);
    s.eval_values(x, y, zz, -3, 2, 9, 9, &mut b, &mut sc);
    assert_eq!(a.v, b.v);
    assert!((0..9).all(|r| a.v[9 * r] == 0.0 && a.v[9 * r + 1] == 0.0));
    assert!(a.v.iter().any(|&v| v > 0.0));
    let val = |x: f64, y: f64, z: f64, i: usize| {
        let mut o = PsfWindow::default();
        let mut sc = SplineScratch::default();
        s.eval_window(x, y, z, 0, 0, 7, 7, &mut o, &mut sc);
        f64::from(o.v[i])
    };
    // The evaluation rounds to f32 (≈ 6e-8 of values ≤ 1): steps of 3e-3 px and 1 nm keep the
    // difference quotients' rounding error below 2e-5 and 6e-8 and their truncation error below 2e-6
    // (a wrong sign or scale of a derivative misses by orders of magnitude more).
    let mut checked = 0;
    for i in 0..49 {
        let h = 3e-3;
        let fx = (val(x + h, y, zz, i) - val(x - h, y, zz, i)) / (2.0 * h);
        let fy = (val(x, y + h, zz, i) - val(x, y - h, zz, i)) / (2.0 * h);
        let fz = (val(x, y, zz + 1.0, i) - val(x, y, zz - 1.0, i)) / 2.0;
        assert!(
            (fx - f64::from(out.dx[i])).abs() < 5e-5,
            "dx {i}: {fx} vs {}",
            out.dx[i]
        );
        assert!(
            (fy - f64::from(out.dy[i])).abs() < 5e-5,
            "dy {i}: {fy} vs {}",
            out.dy[i]
        );
        assert!(
            (fz - f64::from(out.dz[i])).abs() < 3e-7,
            "dz {i}: {fz} vs {}",
            out.dz[i]
        );
        if out.v[i] > 1e-3 {
            checked += 1;
        }
    }
    assert!(checked > 10);
}

#[test]
fn planes_built_with_window_energies_sum_to_them() {
    // A Gaussian spot moving along z; plane k must sum to energy[k] at the sample depths, and an energy of 1
    // reproduces the unit-sum build.
    let (n, nz) = (21usize, 6usize);
    let planes: Vec<Array2<f32>> = (0..nz)
        .map(|k| {
            let (x0, y0) = (10.0 + 0.3 * k as f64, 9.5);
            let a = Array2::from_shape_fn((n, n), |(r, c)| {
                let (dx, dy) = (c as f64 + 0.5 - x0, r as f64 + 0.5 - y0);
                (-(dx * dx + dy * dy) / 8.0).exp()
            });
            let s = a.sum();
            a.mapv(|v| (v / s) as f32)
        })
        .collect();
    let z: Vec<f64> = (0..nz).map(|k| 100.0 * k as f64).collect();
    let energy: Vec<f64> = (0..nz).map(|k| 0.95 - 0.05 * k as f64).collect();
    let unit = SplinePsf::build(&planes, &z, (10.5, 10.5), 0.0).unwrap();
    let scaled =
        SplinePsf::build_with_energy(&planes, &z, (10.5, 10.5), 0.0, Some(&energy)).unwrap();
    let sum = |s: &SplinePsf, zk: f64| -> f64 {
        let mut total = 0.0;
        for r in 0..n {
            for c in 0..n {
                // Sample (c, r) sits at Δ = index + ½ − origin.
                total += s.value(c as f64 - 10.0, r as f64 - 10.0, zk);
            }
        }
        total
    };
    for k in 0..nz {
        let (u, e) = (sum(&unit, z[k]), sum(&scaled, z[k]));
        assert!((u - 1.0).abs() < 1e-5, "plane {k}: unit sum {u}");
        assert!(
            (e - energy[k]).abs() < 1e-5,
            "plane {k}: {e} vs {}",
            energy[k]
        );
    }
    assert!(
        SplinePsf::build_with_energy(&planes, &z, (10.5, 10.5), 0.0, Some(&energy[..3])).is_err()
    );
    let bad = vec![1.5; nz];
    assert!(SplinePsf::build_with_energy(&planes, &z, (10.5, 10.5), 0.0, Some(&bad)).is_err());
}
