//! Significance and goodness of fit of a joint fit: CRLB, log-likelihood, the likelihood ratio against
//! the background-only model, the deviance against its expectation under the fitted model (a table of
//! per-pixel Poisson moments), and the PSF-scale score test.

use std::sync::OnceLock;

use nalgebra::Vector6;

use super::model::{chain_rule, Eval};
use super::sums::{data_sums, excess_sum, lane_sum, shape_sums};
use super::{ChannelGeometry, JointFitter, JointWindows, MleFit, MleScratch, N_PARAMS};
use crate::util::fastmath;
use crate::util::simd::{self, hsum4, Avx2Fma};

impl<G: ChannelGeometry> JointFitter<G> {
    /// CRLB, log-likelihood, deviance and goodness of fit at the final parameters.
    #[inline(always)]
    pub(super) fn finish(
        &self,
        w: &JointWindows,
        mut f: MleFit,
        ev: &Eval,
        s: &mut MleScratch,
    ) -> MleFit {
        if let Some(inv) = ev.h.try_inverse() {
            for k in 0..N_PARAMS {
                let v = inv[(k, k)];
                f.crlb[k] = if v > 0.0 { v.sqrt() } else { f64::NAN };
            }
        }
        // Model values at the fit for the deviance: the psf windows hold the last evaluation; unless that
        // was the accepted step of the fit (on these pixels), re-evaluate. After a final Newton step
        // (`MleOptions::final_step`) the accepted point is `ev.at`, not the fit: the statistics are taken
        // there and moved to the fit by the decrease the quadratic model predicts for the step `δ`,
        // `−gᵀδ − δᵀHδ/2` (≤ `final_step`; the exact change differs by third-order terms).
        let p = if s.psf_at_fit { ev.at } else { f.params };
        let gain = if p == f.params {
            0.0
        } else {
            let d = Vector6::from_fn(|k, _| f.params[k] - p[k]);
            let q = -ev.g.dot(&d) - 0.5 * d.dot(&(ev.h * d));
            if q.is_finite() {
                q.max(0.0)
            } else {
                0.0
            }
        };
        let inv_f2 = 1.0 / self.opts.excess_noise;
        // The half deviances at `p` (and the model windows there): the last evaluation's, else a new one.
        let hd = if s.psf_at_fit {
            ev.hd
        } else {
            self.evaluate(w, &p, false, false, s).hd
        };
        let (mut ll, mut dev, mut e_dev, mut v_dev) = (0.0, 0.0, 0.0, 0.0);
        // ln L₀ − ln L without the lgamma terms (they cancel).
        let mut dll0 = 0.0;
        let table = deviance_table();
        for c in 0..2 {
            let fc = self.frac(c);
            let n = s.npx[c];
            let (dd, add) = (&s.dd[c][..n], &s.add[c][..n]);
            // Mean excess over the known neighbours (d − known, as d' − add).
            let var = self.uniform_var(w, c);
            let b0 = (excess_sum(dd, add, var) / n as f64).max(1e-6);
            let nf = p[3] * fc;
            let b = p[4 + c];
            // The deviance moments from the table (one pass). In counts d = d'/F², μ/F²: the deviance is
            // 2·hd/F² (the ratio d/μ does not depend on F²), and with the data's own Σ d, Σ d ln d, Σ ln d!,
            // ln L = Σ d ln μ − μ − ln d! = −hd/F² − Σ d + Σ d ln d − Σ ln d!.
            let (e, v) = table.moments(&s.psf[c].v[..n], &s.add32[c][..n], (nf, b, inv_f2));
            e_dev += e;
            v_dev += v;
            let (sd, sdl, slf) = data_sums(dd, inv_f2);
            // Σ d ln μ − μ.
            let am = -hd[c] * inv_f2 - sd + sdl;
            // The null model: a uniform background b₀ over the known neighbours (and camera variance).
            let uniform = w.known[c].is_none() && w.var_map[c].is_none();
            let mu0_of = |k: usize| (b0 + add[k]).max(1e-9) * inv_f2;
            let l0 = if n == 0 {
                0.0
            } else if uniform {
                let mu0 = mu0_of(0);
                fastmath::ln(mu0) * sd - n as f64 * mu0
            } else {
                let vd = &mut s.logs;
                vd.clear();
                vd.extend((0..n).map(|k| {
                    let mu0 = mu0_of(k);
                    dd[k] * inv_f2 * fastmath::ln(mu0) - mu0
                }));
                lane_sum(vd)
            };
            ll += am - slf;
            dll0 += l0 - am;
            dev += 2.0 * hd[c] * inv_f2;
        }
        f.log_likelihood = ll + gain;
        f.llr = -2.0 * dll0 + 2.0 * gain;
        f.deviance = dev - 2.0 * gain;
        f.gof_z = (dev - (e_dev - N_PARAMS as f64)) / v_dev.max(1e-12).sqrt();
        // The scale test needs the model's derivatives at `p` on these pixels: the last evaluation's when
        // it was the accepted step (`ev`), else a new one (after a coarse search, rare).
        f.shape_z = if s.psf_at_fit {
            self.shape_score(w, &p, ev, s)
        } else {
            let e = self.evaluate(w, &p, true, false, s);
            self.shape_score(w, &p, &e, s)
        };
        f.gof_flag = f.gof_z > self.opts.gof_max_z || f.shape_z.abs() > self.opts.shape_max_z;
        f
    }

