//! Unit tests of the channel maps: exactness at the fiducials, degenerate input, slivers, inversion and
//! leave-one-out residuals.

use super::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

/// Ground-truth channel map: affine (0.5°, ×1.01, (3.2, −1.7) px) plus a smooth quadratic/cubic field.
fn truth(x: f64, y: f64) -> (f64, f64) {
    let a = Affine2::from_parts(0.5f64.to_radians(), 1.01, 0.0, 3.2, -1.7);
    let (u, v) = ((x - 128.0) / 128.0, (y - 128.0) / 128.0);
    // Conformal quadratic (z²) distortion, |δ| = 0.175·r² (r = 1 at the edge centres): 0.35 px at the
    // corners, ~0.13 px rms left over after the best affine fit.
    let dx = 0.175 * (u * u - v * v);
    let dy = 0.175 * (2.0 * u * v);
    let (px, py) = a.apply(x, y);
    (px + dx, py + dy)
}

fn fiducials(n: usize, seed: u64) -> Vec<(f64, f64)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| (rng.gen_range(0.0..256.0), rng.gen_range(0.0..256.0)))
        .collect()
}

fn rms(v: &[Option<f64>]) -> (f64, usize) {
    let s = summarize_loo(v);
    (s.rms, s.evaluated)
}

#[test]
fn distortion_amplitude_is_as_specified() {
    // Sanity check of the test field itself: non-affine part ~0.3 px.
    let a = Affine2::from_parts(0.5f64.to_radians(), 1.01, 0.0, 3.2, -1.7);
    let mut max: f64 = 0.0;
    for i in 0..=16 {
        for j in 0..=16 {
            let (x, y) = (i as f64 * 16.0, j as f64 * 16.0);
            let (tx, ty) = truth(x, y);
            let (ax, ay) = a.apply(x, y);
            max = max.max((tx - ax).hypot(ty - ay));
        }
    }
    assert!((0.25..0.4).contains(&max), "max distortion {max}");
}

#[test]
fn piecewise_beats_affine_in_leave_one_out() {
    let src = fiducials(80, 7);
    let dst: Vec<_> = src.iter().map(|&(x, y)| truth(x, y)).collect();
    let pw = PiecewiseAffine::leave_one_out_residuals(&src, &dst).unwrap();
    let af = PiecewiseAffine::affine_leave_one_out_residuals(&src, &dst).unwrap();
    let (pw_rms, n_in) = rms(&pw);
    // Compare on the same (interior) points.
    let af_in: Vec<Option<f64>> = af.iter().zip(&pw).map(|(a, p)| p.and(*a)).collect();
    let (af_rms, _) = rms(&af_in);
    let (af_all, n_all) = rms(&af);
    eprintln!("LOO: piecewise rms {pw_rms:.4} px over {n_in} interior points; affine rms {af_rms:.4} (interior), {af_all:.4} (all {n_all})");
    assert!(n_in >= 60, "too few interior points: {n_in}");
    assert!(pw_rms < 0.03, "piecewise LOO rms {pw_rms}");
    assert!(af_all > 0.1, "affine LOO rms {af_all}");
    assert!(
        af_rms > 5.0 * pw_rms,
        "affine {af_rms} vs piecewise {pw_rms} on the same points"
    );
    // Hull points are reported as None: the convex-hull vertices must be among them.
    let summary = summarize_loo(&pw);
    assert_eq!(summary.extrapolated.len(), 80 - n_in);
    let (xmin, _) = src
        .iter()
        .enumerate()
        .min_by(|a, b| a.1 .0.total_cmp(&b.1 .0))
        .unwrap();
    assert!(pw[xmin].is_none(), "leftmost point is a hull point");
}

