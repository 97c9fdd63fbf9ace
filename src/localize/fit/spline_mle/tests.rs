//! Tests of the joint fit's parts: the canvas reads, the vectorised sums against plain loops, the deviance
//! table.

use super::canvas::RowReads;
use super::gof::{deviance_table, DevianceTable, DEV_OCTAVES, DEV_SUB_BITS};
use super::sums::*;
use super::*;

/// The runs of [`CanvasReads::runs_for`] are exactly the pixels of the rectangle inside a window of the
/// rows from `from` on (brute force over random layouts, windows overlapping, touching, outside, clipped
/// by the rectangle), row-sorted and non-overlapping; and their bounding rectangle is that of the pixels.
#[test]
fn canvas_read_runs_are_the_pixels_the_later_windows_cover() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(9);
    let mut reads = CanvasReads::default();
    let side = 7;
    for trial in 0..400 {
        let rows = rng.gen_range(1..7);
        reads.windows.clear();
        for _ in 0..rows {
            let mut w: RowReads = [[None; 2]; 2];
            for c in 0..2 {
                for k in 0..2 {
                    if rng.gen_bool(0.7) {
                        w[c][k] = Some((rng.gen_range(0..30), rng.gen_range(0..30)));
                    }
                }
            }
            reads.windows.push(w);
        }
        let rect = (
            rng.gen_range(0..20),
            rng.gen_range(0..20),
            rng.gen_range(0..18),
            rng.gen_range(0..18),
        );
        let from = rng.gen_range(0..=rows);
        let c = trial % 2;
        reads.runs_for(from, c, rect, side);
        let (c0, r0, bw, bh) = rect;
        let inside = |col: usize, row: usize| {
            reads.windows[from..].iter().any(|w| {
                w[c].iter().flatten().any(|&(wc, wr)| {
                    (wc..wc + side).contains(&col) && (wr..wr + side).contains(&row)
                })
            })
        };
        let mut want = vec![false; bw * bh];
        for r in 0..bh {
            for q in 0..bw {
                want[r * bw + q] = inside(c0 + q, r0 + r);
            }
        }
        let mut got = vec![false; bw * bh];
        let mut last = (0u32, 0u32);
        for (i, run) in reads.runs.iter().enumerate() {
            assert!(run.c0 < run.c1 && (run.c1 as usize) <= bw && (run.row as usize) < bh);
            if i > 0 {
                assert!(
                    (run.row, run.c0) > last,
                    "trial {trial}: runs out of order or overlapping"
                );
            }
            last = (run.row, run.c1);
            for q in run.c0..run.c1 {
                assert!(
                    !got[run.row as usize * bw + q as usize],
                    "trial {trial}: pixel twice"
                );
                got[run.row as usize * bw + q as usize] = true;
            }
        }
        assert_eq!(got, want, "trial {trial}: rect {rect:?}, from {from}");
        let (mut lo, mut hi) = ((usize::MAX, usize::MAX), (0, 0));
        for r in 0..bh {
            for q in 0..bw {
                if want[r * bw + q] {
                    lo = (lo.0.min(c0 + q), lo.1.min(r0 + r));
                    hi = (hi.0.max(c0 + q + 1), hi.1.max(r0 + r + 1));
                }
            }
        }
        let bb = reads.runs_rect(rect);
        if lo.0 == usize::MAX {
            assert_eq!(bb.2, 0);
        } else {
            assert_eq!(bb, (lo.0, lo.1, hi.0 - lo.0, hi.1 - lo.1), "trial {trial}");
        }
    }
}

