//! The depth sweep (module docs): for every candidate depth, both channels Wiener-deconvolved with the
//! calibrated PSFs of that depth, channel 2 resampled onto channel 1 with that depth's channel map, the
//! squared difference aggregated with a Gaussian, and a streaming per-pixel minimum over the depths; then the
//! sub-step depth, its predicted noise and the confidence. Depths run in parallel, a few at a time, into
//! per-worker buffers allocated once.

use ndarray::{Array2, ArrayView2};
use rayon::prelude::*;
use realfft::num_complex::Complex;

use crate::depthmap::aligned::CostVolume;
use crate::depthmap::calibration::DepthCalibration;
use crate::depthmap::confidence::{apply_texture, curve_confidence};
use crate::depthmap::intensity::Compose;
use crate::depthmap::kernels::{blur, blurred_ones, gaussian_kernel, sample_cubic};
use crate::depthmap::minimum::{vertex_sd, Px, SIDE};
use crate::depthmap::nsr::{self, noise_variance, NsrPlan};
use crate::depthmap::spectra::{frame_spectrum, shifted_otf, FftBuf, Plans};
use crate::depthmap::{sweep_depths, DepthError, DepthParams, DepthResult, IntensityMode};
use crate::localize::deconvolve::fast_fft_len;

/// Spacing (px) of the grid on which the channel maps are evaluated and then bilinearly interpolated.
const MAP_GRID_PX: usize = 8;

/// Channel-2 px of the map-grid nodes of one plane (row-major, [`MAP_GRID_PX`] apart in channel 1).
type MapGrid = Vec<(f64, f64)>;

/// Per-depth plan: depth, channel-1 shift, NSRs and the intensity's composition.
struct DepthPlan {
    z: f64,
    shift1: (f64, f64),
    nsr: [f64; 2],
    compose: Compose,
}

/// Per-worker buffers of one depth.
struct Slot {
    fft: FftBuf,
    psf: Array2<f32>,
    r1: Vec<f32>,
    r2: Vec<f32>,
    beta: Vec<f32>,
    wgt: Vec<f32>,
    tmp: Vec<f32>,
    tmp2: Vec<f32>,
    cost: Vec<f32>,
    comp: Vec<f32>,
    grid: Vec<(f32, f32)>,
    /// Wiener filter `G_c / (hp·wp)` and effective transfer `W_c = |H_c|² / (|H_c|² + K_c)` per channel.
    g: [Vec<Complex<f32>>; 2],
    /// Fused-intensity filter `H_c* / (|H₁|² + |H₂|² + K) / (hp·wp)` per channel (empty unless fusing).
    gf: [Vec<Complex<f32>>; 2],
    wt: [Vec<f32>; 2],
    /// Cross-equalised recoveries used for the cost.
    x1: Vec<f32>,
    x2: Vec<f32>,
}

/// What every depth of one sweep shares.
struct Sweep<'c> {
    cal: &'c DepthCalibration,
    /// Channel size (rows, cols) px.
    shape: (usize, usize),
    fplans: Plans,
    /// Spectra of the two (gain-matched) frames on the canvas.
    spectra: [Vec<Complex<f32>>; 2],
    plans: Vec<DepthPlan>,
    /// NSR of the fused intensity.
    nsr_fused: f64,
    /// Map grid (channel-1 px at multiples of [`MAP_GRID_PX`] → channel-2 px) of every calibration plane.
    plane_grids: Vec<MapGrid>,
    /// Map grid nodes along x and y.
    grid_nodes: (usize, usize),
    /// Gaussian kernel of the aggregation.
    kern: Vec<f32>,
    /// Normaliser `G ∗ 1` of the cost where every pixel of the window is valid.
    wnorm: Vec<f32>,
    /// Whether the intensity is the two-channel fusion (the slots then hold its filters).
    fuse_all: bool,
    /// σ (px) of the aggregation.
    sigma_px: f64,
}