#[test]
fn exact_at_vertices_and_inside_accuracy() {
    let src = fiducials(80, 11);
    let dst: Vec<_> = src.iter().map(|&(x, y)| truth(x, y)).collect();
    let m = PiecewiseAffine::fit(&src, &dst).unwrap();
    // Every vertex of a kept triangle maps exactly onto its destination.
    let mut used = vec![false; m.control_src().len()];
    for t in m.triangles() {
        for &i in t {
            used[i as usize] = true;
        }
    }
    let mut n_used = 0;
    for (i, &(x, y)) in m.control_src().iter().enumerate() {
        if used[i] {
            n_used += 1;
            let p = m.apply(x, y);
            assert!(p.inside);
            let d = m.control_dst()[i];
            assert!(
                (p.x - d.0).abs() < 1e-9 && (p.y - d.1).abs() < 1e-9,
                "vertex {i}"
            );
        }
    }
    assert!(n_used >= 70, "{n_used}");
    // Inside the triangles the map interpolates the true field closely (independent truth).
    let probe = fiducials(2000, 99);
    let mut worst: f64 = 0.0;
    let mut jac_worst: f64 = 0.0;
    let mut fd_mismatch = 0;
    let mut n_in = 0;
    for &(x, y) in &probe {
        let p = m.apply(x, y);
        if p.inside {
            n_in += 1;
            let (tx, ty) = truth(x, y);
            worst = worst.max((p.x - tx).hypot(p.y - ty));
            // The Jacobian is the local triangle's linear part: central differences agree except for
            // the rare probe within h of a triangle edge.
            let j = m.jacobian(x, y);
            let h = 1e-6;
            let (xp, xm) = (m.apply(x + h, y), m.apply(x - h, y));
            let (yp, ym) = (m.apply(x, y + h), m.apply(x, y - h));
            let fd = [
                [(xp.x - xm.x) / (2.0 * h), (yp.x - ym.x) / (2.0 * h)],
                [(xp.y - xm.y) / (2.0 * h), (yp.y - ym.y) / (2.0 * h)],
            ];
            let err = (0..4)
                .map(|k| (fd[k / 2][k % 2] - j[k / 2][k % 2]).abs())
                .fold(0.0, f64::max);
            if err > 1e-6 {
                fd_mismatch += 1;
            }
            // And it is close to the true Jacobian of the test field (distortion slope ≲ 0.006).
            let (ax, ay) = truth(x + 1e-3, y);
            let (bx, by) = truth(x, y + 1e-3);
            let jt = [
                [(ax - tx) / 1e-3, (bx - tx) / 1e-3],
                [(ay - ty) / 1e-3, (by - ty) / 1e-3],
            ];
            if (40.0..216.0).contains(&x) && (40.0..216.0).contains(&y) {
                let e = (0..4)
                    .map(|k| (jt[k / 2][k % 2] - j[k / 2][k % 2]).abs())
                    .fold(0.0, f64::max);
                jac_worst = jac_worst.max(e);
            }
        }
    }
    eprintln!("worst interp error {worst:.4} px, worst Jacobian error {jac_worst:.2e}, fd mismatches {fd_mismatch}");
    assert!(fd_mismatch * 100 < n_in, "{fd_mismatch} of {n_in}");
    assert!(jac_worst < 2e-3, "Jacobian error {jac_worst}");
    assert!(n_in > 1500, "{n_in}");
    assert!(worst < 0.06, "worst interpolation error {worst}");
}

#[test]
fn outside_hull_uses_affine() {
    let src = fiducials(80, 3);
    let dst: Vec<_> = src.iter().map(|&(x, y)| truth(x, y)).collect();
    let m = PiecewiseAffine::fit(&src, &dst).unwrap();
    let g = Affine2::fit(&src, &dst).unwrap();
    assert_eq!(*m.global(), g);
    for &(x, y) in &[
        (-50.0, -50.0),
        (300.0, 128.0),
        (128.0, 1e6),
        (f64::NAN, 3.0),
    ] {
        let p = m.apply(x, y);
        assert!(!p.inside, "({x}, {y})");
        let (gx, gy) = g.apply(x, y);
        assert!(p.x.to_bits() == gx.to_bits() || (p.x.is_nan() && gx.is_nan()));
        assert!(p.y.to_bits() == gy.to_bits() || (p.y.is_nan() && gy.is_nan()));
        let jac = m.jacobian(x, y);
        assert_eq!(jac, [[g.m[0][0], g.m[0][1]], [g.m[1][0], g.m[1][1]]]);
    }
    // The global affine of the test field is close to the true affine part (sanity of the fallback).
    let c = m.apply(128.0, 128.0);
    assert!(c.inside);
    let (tx, ty) = truth(128.0, 128.0);
    assert!((c.x - tx).hypot(c.y - ty) < 0.05);
}