    /// The PSF-scale score `Z` at `p` (see [`MleFit::shape_z`], module docs; `ev` and the model windows `s.psf` with
    /// derivatives at `p` on the current pixels). The dilation `μ_s(X) = N f P(p + (X − p)/s) + b` has
    /// `∂μ/∂s = N f [(X − pₓ) ∂P/∂x + (Y − p_y) ∂P/∂y]` at `s = 1` (∂/∂x of the emitter). With the gradient
    /// `g_s` of `−ln L` in `s`, its Fisher information `I_ss` and the cross terms `I_sθ` with the fitted
    /// parameters (those held at a bound left out, as in [`Self::free_system`]), the efficient score
    /// `g* = g_s − I_sθ H⁻¹ g_θ` has variance `I* = I_ss − I_sθ H⁻¹ I_θs` under the model, whatever the
    /// fitted parameters' remaining distance from the optimum; `Z = −g*/√I*`.
    #[inline(always)]
    pub(super) fn shape_score(
        &self,
        w: &JointWindows,
        p: &[f64; N_PARAMS],
        ev: &Eval,
        s: &mut MleScratch,
    ) -> f64 {
        let inv_f2 = 1.0 / self.opts.excess_noise;
        let centres = self.geometry.centres(p[0], p[1], p[2]);
        let (mut g_s, mut i_ss) = (0.0f64, 0.0f64);
        let mut i_st = Vector6::<f64>::zeros();
        for c in 0..2 {
            let fc = self.frac(c);
            let ((px, py), jac) = centres[c];
            let nf = p[3] * fc;
            let b = p[4 + c];
            let n = s.npx[c];
            // Pixel centres relative to the image centre, in run order (the buffers only grow).
            if s.runs[c].iter().map(|r| r.len()).sum::<usize>() != n {
                return f64::NAN;
            }
            let [ox, oy] = &mut s.offsets;
            if ox.len() < n {
                ox.resize(n, 0.0);
                oy.resize(n, 0.0);
            }
            let (x0, y0) = (
                w.corner[c].0 as f64 + 0.5 - px,
                w.corner[c].1 as f64 + 0.5 - py,
            );
            let mut k = 0;
            for r in &s.runs[c] {
                let len = r.len();
                oy[k..k + len].fill((y0 + f64::from(r.row)) as f32);
                let xb = (x0 + f64::from(r.c0)) as f32;
                let dst = &mut ox[k..k + len];
                let head = len.min(RAMP.len());
                for (o, &i) in dst[..head].iter_mut().zip(&RAMP) {
                    *o = xb + i;
                }
                for (i, o) in dst.iter_mut().enumerate().skip(head) {
                    *o = xb + i as f32;
                }
                k += len;
            }
            let (gu, suu, sur) = shape_sums(
                &s.psf[c],
                [&s.dd[c], &s.add[c]],
                [&s.dd32[c], &s.add32[c]],
                [&s.offsets[0], &s.offsets[1]],
                nf,
                b,
                n,
            );
            g_s += nf * gu * inv_f2;
            i_ss += nf * nf * suu * inv_f2;
            // The chain rule of `evaluate`, times ∂μ/∂s's factor N f.
            let t = chain_rule(nf, fc, &jac);
            let idx = [0, 1, 2, 3, 4 + c];
            for i in 0..5 {
                let v: f64 = (0..5).map(|j| t[i][j] * sur[j]).sum();
                i_st[idx[i]] += v * nf * inv_f2;
            }
        }
        let (h, g) = self.free_system(p, ev);
        for (k, held) in self.held(p, ev).into_iter().enumerate() {
            if held {
                i_st[k] = 0.0;
            }
        }
        let Some(ch) = h.cholesky() else {
            return f64::NAN;
        };
        let hi = ch.solve(&i_st);
        let g_eff = g_s - hi.dot(&g);
        let i_eff = i_ss - hi.dot(&i_st);
        if i_eff > 0.0 && g_eff.is_finite() {
            -g_eff / i_eff.sqrt()
        } else {
            f64::NAN
        }
    }
}