/// The sweep of [`crate::depthmap::depth_map`] without the response correction and smoothing (`depth_nm` =
/// `raw_depth_nm`), and the cost volume of the prior-aligned pass if `keep_volume`.
pub(super) fn sweep<'a>(
    cal: &DepthCalibration,
    ch1: ArrayView2<'a, f32>,
    ch2: ArrayView2<'a, f32>,
    params: &DepthParams,
    keep_volume: bool,
) -> Result<(DepthResult, Option<CostVolume>), DepthError> {
    check_channels(cal, [ch1, ch2])?;
    let depths = sweep_depths(cal, params)?;
    let nd = depths.len();
    // nd ≥ 3 (checked by sweep_depths).
    let step = depths[1] - depths[0];
    let (h, w) = cal.channel_shape;

    // Channel gain match and noise model.
    let n_px = (h * w) as f64;
    let m1 = ch1.iter().map(|&v| f64::from(v)).sum::<f64>() / n_px;
    let m2 = ch2.iter().map(|&v| f64::from(v)).sum::<f64>() / n_px;
    let gain2 = if m1 > 0.0 && m2 > 0.0 { m1 / m2 } else { 1.0 };
    let ch2s = ch2.mapv(|v| v * gain2 as f32);
    let rn = params.read_noise_e;
    let noise_var = [
        noise_variance(ch1, rn),
        noise_variance(ch2, rn) * gain2 * gain2,
    ];

    // FFT canvas and frame spectra.
    let (ph, pw) = cal.psf[0][0].dim();
    let hp = fast_fft_len(h + ph.max(16));
    let wp = fast_fft_len(w + pw.max(16));
    let fplans = Plans::new(hp, wp);
    let mut fb = fplans.buffers();
    let spectra = [
        frame_spectrum(&fplans, &mut fb, ch1.view())?,
        frame_spectrum(&fplans, &mut fb, ch2s.view())?,
    ];

    // NSR per channel per depth and the noise the filters pass.
    let noise = nsr::plan(
        cal,
        params,
        &depths,
        (&fplans, &mut fb),
        &spectra,
        noise_var,
        n_px,
    )?;
    let plans: Vec<DepthPlan> = depths
        .iter()
        .enumerate()
        .map(|(j, &z)| DepthPlan {
            z,
            shift1: cal.shift1_at(z),
            nsr: [noise.nsr[0][j], noise.nsr[1][j]],
            compose: Compose::at(params.intensity, z, cal.focus_nm, step),
        })
        .collect();

    let (plane_grids, grid_nodes) = map_grids(cal);
    let kern = gaussian_kernel(params.sigma_px);
    let wnorm = blurred_ones(h, w, &kern);
    let sw = Sweep {
        cal,
        shape: (h, w),
        fplans,
        spectra,
        plans,
        nsr_fused: noise.fused,
        plane_grids,
        grid_nodes,
        kern,
        wnorm,
        fuse_all: params.intensity == IntensityMode::Fused,
        sigma_px: params.sigma_px,
    };
    let (state, volume) = sw.run(keep_volume)?;
    let maps = sw.read_out(&state, &depths, &noise, params.fit_half_width_nm, noise_var);
    let res = DepthResult {
        depth_nm: maps.raw.clone(),
        raw_depth_nm: maps.raw,
        intensity: maps.intensity,
        confidence: maps.confidence,
        depths_nm: depths,
        nsr: noise.nsr,
        noise_gain: noise.gains,
        noise_var,
        channel2_gain: gain2,
        canvas_px: (hp, wp),
        response: None,
        min_cost: maps.min_cost,
        texture_var: maps.texture_var,
        intensity_nsr: noise.fused,
        depth_sd_nm: maps.depth_sd,
    };
    let vol = keep_volume.then(|| CostVolume {
        beta: volume,
        nd,
        h,
        w,
        z0: res.depths_nm[0],
        step,
        corr_area: noise.corr_area,
    });
    Ok((res, vol))
}

/// Both channel images must have the calibration's channel size and finite pixels.
fn check_channels(cal: &DepthCalibration, chans: [ArrayView2<f32>; 2]) -> Result<(), DepthError> {
    let (h, w) = cal.channel_shape;
    for (i, ch) in chans.iter().enumerate() {
        if ch.dim() != (h, w) {
            return Err(DepthError::FrameSize {
                channel: i + 1,
                got_rows: ch.nrows(),
                got_cols: ch.ncols(),
                rows: h,
                cols: w,
            });
        }
        if let Some(((r, c), _)) = ch.indexed_iter().find(|(_, v)| !v.is_finite()) {
            return Err(DepthError::NonFinite {
                channel: i + 1,
                row: r,
                col: c,
            });
        }
    }
    Ok(())
}