#[test]
fn inverse_apply_round_trips() {
    let src = fiducials(80, 5);
    let dst: Vec<_> = src.iter().map(|&(x, y)| truth(x, y)).collect();
    let m = PiecewiseAffine::fit(&src, &dst).unwrap();
    let probe = fiducials(500, 6);
    let mut n_in = 0;
    for &(x, y) in &probe {
        let p = m.apply(x, y);
        let q = m.inverse_apply(p.x, p.y).unwrap();
        assert_eq!(p.inside, q.inside, "({x}, {y})");
        assert!(
            (q.x - x).abs() < 1e-8 && (q.y - y).abs() < 1e-8,
            "({x}, {y}) -> {q:?}"
        );
        n_in += p.inside as usize;
    }
    assert!(n_in > 300);
}

#[test]
fn serde_round_trip_gives_identical_mapping() {
    let src = fiducials(80, 8);
    let dst: Vec<_> = src.iter().map(|&(x, y)| truth(x, y)).collect();
    let m = PiecewiseAffine::fit(&src, &dst).unwrap();
    // Rebuilding from the parts is bit-exact.
    let rebuilt = PiecewiseAffine::from_parts(m.to_parts()).unwrap();
    let probe = fiducials(1000, 9);
    for &(x, y) in &probe {
        assert_eq!(m.apply(x, y), rebuilt.apply(x, y));
        assert_eq!(m.inverse_apply(x, y), rebuilt.inverse_apply(x, y));
    }
    // Through JSON: serde_json (without its `float_roundtrip` feature) may parse a float 1 ulp off, so
    // the mapping agrees to rounding level, with the same triangles and inside/outside decisions.
    let json = serde_json::to_string(&m).unwrap();
    let back: PiecewiseAffine = serde_json::from_str(&json).unwrap();
    assert_eq!(back.triangles(), m.triangles());
    for &(x, y) in &probe {
        let (p, q) = (m.apply(x, y), back.apply(x, y));
        assert_eq!(p.inside, q.inside);
        assert!(
            (p.x - q.x).abs() < 1e-10 && (p.y - q.y).abs() < 1e-10,
            "{p:?} {q:?}"
        );
    }
    // Invalid stored data is an error, not a panic.
    let mut parts = m.to_parts();
    parts.triangles.push([0, 1, u32::MAX]);
    assert!(matches!(
        PiecewiseAffine::from_parts(parts),
        Err(RegisterError::InvalidParts(_))
    ));
    let mut parts = m.to_parts();
    parts.triangles.push([0, 0, 1]);
    assert!(PiecewiseAffine::from_parts(parts).is_err());
    let bad = json.replacen("\"global\"", "\"globl\"", 1);
    assert!(serde_json::from_str::<PiecewiseAffine>(&bad).is_err());
}

#[test]
fn noisy_fiducials_give_noise_level_loo() {
    let sigma = 0.01;
    let src = fiducials(80, 21);
    let mut rng = ChaCha8Rng::seed_from_u64(22);
    let nd = Normal::new(0.0, sigma).unwrap();
    let dst: Vec<_> = src
        .iter()
        .map(|&(x, y)| {
            let (u, v) = truth(x, y);
            (u + nd.sample(&mut rng), v + nd.sample(&mut rng))
        })
        .collect();
    let (r, n) = rms(&PiecewiseAffine::leave_one_out_residuals(&src, &dst).unwrap());
    // Own noise (√2·σ) plus interpolated neighbour noise (≤ √2·σ) plus interpolation error.
    let vec_sigma = std::f64::consts::SQRT_2 * sigma;
    eprintln!("noisy LOO rms {r:.4} px over {n} points (vector noise {vec_sigma:.4})");
    assert!(r > vec_sigma && r < 2.0 * vec_sigma, "LOO rms {r}");
}