/// The vectorised sums equal a plain per-pixel loop (any window length: chunks and tail), and the
/// table fill equals the scalar lookup, including pixels below and above the table.
#[test]
fn vectorised_sums_match_plain_loops() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    for n in [1usize, 3, 4, 8, 37, 361, 1603] {
        let mut ps = PsfWindow::default();
        ps.resize(n);
        for i in 0..n {
            ps.v[i] = rng.gen_range(0.0..0.02);
            ps.dx[i] = rng.gen_range(-0.01..0.01);
            ps.dy[i] = rng.gen_range(-0.01..0.01);
            ps.dz[i] = rng.gen_range(-1e-5..1e-5);
        }
        let dd: Vec<f64> = (0..n).map(|_| f64::from(rng.gen_range(0u8..30))).collect();
        let add: Vec<f64> = (0..n).map(|_| rng.gen_range(0.0..2.0)).collect();
        let (nf, b) = (2000.0, 3.5);
        let (dd32, add32): (Vec<f32>, Vec<f32>) = (
            dd.iter().map(|&v| v as f32).collect(),
            add.iter().map(|&v| v as f32).collect(),
        );
        let (nll, g, h) = fisher_sums(&ps, [&dd, &add], [&dd32, &add32], nf, b, n);
        // The dispatching call (AVX2 kernel on this CPU when it has it) equals the portable chunks
        // bit for bit.
        let psf = [&ps.v[..], &ps.dx[..], &ps.dy[..], &ps.dz[..]];
        let lanes = crate::util::simd::fisher_chunks(psf, [&dd32, &add32], nf, b, n);
        let (pn, pg, ph) = fisher_tail(&ps, [&dd, &add], nf, b, n, lanes);
        assert_eq!(nll.to_bits(), pn.to_bits(), "n {n}: nll");
        assert!(
            g.iter().zip(&pg).all(|(a, b)| a.to_bits() == b.to_bits()),
            "n {n}: G"
        );
        assert!(
            h.iter().zip(&ph).all(|(a, b)| a.to_bits() == b.to_bits()),
            "n {n}: S"
        );
        // Against plain f64 loops; G and S are summed in f32 lanes (≈ n/8 terms each): within 1e-5 of
        // the sum of the terms' magnitudes (a wrong term or pairing misses by orders of magnitude).
        // The objective without derivatives sums the same terms into the same lanes.
        let ns = nll_sum(&ps.v, [&dd, &add], [&dd32, &add32], nf, b);
        assert_eq!(nll.to_bits(), ns.to_bits(), "n {n}: nll_sum");
        let (mut rn, mut rg, mut rh) = (0.0, [0.0; 5], [[0.0; 5]; 5]);
        let mut an = 0.0;
        let (mut ag, mut ah) = ([0.0f64; 5], [[0.0f64; 5]; 5]);
        for i in 0..n {
            let mu = (nf * f64::from(ps.v[i]) + b + add[i]).max(1e-9);
            let d = dd[i];
            rn += mu - d + if d > 0.0 { d * (d / mu).ln() } else { 0.0 };
            an += mu + d;
            let r = [ps.dx[i], ps.dy[i], ps.dz[i], ps.v[i], 1.0].map(f64::from);
            for a in 0..5 {
                rg[a] += (1.0 - dd[i] / mu) * r[a];
                ag[a] += ((1.0 - dd[i] / mu) * r[a]).abs();
                for c in 0..5 {
                    rh[a][c] += r[a] * r[c] / mu;
                    ah[a][c] += (r[a] * r[c] / mu).abs();
                }
            }
        }
        // Half-deviance terms in f32: each within ≈ 1e-7 of μ + d (a wrong term misses by O(1)).
        assert!(
            (nll - rn).abs() < 1e-6 * an,
            "n {n}: {nll} vs {rn} (allowance {})",
            1e-6 * an
        );
        let mut k = 0;
        for a in 0..5 {
            assert!(
                (g[a] - rg[a]).abs() <= 1e-5 * ag[a],
                "n {n} g{a}: {} vs {}",
                g[a],
                rg[a]
            );
            for c in a..5 {
                assert!(
                    (h[k] - rh[a][c]).abs() <= 1e-5 * ah[a][c],
                    "n {n} S{a}{c}: {} vs {}",
                    h[k],
                    rh[a][c]
                );
                k += 1;
            }
        }
        // Data sums: the AVX2 chunks equal the scalar loop bit for bit, with counts, values beyond the
        // table and fractional values (camera variance) in some chunks; and equal a plain loop.
        let mut data: Vec<f64> = dd.clone();
        for (i, x) in data.iter_mut().enumerate() {
            match i % 11 {
                3 => *x += 0.37,
                7 => *x = 4096.0 + i as f64,
                _ => {}
            }
        }
        for (v, inv_f2) in [(&dd, 1.0), (&data, 1.0), (&dd, 0.5)] {
            let a = data_sums_with(v, inv_f2, true);
            let b = data_sums_with(v, inv_f2, false);
            assert_eq!(
                (a.0.to_bits(), a.1.to_bits(), a.2.to_bits()),
                (b.0.to_bits(), b.1.to_bits(), b.2.to_bits()),
                "n {n}: data sums {a:?} vs {b:?}"
            );
            let (mut r0, mut r1, mut r2) = (0.0, 0.0, 0.0);
            for &x in v.iter() {
                let d = x * inv_f2;
                r0 += d;
                r1 += if d > 0.0 { d * d.ln() } else { 0.0 };
                r2 += libm::lgamma(d + 1.0);
            }
            let close = |x: f64, y: f64| (x - y).abs() <= 1e-9 * y.abs().max(1.0);
            assert!(
                close(a.0, r0) && close(a.1, r1) && close(a.2, r2),
                "n {n}: {a:?} vs {:?}",
                (r0, r1, r2)
            );
        }
        // Deviance moments: μ from 1e-9 (below the table, and clamped) to 1e5 (above it). The AVX2
        // kernel (when this CPU runs it) equals the portable loop bit for bit; both equal the per-pixel
        // table lookup in f64 (the f32 coordinate moves a value by < 1e-6 of the sum).
        let t = deviance_table();
        let v: Vec<f32> = (0..n)
            .map(|i| {
                let x = 10f32.powf(-9.0 + 14.0 * i as f32 / n as f32);
                if i % 13 == 5 {
                    -x
                } else {
                    x
                }
            })
            .collect();
        let add32: Vec<f32> = (0..n)
            .map(|i| if i % 3 == 0 { 0.0 } else { 1e-9 })
            .collect();
        for p in [(1.0, 0.0, 1.0), (2.0, 1e-9, 0.5)] {
            let a = t.moments_with(&v, &add32, p, true);
            let b = t.moments_with(&v, &add32, p, false);
            assert_eq!(
                (a.0.to_bits(), a.1.to_bits()),
                (b.0.to_bits(), b.1.to_bits()),
                "n {n}"
            );
            let (mut re, mut rv, mut scale) = (0.0, 0.0, 0.0);
            for k in 0..n {
                let mu = ((p.0 * f64::from(v[k]) + p.1 + f64::from(add32[k])).max(1e-9)) * p.2;
                let (e, var) = t.at(mu);
                re += e;
                rv += var;
                scale += e.abs() + var.abs();
            }
            assert!(
                (a.0 - re).abs() <= 1e-6 * scale && (a.1 - rv).abs() <= 1e-6 * scale,
                "n {n}: {a:?} vs {:?}",
                (re, rv)
            );
        }
    }
}