/// `0, 1, 2, …` as `f32`: the column offsets within a run of pixels ([`JointFitter::shape_score`]).
pub(super) static RAMP: [f32; 256] = {
    let mut r = [0.0f32; 256];
    let mut i = 0;
    while i < 256 {
        r[i] = i as f32;
        i += 1;
    }
    r
};

/// Expectation and variance of one pixel's Poisson deviance term `2[μ − k + k ln(k/μ)]`, `k ~ Poisson(μ)`,
/// tabulated for μ from 2⁻¹⁴ (6.1e-5) to 2¹³ (8,192) at 16 nodes per octave (`2^e·(1 + j/16)`), linear in
/// μ between nodes: a pixel's cell and its position in it are then the bits of its `f32` μ (the exponent
/// and 4 leading mantissa bits, and the rest, which is linear in μ within an octave), without a logarithm.
/// Interpolation error ≤ 2.2e-4 of E and 5.7e-4 of Var (worst near μ = 0.5).
pub(super) struct DevianceTable {
    /// Bit pattern of the first node, 2⁻¹⁴ as `f32`.
    pub(super) lo_bits: i32,
    /// Per cell `i` (nodes `i`, `i + 1`) in `f32`: `[E_i, E_{i+1} − E_i, V_i, V_{i+1} − V_i]` (one 16-byte
    /// load per pixel in [`Self::moments_avx2`]).
    pub(super) cells: Vec<[f32; 4]>,
}

/// Leading mantissa bits of a deviance-table cell index: 16 cells per octave.
pub(super) const DEV_SUB_BITS: u32 = 4;
/// Mantissa bits of the position within a deviance-table cell.
pub(super) const DEV_FRAC_BITS: u32 = 23 - DEV_SUB_BITS;
/// Octaves of the deviance table (2⁻¹⁴ … 2¹³).
pub(super) const DEV_OCTAVES: usize = 27;
/// Exponent of the deviance table's first node.
pub(super) const DEV_LO_EXP: i32 = -14;

impl DevianceTable {
    pub(super) fn exact(mu: f64) -> (f64, f64) {
        // Terms beyond k_max carry < 1e-15 of the probability: below the table (μ < 6.1e-5, the far pixels
        // of background-free data, where this is called per pixel) k ≤ 3 suffices (P(4) ≈ μ⁴/24).
        if mu < 1e-4 {
            // k = 0 … 3 in closed form: one logarithm and one exponential (this runs per pixel).
            let (l, p0) = (mu.ln(), (-mu).exp());
            let (mut e, mut e2, mut pk) = (p0 * 2.0 * mu, p0 * 4.0 * mu * mu, p0);
            for (k, ln_k) in [
                (1.0f64, 0.0f64),
                (2.0, std::f64::consts::LN_2),
                (3.0, 1.0986122886681098),
            ] {
                pk *= mu / k;
                let t = 2.0 * (mu - k + k * (ln_k - l));
                e += pk * t;
                e2 += pk * t * t;
            }
            return (e, (e2 - e * e).max(0.0));
        }
        let kmax = (mu + 12.0 * mu.sqrt() + 15.0).ceil() as u64;
        let (mut e, mut e2) = (0.0, 0.0);
        let mut lp = -mu; // ln P(k) for k = 0
        for k in 0..=kmax {
            if k > 0 {
                lp += mu.ln() - (k as f64).ln();
            }
            let kf = k as f64;
            let t = 2.0 * (mu - kf + if k > 0 { kf * (kf / mu).ln() } else { 0.0 });
            let pk = lp.exp();
            e += pk * t;
            e2 += pk * t * t;
        }
        (e, (e2 - e * e).max(0.0))
    }

    /// Node `i` of the table: `2^(DEV_LO_EXP + i / 16) · (1 + (i mod 16)/16)` (exact in `f32`).
    pub(super) fn node(i: usize) -> f64 {
        let per = 1usize << DEV_SUB_BITS;
        2f64.powi(DEV_LO_EXP + (i / per) as i32) * (1.0 + (i % per) as f64 / per as f64)
    }

    /// The table, from [`Self::exact`] at its nodes (≈ 3 ms).
    pub(super) fn build() -> Self {
        let n = DEV_OCTAVES << DEV_SUB_BITS;
        let at: Vec<(f64, f64)> = (0..=n).map(|i| Self::exact(Self::node(i))).collect();
        let cells = at
            .windows(2)
            .map(|w| {
                let ((e0, v0), (e1, v1)) = (w[0], w[1]);
                [e0 as f32, (e1 - e0) as f32, v0 as f32, (v1 - v0) as f32]
            })
            .collect();
        Self {
            lo_bits: (Self::node(0) as f32).to_bits() as i32,
            cells,
        }
    }

