//! The refinement of [`super::estimate`]: iterative maximisation of the precision-weighted 3D overlap of
//! each segment's localisations with those of the other segments (the maths is in `estimate.rs`'s module
//! docs).
//!
//! Cost: the neighbour search is the expensive part, so it is not redone every iteration. A
//! [`Neighbourhood`] holds the drift-corrected positions of one moment in a [`Grid`] (queries and
//! references both in spatial order, so a query reads contiguous memory); later iterations move each
//! point by the change of the drift of its frame since then, and search with the radius enlarged by
//! twice the largest such change. It is rebuilt when that change exceeds [`MARGIN_SIGMA`] × σ or when the
//! broadening changes. The reference subset (dense data) is fixed for the whole run, so the iteration
//! converges instead of chasing a changing sample.

use rayon::prelude::*;

use super::estimate::{curve, Cloud};
use super::grid::Grid;
use super::Drift;

/// Target number of reference neighbours per localisation (dense data are subsampled to it).
const TARGET_NEIGHBOURS: f64 = 20.0;
/// Largest movement of a localisation since the neighbour search was built, in units of the median
/// lateral σ, before it is rebuilt.
const MARGIN_SIGMA: f64 = 0.5;
/// Localisations per segment that vote in the broadened (early) stages; all vote in the last stage.
const EARLY_CAP: usize = 4000;

/// Per-segment sums of the overlap's gradient (`g`), mean-shift (`m`) and Newton (`h`) terms per axis.
#[derive(Clone, Copy, Default)]
struct Acc {
    g: [f64; 3],
    m: [f64; 3],
    h: [f64; 3],
    pairs: u64,
}

impl Acc {
    fn add(&mut self, o: &Acc) {
        for a in 0..3 {
            self.g[a] += o.g[a];
            self.m[a] += o.m[a];
            self.h[a] += o.h[a];
        }
        self.pairs += o.pairs;
    }
    /// Adds the pair term of axis `a` with weight `w`, displacement `d` and variance `s2`.
    #[inline]
    fn pair(&mut self, a: usize, w: f64, d: f64, s2: f64) {
        self.g[a] += w * d / s2;
        self.m[a] += w / s2;
        self.h[a] += w * (1.0 / s2 - d * d / (s2 * s2));
    }
    /// The diagonal Newton step of axis `a` (at most twice the mean-shift step), if any pair voted.
    fn step(&self, a: usize) -> Option<f64> {
        (self.m[a] > 0.0).then(|| self.g[a] / self.h[a].max(0.5 * self.m[a]))
    }
}

/// The segmentation of one refinement pass.
pub(super) struct Segments {
    /// Lateral segment length (frames).
    pub len: usize,
    /// Lateral segments per axial segment.
    pub zf: usize,
    /// Most localisations per segment that vote (evenly spaced in time; `usize::MAX` = all).
    pub cap: usize,
}

/// Summary of one refinement run.
pub(super) struct Refined {
    /// Iterations run.
    pub iterations: usize,
    /// Fraction of the lateral segments without any matched neighbour in the last iteration.
    pub unsupported_fraction: f64,
}

/// SplitMix64 hash, for reproducible subsampling.
fn hash(i: u64) -> u64 {
    let mut z = i.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The neighbour search of one moment (module docs). Positions are in search space: x, y in nm, z × kz.
struct Neighbourhood {
    /// Broadening it was built for (nm).
    b: f64,
    /// Query cap per segment it was built for.
    cap: usize,
    /// Largest pair distance searched (search space, nm); the grid's columns are wider by 2 margins.
    r_max: f64,
    /// Drift per frame at build time (search space).
    d0: Vec<[f64; 3]>,
    /// Reference localisations.
    refs: Grid,
    ref_frame: Vec<u32>,
    ref_seg: Vec<u32>,
    ref_sig: Vec<[f64; 3]>,
    /// Query localisations (cloud indices) and their positions at build time, in spatial order.
    q_idx: Vec<u32>,
    q_pos: Vec<[f64; 3]>,
}

/// Everything fixed during one refinement run.
struct Setup<'a> {
    c: &'a Cloud,
    ranges: Vec<(usize, usize)>,
    seg_of: Vec<u32>,
    zf: usize,
    /// Per-localisation σ in search space (largest axis).
    scaled_sig: Vec<f64>,
    /// 90th percentile of `scaled_sig`.
    smax: f64,
    /// Largest movement before a rebuild (search space, nm).
    margin: f64,
}