/// Map grids per calibration plane: channel-1 px p (grid nodes at multiples of [`MAP_GRID_PX`]) →
/// `M_k(p + s1(z_k))` in channel-2 px, interpolated per depth between planes; and the grid's node counts
/// (x, y).
fn map_grids(cal: &DepthCalibration) -> (Vec<MapGrid>, (usize, usize)) {
    let (h, w) = cal.channel_shape;
    let gx = w.div_ceil(MAP_GRID_PX) + 1;
    let gy = h.div_ceil(MAP_GRID_PX) + 1;
    let grids = (0..cal.z_nm.len())
        .into_par_iter()
        .map(|k| {
            let s = cal.shift1_px[k];
            let mut g = Vec::with_capacity(gx * gy);
            for i in 0..gy {
                for jx in 0..gx {
                    let (x, y) = ((jx * MAP_GRID_PX) as f64, (i * MAP_GRID_PX) as f64);
                    let m = cal.maps[k].apply(x + s.0, y + s.1);
                    g.push((m.x, m.y));
                }
            }
            g
        })
        .collect();
    (grids, (gx, gy))
}

impl Sweep<'_> {
    /// Buffers of one worker.
    fn slot(&self) -> Slot {
        let (h, w) = self.shape;
        let (ph, pw) = self.cal.psf[0][0].dim();
        let (gx, gy) = self.grid_nodes;
        let n = self.fplans.hp * self.fplans.wc();
        Slot {
            fft: self.fplans.buffers(),
            psf: Array2::zeros((ph, pw)),
            r1: vec![0.0; h * w],
            r2: vec![0.0; h * w],
            beta: vec![0.0; h * w],
            wgt: vec![0.0; h * w],
            tmp: vec![0.0; h * w],
            tmp2: vec![0.0; h * w],
            cost: vec![0.0; h * w],
            comp: vec![0.0; h * w],
            grid: vec![(0.0, 0.0); gx * gy],
            g: [
                vec![Complex::new(0.0, 0.0); n],
                vec![Complex::new(0.0, 0.0); n],
            ],
            gf: if self.fuse_all {
                [
                    vec![Complex::new(0.0, 0.0); n],
                    vec![Complex::new(0.0, 0.0); n],
                ]
            } else {
                [Vec::new(), Vec::new()]
            },
            wt: [vec![0.0; n], vec![0.0; n]],
            x1: vec![0.0; h * w],
            x2: vec![0.0; h * w],
        }
    }

    /// Every depth, a few at a time in parallel, reduced into the streaming per-pixel minimum; returns it
    /// and, if `keep_volume`, the unaggregated cost of every depth (NaN where channel 2 is missing).
    fn run(&self, keep_volume: bool) -> Result<(Vec<Px>, Vec<f32>), DepthError> {
        let (h, w) = self.shape;
        let nd = self.plans.len();
        let nthreads = rayon::current_num_threads().max(1);
        let nslots = nthreads.min(nd);
        let mut slots: Vec<Slot> = (0..nslots).map(|_| self.slot()).collect();
        let mut state = vec![Px::new(); h * w];
        let mut volume = if keep_volume {
            vec![f32::NAN; nd * h * w]
        } else {
            Vec::new()
        };
        let mut j0 = 0;
        while j0 < nd {
            let n = (nd - j0).min(nslots);
            slots[..n]
                .par_iter_mut()
                .enumerate()
                .try_for_each(|(i, s)| self.process(j0 + i, s))?;
            for (i, s) in slots[..n].iter().enumerate() {
                let j = (j0 + i) as u32;
                if keep_volume {
                    let dst = &mut volume[j as usize * h * w..(j as usize + 1) * h * w];
                    for ((d, &b), &wv) in dst.iter_mut().zip(&s.beta).zip(&s.wgt) {
                        *d = if wv > 0.0 { b } else { f32::NAN };
                    }
                }
                state
                    .par_chunks_mut(w)
                    .zip(s.cost.par_chunks(w).zip(s.comp.par_chunks(w)))
                    .for_each(|(st, (f, cp))| {
                        for ((p, &fv), &cv) in st.iter_mut().zip(f).zip(cp) {
                            let fv = if fv.is_finite() { fv } else { f32::MAX };
                            p.update(j, fv, cv);
                        }
                    });
            }
            j0 += n;
        }
        Ok((state, volume))
    }

    /// Depth `j` into the slot `s`: both channels' filters at that depth, the recoveries, channel 2
    /// resampled onto channel 1, the squared difference aggregated into `s.cost` and the intensity candidate
    /// `s.comp`.
    fn process(&self, j: usize, s: &mut Slot) -> Result<(), DepthError> {
        let dp = &self.plans[j];
        let fuse = dp.compose == Compose::Fused;
        self.transfers(dp, s)?;
        self.filters(dp, fuse, s);
        self.recover(fuse, s)?;
        self.interpolate_grid(dp, s);
        let any_invalid = self.match_channels(dp, s);
        if any_invalid && fuse {
            self.channel1_fallback(s)?;
        }
        self.aggregate(any_invalid, s);
        Ok(())
    }

    /// The transfer functions `H_c` of both channels' interpolated PSFs at the depth into `s.g`; channel 1's
    /// origin moved by its cubic translation so that its recovery is in the reference frame.
    fn transfers(&self, dp: &DepthPlan, s: &mut Slot) -> Result<(), DepthError> {
        let cal = self.cal;
        for c in 0..2 {
            cal.psf_at(c, dp.z, &mut s.psf);
            let origin = if c == 0 {
                (
                    cal.origin_px[0].0 - dp.shift1.1,
                    cal.origin_px[0].1 - dp.shift1.0,
                )
            } else {
                cal.origin_px[1]
            };
            shifted_otf(&self.fplans, &mut s.fft, &s.psf, origin, &mut s.g[c])?;
        }
        Ok(())
    }

    /// Filters from the transfers `H_c` held in `s.g`: Wiener `G_c` (in place), effective transfer `W_c` and,
    /// for the fused intensity, `H_c* / (|H₁|² + |H₂|² + K)`; all scaled for the unnormalised inverse FFT.
    fn filters(&self, dp: &DepthPlan, fuse: bool, s: &mut Slot) {
        let (hp, wp) = (self.fplans.hp, self.fplans.wp);
        let scale = 1.0 / (hp as f64 * wp as f64);
        let (k1, k2, kf) = (dp.nsr[0] as f32, dp.nsr[1] as f32, self.nsr_fused as f32);
        let sc = scale as f32;
        let [g1, g2] = &mut s.g;
        let [w1, w2] = &mut s.wt;
        let [f1, f2] = &mut s.gf;
        for idx in 0..hp * self.fplans.wc() {
            let (a, b) = (g1[idx], g2[idx]);
            let (p1, p2) = (a.norm_sqr(), b.norm_sqr());
            let (d1, d2) = (p1 + k1, p2 + k2);
            if d1 > 0.0 {
                g1[idx] = a.conj() * (sc / d1);
                w1[idx] = p1 / d1;
            } else {
                g1[idx] = Complex::new(0.0, 0.0);
                w1[idx] = 0.0;
            }
            if d2 > 0.0 {
                g2[idx] = b.conj() * (sc / d2);
                w2[idx] = p2 / d2;
            } else {
                g2[idx] = Complex::new(0.0, 0.0);
                w2[idx] = 0.0;
            }
            if fuse {
                let df = p1 + p2 + kf;
                let inv = if df > 0.0 { sc / df } else { 0.0 };
                f1[idx] = a.conj() * inv;
                f2[idx] = b.conj() * inv;
            }
        }
    }

    /// Recoveries: the intensity parts (plain Wiener or the fused filter's share of each channel) into
    /// `s.r1`, `s.r2`, and the cross-equalised recoveries of the cost into `s.x1`, `s.x2`: channel c's
    /// recovery low-passed by the other channel's effective transfer, so that both have the transfer `W₁·W₂`
    /// at the true depth.
    fn recover(&self, fuse: bool, s: &mut Slot) -> Result<(), DepthError> {
        let (h, w) = self.shape;
        for (c, cross) in [(0usize, false), (1, false), (0, true), (1, true)] {
            let spec = &self.spectra[c];
            let g = if fuse && !cross { &s.gf[c] } else { &s.g[c] };
            let wo = &s.wt[1 - c];
            for (idx, v) in s.fft.spec.iter_mut().enumerate() {
                let mut x = spec[idx] * g[idx];
                if cross {
                    x *= wo[idx];
                }
                *v = x;
            }
            let out = match (c, cross) {
                (0, false) => &mut s.r1,
                (1, false) => &mut s.r2,
                (0, true) => &mut s.x1,
                _ => &mut s.x2,
            };
            self.fplans.inverse(&mut s.fft, h, |r, row| {
                out[r * w..(r + 1) * w].copy_from_slice(&row[..w]);
            })?;
        }
        Ok(())
    }

    /// The map grid of the depth into `s.grid`, interpolated between its bracketing calibration planes.
    fn interpolate_grid(&self, dp: &DepthPlan, s: &mut Slot) {
        let (lo, t) = self.cal.bracket(dp.z);
        for (g, (a, b)) in s
            .grid
            .iter_mut()
            .zip(self.plane_grids[lo].iter().zip(&self.plane_grids[lo + 1]))
        {
            *g = (
                (a.0 + t * (b.0 - a.0)) as f32,
                (a.1 + t * (b.1 - a.1)) as f32,
            );
        }
    }

    /// Channel 2 resampled at the mapped point of every reference pixel: the squared difference of the
    /// cross-equalised recoveries into `s.beta` (weight `s.wgt` = 1), the intensity candidate into `s.comp`;
    /// where the point falls outside channel 2 the weight is 0 and the candidate channel 1's. Returns whether
    /// any pixel fell outside.
    fn match_channels(&self, dp: &DepthPlan, s: &mut Slot) -> bool {
        let (h, w) = self.shape;
        let (gx, gy) = self.grid_nodes;
        let mut any_invalid = false;
        let inv_g = 1.0 / MAP_GRID_PX as f32;
        for r in 0..h {
            let yc = r as f32 + 0.5;
            let gyf = yc * inv_g;
            let iy = (gyf as usize).min(gy - 2);
            let ty = gyf - iy as f32;
            for c in 0..w {
                let xc = c as f32 + 0.5;
                let gxf = xc * inv_g;
                let ix = (gxf as usize).min(gx - 2);
                let tx = gxf - ix as f32;
                let g00 = s.grid[iy * gx + ix];
                let g01 = s.grid[iy * gx + ix + 1];
                let g10 = s.grid[(iy + 1) * gx + ix];
                let g11 = s.grid[(iy + 1) * gx + ix + 1];
                let qx = (1.0 - ty) * ((1.0 - tx) * g00.0 + tx * g01.0)
                    + ty * ((1.0 - tx) * g10.0 + tx * g11.0);
                let qy = (1.0 - ty) * ((1.0 - tx) * g00.1 + tx * g01.1)
                    + ty * ((1.0 - tx) * g10.1 + tx * g11.1);
                let i = r * w + c;
                let v1 = s.r1[i];
                match (
                    sample_cubic(&s.x2, h, w, qx - 0.5, qy - 0.5),
                    sample_cubic(&s.r2, h, w, qx - 0.5, qy - 0.5),
                ) {
                    (Some(u2), Some(v2)) => {
                        let d = s.x1[i] - u2;
                        s.beta[i] = d * d;
                        s.wgt[i] = 1.0;
                        s.comp[i] = dp.compose.value(v1, v2);
                    }
                    _ => {
                        any_invalid = true;
                        s.beta[i] = 0.0;
                        s.wgt[i] = 0.0;
                        s.comp[i] = v1;
                    }
                }
            }
        }
        any_invalid
    }

    /// Where channel 2 is not available, channel 1's own Wiener recovery instead of its fused share.
    fn channel1_fallback(&self, s: &mut Slot) -> Result<(), DepthError> {
        let (h, w) = self.shape;
        let spec = &self.spectra[0];
        for (idx, v) in s.fft.spec.iter_mut().enumerate() {
            *v = spec[idx] * s.g[0][idx];
        }
        let (comp, wgt) = (&mut s.comp, &s.wgt);
        self.fplans.inverse(&mut s.fft, h, |r, row| {
            for x in 0..w {
                if wgt[r * w + x] == 0.0 {
                    comp[r * w + x] = row[x];
                }
            }
        })?;
        Ok(())
    }

    /// The Gaussian aggregation of `s.beta` into `s.cost`, normalised by the valid part of each window
    /// (infinite where less than 1e-3 of it is valid).
    fn aggregate(&self, any_invalid: bool, s: &mut Slot) {
        let (h, w) = self.shape;
        blur(&s.beta, &mut s.cost, &mut s.tmp, h, w, &self.kern);
        let norm: &[f32] = if any_invalid {
            blur(&s.wgt, &mut s.tmp2, &mut s.tmp, h, w, &self.kern);
            &s.tmp2
        } else {
            &self.wnorm
        };
        for (f, &n) in s.cost.iter_mut().zip(norm) {
            *f = if n > 1e-3 { *f / n } else { f32::INFINITY };
        }
    }

    /// The per-pixel maps from the streaming minimum `state` over the sweep `depths`: the depth refined by the
    /// parabola over ±`fit_half_width_nm`, its predicted sd, the intensity, the minimum cost and the
    /// confidence (curve contrast × texture).
    fn read_out(
        &self,
        state: &[Px],
        depths: &[f64],
        noise: &NsrPlan,
        fit_half_width_nm: f64,
        noise_var: [f64; 2],
    ) -> Maps {
        let (h, w) = self.shape;
        let nd = depths.len();
        let step = depths[1] - depths[0];
        let sigma = self.sigma_px;
        let fit_n = ((fit_half_width_nm / step).round() as usize).clamp(1, SIDE);
        let n_eff = 4.0 * std::f64::consts::PI * sigma * sigma;
        let zscale = (n_eff / 2.0).sqrt();
        let mut raw = Array2::<f32>::zeros((h, w));
        let mut inten = Array2::<f32>::zeros((h, w));
        let mut conf = Array2::<f32>::zeros((h, w));
        let mut min_cost = Array2::<f32>::zeros((h, w));
        let mut depth_sd = Array2::<f32>::zeros((h, w));
        for (i, p) in state.iter().enumerate() {
            let (r, c) = (i / w, i % w);
            let (delta, curv, k) = p.vertex(fit_n, 1.0);
            depth_sd[[r, c]] = if p.best < f32::MAX {
                vertex_sd(p.best, noise.corr_area[p.j as usize], n_eff, curv, k, step)
            } else {
                f32::INFINITY
            };
            raw[[r, c]] = (depths[p.j as usize] + delta * step) as f32;
            inten[[r, c]] = p.inten;
            min_cost[[r, c]] = p.best;
            conf[[r, c]] = curve_confidence(p, nd, zscale);
        }
        // Texture confidence: local variance of the composed intensity over the aggregation window, minus the
        // noise the chosen filter passes, relative to the squared local mean (module docs).
        let passed_noise = |i: usize| {
            let j = state[i].j as usize;
            self.plans[j].compose.noise_var(
                [noise.gains[0][j], noise.gains[1][j]],
                noise_var,
                noise.fused_var[j],
            )
        };
        let texture_var = apply_texture(&inten, &self.kern, passed_noise, &mut conf);
        Maps {
            raw,
            intensity: inten,
            confidence: conf,
            min_cost,
            depth_sd,
            texture_var,
        }
    }
}

/// The per-pixel maps of one sweep.
struct Maps {
    raw: Array2<f32>,
    intensity: Array2<f32>,
    confidence: Array2<f32>,
    min_cost: Array2<f32>,
    depth_sd: Array2<f32>,
    texture_var: Array2<f32>,
}