    /// The largest in-table coordinate (bits above the first node): the end of the last cell.
    #[inline(always)]
    pub(super) fn top_rel(&self) -> i32 {
        ((self.cells.len() as i32) << DEV_FRAC_BITS) - 1
    }

    /// Cell and position in it of an expectation whose `f32` bit pattern lies `rel` above the first node's
    /// (clamped to the table: the last node's values above it; the callers handle `rel < 0`).
    #[inline(always)]
    pub(super) fn cell_of(&self, rel: i32) -> (usize, f32) {
        let r = rel.clamp(0, self.top_rel());
        let t = (r & ((1 << DEV_FRAC_BITS) - 1)) as f32 * (1.0 / (1u32 << DEV_FRAC_BITS) as f32);
        ((r >> DEV_FRAC_BITS) as usize, t)
    }

    /// Expectation and variance at `mu` from the table in `f64` (the reference of [`Self::moments`]):
    /// exact below it, the last node's above it (within 2e-5 of E = 1 + 1/(6μ) and 1e-4 of Var = 2).
    #[cfg(test)]
    pub(super) fn at(&self, mu: f64) -> (f64, f64) {
        let rel = (mu as f32).to_bits() as i32 - self.lo_bits;
        if rel < 0 {
            return Self::exact(mu);
        }
        let (i, _) = self.cell_of(rel);
        let t = ((mu - Self::node(i)) / (Self::node(i + 1) - Self::node(i))).clamp(0.0, 1.0);
        let q = self.cells[i].map(f64::from);
        (q[0] + t * q[1], q[2] + t * q[3])
    }

    /// `Σ E` and `Σ Var` of the deviance terms over a window's pixels with expectations
    /// `μ = max(nf·v + b + add, 1e-9)·inv_f2` (`p` = `(nf, b, inv_f2)`): one pass, `μ` and the
    /// interpolation in `f32` (8 lanes), the sums in `f64`; the AVX2 kernel when the CPU has it
    /// (bit-identical); the rare pixels below the table exactly, after the loop.
    #[inline(always)]
    pub(super) fn moments(&self, v: &[f32], add: &[f32], p: (f64, f64, f64)) -> (f64, f64) {
        self.moments_with(v, add, p, true)
    }

    /// [`Self::moments`]; `allow_simd` allows the AVX2 kernel (used only when the CPU has AVX2 and FMA).
    #[inline(always)]
    pub(super) fn moments_with(
        &self,
        v: &[f32],
        add: &[f32],
        (nf, b, f2): (f64, f64, f64),
        allow_simd: bool,
    ) -> (f64, f64) {
        let n = v.len().min(add.len());
        let (v, add) = (&v[..n], &add[..n]);
        let mut lanes = ([0.0f64; 4], [0.0f64; 4]);
        let (start, mut below) = simd::deviance_moment_lanes::<{ DEV_FRAC_BITS as i32 }>(
            Avx2Fma::active().filter(|_| allow_simd),
            (&self.cells, self.lo_bits, self.top_rel()),
            v,
            add,
            (nf, b, f2),
            &mut lanes,
        );
        let (nf32, b32, f32_) = (nf as f32, b as f32, f2 as f32);
        let mu_at = |k: usize| (nf32 * v[k] + b32 + add[k]).max(1e-9) * f32_;
        let rel_at = |mu: f32| mu.to_bits() as i32 - self.lo_bits;
        // Whole 8-pixel chunks into lanes k mod 4 (as the kernel), then the tail into lane 0.
        let m = n / 8 * 8;
        // (The table is never empty: `build` makes `DEV_OCTAVES << DEV_SUB_BITS` cells.)
        for k in start..n {
            let rel = rel_at(mu_at(k));
            if rel < 0 {
                below = true;
                continue;
            }
            let (i, t) = self.cell_of(rel);
            let q = self.cells[i];
            let (e, var) = (q[0] + t * q[1], q[2] + t * q[3]);
            let l = if k < m { k % 4 } else { 0 };
            lanes.0[l] += f64::from(e);
            lanes.1[l] += f64::from(var);
        }
        let (mut se, mut sv) = (hsum4(lanes.0), hsum4(lanes.1));
        if below {
            for k in 0..n {
                let mu = mu_at(k);
                if rel_at(mu) < 0 {
                    let (e, var) = Self::exact(f64::from(mu));
                    se += e;
                    sv += var;
                }
            }
        }
        (se, sv)
    }
}

pub(super) fn deviance_table() -> &'static DevianceTable {
    static T: OnceLock<DevianceTable> = OnceLock::new();
    T.get_or_init(DevianceTable::build)
}