impl Setup<'_> {
    /// Search radius of localisation `i` at broadening `b` (search space, nm).
    fn radius(&self, i: usize, b: f64) -> f64 {
        3.0 * (self.scaled_sig[i].powi(2) + self.smax * self.smax + b * b).sqrt()
    }

    /// The drift of every frame in search space.
    fn scaled(&self, drift: &Drift) -> Vec<[f64; 3]> {
        (0..self.c.n_frames)
            .map(|f| [drift.dx_nm[f], drift.dy_nm[f], drift.dz_nm[f] * self.c.kz])
            .collect()
    }

    /// Builds the neighbour search for the drift `d0` (search space), broadening `b` and query cap.
    fn build(&self, d0: Vec<[f64; 3]>, b: f64, cap: usize) -> Neighbourhood {
        let c = self.c;
        let n = c.len();
        let cpos: Vec<[f64; 3]> = (0..n)
            .into_par_iter()
            .map(|i| {
                let f = c.frame[i] as usize;
                let p = c.pos[i];
                [p[0] - d0[f][0], p[1] - d0[f][1], p[2] * c.kz - d0[f][2]]
            })
            .collect();
        let r_max = 3.0 * (2.0 * self.smax * self.smax + b * b).sqrt();
        let cell = r_max + 2.0 * self.margin;
        let full = Grid::new(&cpos, 0..n as u32, cell, c.use_z);
        // Pilot: mean neighbour count, to subsample the reference of dense data.
        let probe = n.clamp(1, 256);
        let mut count = 0usize;
        for k in 0..probe {
            let i = k * n / probe;
            full.for_each_within(&cpos[i], self.radius(i, b).min(r_max), |_, _| count += 1);
        }
        let fraction = (TARGET_NEIGHBOURS * probe as f64 / count.max(1) as f64).min(1.0);
        let mut is_query = vec![false; n];
        for &(a0, a1) in &self.ranges {
            let stride = (a1 - a0).div_ceil(cap).max(1);
            (a0..a1).step_by(stride).for_each(|i| is_query[i] = true);
        }
        let (q_idx, q_pos): (Vec<u32>, Vec<[f64; 3]>) = full
            .idx
            .iter()
            .zip(&full.pos)
            .filter(|(&i, _)| is_query[i as usize])
            .map(|(&i, p)| (i, *p))
            .unzip();
        let refs = if fraction < 1.0 {
            let cut = (fraction * u64::MAX as f64) as u64;
            Grid::new(
                &cpos,
                (0..n as u32).filter(|&i| hash(u64::from(i)) <= cut),
                cell,
                c.use_z,
            )
        } else {
            full
        };
        Neighbourhood {
            b,
            cap,
            r_max,
            d0,
            ref_frame: refs.idx.iter().map(|&i| c.frame[i as usize]).collect(),
            ref_seg: refs.idx.iter().map(|&i| self.seg_of[i as usize]).collect(),
            ref_sig: refs.idx.iter().map(|&i| c.sig[i as usize]).collect(),
            refs,
            q_idx,
            q_pos,
        }
    }

    /// Per-segment sums (lateral, axial) of the overlap terms at broadening `b` with the current drift
    /// `cur` (search space).
    fn accumulate(&self, nb: &Neighbourhood, cur: &[[f64; 3]], b: f64) -> Vec<(Acc, Acc)> {
        let c = self.c;
        let n_seg = self.ranges.len();
        let (kz, zf, use_z) = (c.kz, self.zf, c.use_z);
        // Current position = position at build time − delta of its frame.
        let delta: Vec<[f64; 3]> = cur
            .iter()
            .zip(&nb.d0)
            .map(|(a, o)| [a[0] - o[0], a[1] - o[1], a[2] - o[2]])
            .collect();
        let moved = delta
            .iter()
            .map(|d| (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt())
            .fold(0.0, f64::max);
        let bz = if kz > 0.0 { b / kz } else { 0.0 };
        let chunk = nb.q_idx.len().div_ceil(64).max(2048);
        let parts: Vec<Vec<(Acc, Acc)>> = nb
            .q_idx
            .par_chunks(chunk)
            .zip(nb.q_pos.par_chunks(chunk))
            .map(|(qi, qp)| {
                let mut accs = vec![(Acc::default(), Acc::default()); n_seg];
                for (&i, stale) in qi.iter().zip(qp) {
                    let i = i as usize;
                    let k = self.seg_of[i] as usize;
                    let zk = k / zf;
                    let si = c.sig[i];
                    let di = delta[c.frame[i] as usize];
                    let pi = [stale[0] - di[0], stale[1] - di[1], stale[2] - di[2]];
                    // Capped so that the enlarged search stays within one column of the grid.
                    let r = self.radius(i, b).min(nb.r_max);
                    let r2 = r * r;
                    let (acc, accz) = &mut accs[k];
                    nb.refs.for_each_within(stale, r + 2.0 * moved, |slot, pj| {
                        let sj_seg = nb.ref_seg[slot] as usize;
                        if sj_seg == k {
                            return;
                        }
                        let dj = delta[nb.ref_frame[slot] as usize];
                        let e = [
                            pj[0] - dj[0] - pi[0],
                            pj[1] - dj[1] - pi[1],
                            pj[2] - dj[2] - pi[2],
                        ];
                        if e[0] * e[0] + e[1] * e[1] + if use_z { e[2] * e[2] } else { 0.0 } > r2 {
                            return;
                        }
                        let sj = nb.ref_sig[slot];
                        let d = [e[0], e[1], if kz > 0.0 { e[2] / kz } else { 0.0 }];
                        let s2 = [
                            si[0] * si[0] + sj[0] * sj[0] + b * b,
                            si[1] * si[1] + sj[1] * sj[1] + b * b,
                            si[2] * si[2] + sj[2] * sj[2] + bz * bz,
                        ];
                        let mut q = d[0] * d[0] / s2[0] + d[1] * d[1] / s2[1];
                        let mut det = s2[0] * s2[1];
                        if use_z {
                            q += d[2] * d[2] / s2[2];
                            det *= s2[2];
                        }
                        if q > 16.0 {
                            return;
                        }
                        let w = (-0.5 * q).exp() / det.sqrt();
                        acc.pair(0, w, d[0], s2[0]);
                        acc.pair(1, w, d[1], s2[1]);
                        acc.pairs += 1;
                        if use_z && sj_seg / zf != zk {
                            accz.pair(2, w, d[2], s2[2]);
                            accz.pairs += 1;
                        }
                    });
                }
                accs
            })
            .collect();
        let mut total = vec![(Acc::default(), Acc::default()); n_seg];
        for part in &parts {
            for (t, p) in total.iter_mut().zip(part) {
                t.0.add(&p.0);
                t.1.add(&p.1);
            }
        }
        total
    }
}