#[test]
fn deviance_table_matches_exact_and_asymptotics() {
    // The truncated sum below the table equals a long one.
    for &mu in &[1e-9, 3e-6, 9e-5] {
        let (e, v) = DevianceTable::exact(mu);
        let (mut le, mut le2, mut lp) = (0.0, 0.0, -mu);
        for k in 0..40u32 {
            let kf = f64::from(k);
            if k > 0 {
                lp += mu.ln() - kf.ln();
            }
            let t = 2.0 * (mu - kf + if k > 0 { kf * (kf / mu).ln() } else { 0.0 });
            le += lp.exp() * t;
            le2 += lp.exp() * t * t;
        }
        assert!((e - le).abs() < 1e-12 * le, "E at {mu}: {e} vs {le}");
        assert!((v - (le2 - le * le)).abs() < 1e-10 * v, "Var at {mu}");
    }
    // The table at every cell's midpoint (where linear interpolation errs most) and a quarter in, over
    // the whole range: within 2.5e-4 of E and 6e-4 of Var (relative; absolute below 0.01).
    let t = deviance_table();
    assert_eq!(t.cells.len(), DEV_OCTAVES << DEV_SUB_BITS);
    let (mut worst_e, mut worst_v) = (0.0f64, 0.0f64);
    for i in 0..t.cells.len() {
        for f in [0.25, 0.5] {
            let mu =
                DevianceTable::node(i) + f * (DevianceTable::node(i + 1) - DevianceTable::node(i));
            let (e, v) = t.at(mu);
            let (ee, vv) = DevianceTable::exact(mu);
            worst_e = worst_e.max((e - ee).abs() / ee.max(0.01));
            worst_v = worst_v.max((v - vv).abs() / vv.max(0.01));
        }
    }
    assert!(
        worst_e < 2.5e-4 && worst_v < 6e-4,
        "worst {worst_e:e} / {worst_v:e}"
    );
    // Nodes are exact; above the table the last node's values, close to the asymptotics.
    for &mu in &[DevianceTable::node(0), 0.5, 1.0, 64.0] {
        let ((e, v), (ee, vv)) = (t.at(mu), DevianceTable::exact(mu));
        assert!(
            (e - ee).abs() < 1e-6 * ee && (v - vv).abs() < 1e-6 * vv,
            "node {mu}"
        );
    }
    for &mu in &[9000.0, 1e5, 1e8] {
        let (e, v) = t.at(mu);
        assert!(
            (e - (1.0 + 1.0 / (6.0 * mu))).abs() < 2.5e-5 && (v - 2.0).abs() < 1e-4,
            "above the table at {mu}: {e} {v}"
        );
    }
    let (e, v) = DevianceTable::exact(200.0);
    assert!((e - 1.0).abs() < 0.01 && (v - 2.0).abs() < 0.1, "{e} {v}");
}