#[test]
fn duplicates_are_merged() {
    let mut src = fiducials(30, 1);
    let mut dst: Vec<_> = src.iter().map(|&(x, y)| truth(x, y)).collect();
    src.push(src[4]);
    dst.push((dst[4].0 + 0.2, dst[4].1));
    src.push((src[7].0 + 1e-9, src[7].1));
    dst.push(dst[7]);
    let m = PiecewiseAffine::fit(&src, &dst).unwrap();
    assert_eq!(m.control_src().len(), 30);
    let p = m.apply(src[4].0, src[4].1);
    assert!((p.x - (dst[4].0 + 0.1)).abs() < 1e-9 && (p.y - dst[4].1).abs() < 1e-9);
    // LOO at a duplicated point uses its twin.
    let loo = PiecewiseAffine::leave_one_out_residuals(&src, &dst).unwrap();
    let e = loo[30].expect("a duplicated point is a vertex of the map fitted without it");
    assert!((e - 0.2).abs() < 1e-9, "{e}");
    // Only duplicates: too few distinct points.
    let s = [(1.0, 1.0), (1.0, 1.0), (2.0, 5.0)];
    assert_eq!(
        PiecewiseAffine::fit(&s, &s).unwrap_err(),
        RegisterError::TooFewPoints(2)
    );
}

#[test]
fn degenerate_inputs_are_errors() {
    let two = [(0.0, 0.0), (1.0, 1.0)];
    assert!(matches!(
        PiecewiseAffine::fit(&two, &two),
        Err(RegisterError::TooFewPoints(2))
    ));
    let line: Vec<(f64, f64)> = (0..10).map(|i| (i as f64, 2.0 * i as f64 + 1.0)).collect();
    assert_eq!(
        PiecewiseAffine::fit(&line, &line).unwrap_err(),
        RegisterError::Collinear
    );
    let tri = [(0.0, 0.0), (10.0, 0.0), (0.0, 10.0)];
    assert!(matches!(
        PiecewiseAffine::fit(&tri, &tri[..2]),
        Err(RegisterError::LengthMismatch { .. })
    ));
    let nan = [(0.0, 0.0), (10.0, f64::NAN), (0.0, 10.0)];
    assert_eq!(
        PiecewiseAffine::fit(&nan, &tri).unwrap_err(),
        RegisterError::NonFinite { index: 1 }
    );
    assert!(PiecewiseAffine::fit(&[(0.0, 0.0), (1e300, 0.0), (0.0, 1e300)], &tri).is_err());
    let bad = PiecewiseOptions {
        min_hull_quality: f64::NAN,
        ..Default::default()
    };
    assert!(PiecewiseAffine::fit_with(&tri, &tri, &bad).is_err());
    // A single good triangle works and is exact.
    let dst = [(1.0, 2.0), (11.0, 2.5), (0.5, 12.0)];
    let m = PiecewiseAffine::fit(&tri, &dst).unwrap();
    let p = m.apply(10.0, 0.0);
    assert!(p.inside && (p.x - 11.0).abs() < 1e-12 && (p.y - 2.5).abs() < 1e-12);
    // A hopeless sliver is dropped, leaving nothing.
    let sliver = [(0.0, 0.0), (100.0, 0.0), (50.0, 0.01)];
    assert_eq!(
        PiecewiseAffine::fit(&sliver, &sliver).unwrap_err(),
        RegisterError::NoTriangles
    );
    assert!(PiecewiseAffine::affine_leave_one_out_residuals(&two, &two).is_err());
}

#[test]
fn hull_slivers_are_peeled() {
    // A square grid plus one point just outside the middle of the bottom edge: the triangles it forms
    // with the bottom-edge points are slivers and must fall back to the affine.
    let mut src: Vec<(f64, f64)> = Vec::new();
    for i in 0..5 {
        for j in 0..5 {
            src.push((i as f64 * 20.0, j as f64 * 20.0));
        }
    }
    src.push((50.0, -0.2));
    let dst: Vec<_> = src.iter().map(|&(x, y)| truth(x, y)).collect();
    let m = PiecewiseAffine::fit(&src, &dst).unwrap();
    let p = m.apply(30.0, -0.05);
    assert!(!p.inside, "sliver region must use the fallback");
    assert!(m.apply(30.0, 0.5).inside);
    let loose = PiecewiseOptions {
        min_hull_quality: 0.0,
        ..Default::default()
    };
    let m0 = PiecewiseAffine::fit_with(&src, &dst, &loose).unwrap();
    assert!(m0.apply(30.0, -0.05).inside);
    assert!(m0.triangles().len() > m.triangles().len());
}