/// Refines `drift` in place by overlap maximisation with segments `seg` and the broadening `schedule`
/// (nm; its last value repeats until convergence, at most `max_iter` iterations in all).
pub(super) fn refine(
    c: &Cloud,
    drift: &mut Drift,
    seg: &Segments,
    schedule: &[f64],
    max_iter: usize,
) -> Refined {
    let ranges = c.seg_ranges(seg.len);
    let n_seg = ranges.len();
    let zf = seg.zf.max(1);
    let n_zseg = n_seg.div_ceil(zf);
    let centre = |a: usize, b: usize| {
        if b > a {
            (f64::from(c.frame[a]) + f64::from(c.frame[b - 1])) / 2.0
        } else {
            f64::NAN
        }
    };
    let centres: Vec<f64> = ranges.iter().map(|&(a, b)| centre(a, b)).collect();
    let zranges: Vec<(usize, usize)> = (0..n_zseg)
        .map(|z| (ranges[z * zf].0, ranges[((z + 1) * zf).min(n_seg) - 1].1))
        .collect();
    let zcentres: Vec<f64> = zranges.iter().map(|&(a, b)| centre(a, b)).collect();
    let sample = |v: &[f64], t: f64| {
        if t.is_finite() {
            v[(t.round() as usize).min(v.len() - 1)]
        } else {
            f64::NAN
        }
    };
    let mut nx: Vec<f64> = centres.iter().map(|&t| sample(&drift.dx_nm, t)).collect();
    let mut ny: Vec<f64> = centres.iter().map(|&t| sample(&drift.dy_nm, t)).collect();
    let mut nz: Vec<f64> = zcentres.iter().map(|&t| sample(&drift.dz_nm, t)).collect();
    let kz = c.kz;
    let scaled_sig: Vec<f64> = c
        .sig
        .iter()
        .map(|s| {
            if c.use_z {
                s[0].max(s[1]).max(s[2] * kz)
            } else {
                s[0].max(s[1])
            }
        })
        .collect();
    // The search radius covers partners up to the 90th percentile of σ (beyond, the overlap is cut at
    // slightly under 3 σ, symmetrically, which does not bias the shift).
    let smax = {
        let mut v = scaled_sig.clone();
        if v.is_empty() {
            0.0
        } else {
            let k = (v.len() - 1) * 9 / 10;
            *v.select_nth_unstable_by(k, f64::total_cmp).1
        }
    };
    let sig_xy = c.median_sigma()[0];
    let setup = Setup {
        c,
        seg_of: c.frame.iter().map(|&f| f / seg.len as u32).collect(),
        ranges,
        zf,
        scaled_sig,
        smax,
        margin: MARGIN_SIGMA * sig_xy,
    };
    let tol = [0.02 * sig_xy, 0.02 * sig_xy, 0.02 * sig_xy / kz.max(1e-9)];
    let mut iterations = 0;
    let mut unsupported = 0usize;
    let mut nb: Option<Neighbourhood> = None;
    for it in 0..max_iter {
        let b = schedule[it.min(schedule.len() - 1)];
        let last_stage = it + 1 >= schedule.len();
        iterations = it + 1;
        let cap = if last_stage {
            seg.cap
        } else {
            seg.cap.min(EARLY_CAP)
        };
        let cur = setup.scaled(drift);
        let stale = |nb: &Neighbourhood| {
            nb.b != b
                || nb.cap != cap
                || cur.iter().zip(&nb.d0).any(|(a, o)| {
                    (a[0] - o[0]).powi(2) + (a[1] - o[1]).powi(2) + (a[2] - o[2]).powi(2)
                        > setup.margin * setup.margin
                })
        };
        let current = match nb.take() {
            Some(old) if !stale(&old) => old,
            _ => setup.build(cur.clone(), b, cap),
        };
        let accs = setup.accumulate(&current, &cur, b);
        nb = Some(current);
        let mut max_step = [0.0f64; 3];
        unsupported = 0;
        for (k, (acc, _)) in accs.iter().enumerate() {
            match (acc.step(0), acc.step(1)) {
                (Some(sx), Some(sy)) if nx[k].is_finite() => {
                    nx[k] -= sx;
                    ny[k] -= sy;
                    max_step[0] = max_step[0].max(sx.abs());
                    max_step[1] = max_step[1].max(sy.abs());
                }
                _ => unsupported += 1,
            }
        }
        if c.use_z {
            for (z, nzv) in nz.iter_mut().enumerate() {
                let mut tot = Acc::default();
                for (_, az) in &accs[z * zf..((z + 1) * zf).min(n_seg)] {
                    tot.add(az);
                }
                if let (Some(sz), true) = (tot.step(2), nzv.is_finite()) {
                    *nzv -= sz;
                    max_step[2] = max_step[2].max(sz.abs());
                }
            }
        }
        drift.dx_nm = curve(&centres, &nx, c.n_frames);
        drift.dy_nm = curve(&centres, &ny, c.n_frames);
        if c.use_z {
            drift.dz_nm = curve(&zcentres, &nz, c.n_frames);
        }
        if last_stage && it >= 1 && (0..3).all(|a| max_step[a] <= tol[a]) {
            break;
        }
    }
    Refined {
        iterations,
        unsupported_fraction: unsupported as f64 / n_seg.max(1) as f64,
    }
}
