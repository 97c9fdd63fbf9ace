//! Spline PSF and joint biplane MLE against independent truth: the analytic pupil-model PSF (`ckm::instrument::psf`) as
//! the "experimental" stack, Poisson data simulated from that analytic model (not from the spline), and the
//! Cramér–Rao bound computed from the analytic model's own derivatives.

// Parameter vectors ([x, y, z, …]) are indexed together with their bounds.
#![allow(clippy::needless_range_loop)]

use std::sync::Arc;

use ckm::instrument::psf::{Deriv, PsfModel, PsfScratch, PsfSpectrum, PupilParams};
use ckm::localize::fit::spline_mle::{
    Centre, ChannelGeometry, JointFitter, JointWindows, MleOptions, N_PARAMS,
};
use ckm::localize::fit::FitStatus;
use ckm::profile::spline::{SplineModel, SplinePsf};
use ckm::util::geometry::Rect;
use ndarray::Array2;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, Poisson};

const PIX: f64 = 162.5;
const OFFSETS: [f64; 2] = [-3850.0, 3850.0];
const STACK_W: usize = 31;
const ORIGIN: f64 = 15.5;
const Z0: f64 = -1500.0;
const DZ: f64 = 100.0;
const NZ: usize = 31;
/// Channel 2 = A·channel 1 + t (px).
const A: [[f64; 2]; 2] = [[1.004, 0.007], [-0.006, 0.998]];
const T: (f64, f64) = (1.3, -0.8);

struct Affine;
impl ChannelGeometry for Affine {
    fn centres(&self, x: f64, y: f64, _z: f64) -> [Centre; 2] {
        let p2 = (
            A[0][0] * x + A[0][1] * y + T.0,
            A[1][0] * x + A[1][1] * y + T.1,
        );
        [
            ((x, y), [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
            (p2, [[A[0][0], A[0][1], 0.0], [A[1][0], A[1][1], 0.0]]),
        ]
    }
}

struct Optics {
    models: [PsfModel; 2],
    scratch: [PsfScratch; 2],
}

impl Optics {
    fn new(alpha: f64) -> Self {
        let p = PupilParams::cubic(0.5, 1.0, 532.0, alpha, 0.0);
        let m = |c: usize| {
            PsfModel::new(
                &p,
                PIX,
                Z0 - 600.0 - OFFSETS[c],
                Z0 + NZ as f64 * DZ + 600.0 - OFFSETS[c],
                64,
            )
            .unwrap()
        };
        let models = [m(0), m(1)];
        let scratch = [models[0].scratch(), models[1].scratch()];
        Self { models, scratch }
    }

    fn spec(&mut self, c: usize, z: f64, with_z: bool) -> PsfSpectrum {
        self.models[c].spectrum(z - OFFSETS[c], with_z, &mut self.scratch[c])
    }

    /// Render channel `c` (emitter at `(x, y)` px) into `roi`.
    fn render(
        &mut self,
        c: usize,
        spec: &PsfSpectrum,
        x: f64,
        y: f64,
        roi: &Rect,
        d: Deriv,
    ) -> Vec<f64> {
        let mut out = vec![0.0; roi.width * roi.height];
        self.models[c]
            .render_roi(
                spec,
                x * PIX,
                y * PIX,
                roi,
                d,
                &mut self.scratch[c],
                &mut out,
            )
            .unwrap();
        out
    }

    /// Stack of channel `c`: emitter at window point (ORIGIN, ORIGIN), planes of unit sum.
    fn stack(&mut self, c: usize) -> Vec<Array2<f32>> {
        let roi = Rect {
            x: 0,
            y: 0,
            width: STACK_W,
            height: STACK_W,
        };
        (0..NZ)
            .map(|k| {
                let spec = self.spec(c, Z0 + k as f64 * DZ, false);
                let v = self.render(c, &spec, ORIGIN, ORIGIN, &roi, Deriv::Value);
                let s: f64 = v.iter().sum();
                Array2::from_shape_fn((STACK_W, STACK_W), |(r, q)| (v[r * STACK_W + q] / s) as f32)
            })
            .collect()
    }

    /// Energy of channel `c` in the stack window at depth z (the stack's normalisation).
    fn stack_sum(&mut self, c: usize, z: f64) -> f64 {
        let roi = Rect {
            x: 0,
            y: 0,
            width: STACK_W,
            height: STACK_W,
        };
        let spec = self.spec(c, z, false);
        self.render(c, &spec, ORIGIN, ORIGIN, &roi, Deriv::Value)
            .iter()
            .sum()
    }
}

fn spline_model(optics: &mut Optics) -> SplineModel {
    let z: Vec<f64> = (0..NZ).map(|k| Z0 + k as f64 * DZ).collect();
    let stacks = vec![optics.stack(0), optics.stack(1)];
    SplineModel::build(&stacks, &z, [(ORIGIN, ORIGIN); 2], 0.5, 0.0).unwrap()
}

#[test]
fn spline_matches_the_analytic_psf_between_samples() {
    let mut o = Optics::new(3.0);
    let model = spline_model(&mut o);
    let sp: &SplinePsf = &model.psf[0];
    let roi = Rect {
        x: 0,
        y: 0,
        width: STACK_W,
        height: STACK_W,
    };
    let mut worst = 0.0f64;
    let mut worst_dz = 0.0f64;
    // Off-grid sub-pixel positions and depths between planes.
    for &(fx, fy, z) in &[
        (0.31, 0.77, -1234.0),
        (0.5, 0.5, -450.0),
        (0.93, 0.12, 555.0),
        (0.2, 0.6, 1271.0),
    ] {
        let (x, y) = (ORIGIN + fx, ORIGIN + fy);
        let spec = o.spec(0, z, true);
        let norm = o.stack_sum(0, z);
        let truth = o.render(0, &spec, x, y, &roi, Deriv::Value);
        let dz = o.render(0, &spec, x, y, &roi, Deriv::Z);
        let peak = truth.iter().cloned().fold(0.0, f64::max) / norm;
        let dzmax = dz.iter().map(|v| v.abs()).fold(0.0, f64::max) / norm;
        let mut out = ckm::profile::spline::PsfWindow::default();
        let mut s = ckm::profile::spline::SplineScratch::default();
        // Compare on the central 21×21 pixels (the stack window edge is outside the model).
        sp.eval_window(x, y, z, 0, 0, STACK_W, STACK_W, &mut out, &mut s);
        for r in 5..26 {
            for q in 5..26 {
                let i = r * STACK_W + q;
                worst = worst.max((f64::from(out.v[i]) - truth[i] / norm).abs() / peak);
                // Analytic ∂/∂z of the unnormalised PSF; the normalisation changes far less over 100 nm.
                worst_dz = worst_dz.max((f64::from(out.dz[i]) - dz[i] / norm).abs() / dzmax);
            }
        }
    }
    assert!(worst < 0.01, "spline value error {worst:.4} of the peak");
    assert!(
        worst_dz < 0.06,
        "spline ∂/∂z error {worst_dz:.4} of the largest"
    );
}

/// One simulated spot: windows, truth.
struct Spot {
    data: [Vec<f32>; 2],
    /// Noise-free expectation of `data` (e⁻).
    mu: [Vec<f64>; 2],
    corner: [(i64, i64); 2],
    truth: [f64; N_PARAMS],
}

#[allow(clippy::too_many_arguments)]
fn simulate_spot(
    o: &mut Optics,
    fitter: &JointFitter<Affine>,
    truth: (f64, f64, f64),
    photons: f64,
    bg: f64,
    rng: &mut ChaCha8Rng,
    extra: Option<(f64, f64, f64)>,
    read_var: Option<&[f32]>,
) -> Spot {
    let w = fitter.options().window_px;
    let g = Affine;
    let mut data: [Vec<f32>; 2] = [vec![], vec![]];
    let mut mus: [Vec<f64>; 2] = [vec![], vec![]];
    let mut corner = [(0, 0); 2];
    let mut pn = 0.0;
    for c in 0..2 {
        let cr = fitter
            .window_corner(c, truth.0, truth.1, truth.2, 128, 128)
            .unwrap();
        corner[c] = cr;
        let roi = Rect {
            x: cr.0 as usize,
            y: cr.1 as usize,
            width: w,
            height: w,
        };
        let mut mu = vec![bg; w * w];
        let mut add = |o: &mut Optics, e: (f64, f64, f64), n: f64| {
            let (p, _) = g.centres(e.0, e.1, e.2)[c];
            let spec = o.spec(c, e.2, false);
            let norm = o.stack_sum(c, e.2);
            let v = o.render(c, &spec, p.0, p.1, &roi, Deriv::Value);
            for i in 0..w * w {
                mu[i] += 0.5 * n * v[i] / norm;
            }
        };
        add(o, truth, photons);
        if let Some(e) = extra {
            add(o, e, photons);
        }
        pn = photons;
        data[c] = mu
            .iter()
            .enumerate()
            .map(|(i, &m)| {
                let k = if m > 0.0 {
                    Poisson::new(m).unwrap().sample(rng)
                } else {
                    0.0
                };
                let r = match read_var {
                    Some(v) => Normal::new(0.0, f64::from(v[i]).sqrt())
                        .unwrap()
                        .sample(rng),
                    None => 0.0,
                };
                (k + r) as f32
            })
            .collect();
        mus[c] = mu;
    }
    Spot {
        data,
        mu: mus,
        corner,
        truth: [truth.0, truth.1, truth.2, pn, bg, bg],
    }
}

fn windows<'a>(s: &'a Spot, side: usize, var: Option<&'a [f32]>) -> JointWindows<'a> {
    JointWindows {
        data: [&s.data[0], &s.data[1]],
        var_map: [var, var],
        var_e2: [0.0, 0.0],
        known: [None, None],
        corner: s.corner,
        side,
    }
}

/// Analytic-model CRLB of (x, y, z) for a spot at the truth on the fit windows (independent of the spline).
fn analytic_crlb(o: &mut Optics, fitter: &JointFitter<Affine>, s: &Spot) -> [f64; 3] {
    let w = fitter.options().window_px;
    let g = Affine;
    let t = s.truth;
    let (mut nu, mut d): (Vec<f64>, [Vec<f64>; 6]) = (vec![], Default::default());
    for c in 0..2 {
        let roi = Rect {
            x: s.corner[c].0 as usize,
            y: s.corner[c].1 as usize,
            width: w,
            height: w,
        };
        let ((px, py), jac) = g.centres(t[0], t[1], t[2])[c];
        let spec = o.spec(c, t[2], true);
        let norm = o.stack_sum(c, t[2]);
        let dn = (o.stack_sum(c, t[2] + 1.0) - o.stack_sum(c, t[2] - 1.0)) / 2.0;
        let v = o.render(c, &spec, px, py, &roi, Deriv::Value);
        let vx = o.render(c, &spec, px, py, &roi, Deriv::X);
        let vy = o.render(c, &spec, px, py, &roi, Deriv::Y);
        let vz = o.render(c, &spec, px, py, &roi, Deriv::Z);
        let nf = 0.5 * t[3];
        for i in 0..w * w {
            nu.push(nf * v[i] / norm + t[4 + c]);
            // Deriv::X/Y are per nm of emitter position: × PIX per px.
            let (ax, ay) = (vx[i] * PIX / norm, vy[i] * PIX / norm);
            d[0].push(nf * (ax * jac[0][0] + ay * jac[1][0]));
            d[1].push(nf * (ax * jac[0][1] + ay * jac[1][1]));
            d[2].push(nf * (vz[i] / norm - v[i] * dn / (norm * norm)));
            d[3].push(0.5 * v[i] / norm);
            d[4].push(if c == 0 { 1.0 } else { 0.0 });
            d[5].push(if c == 1 { 1.0 } else { 0.0 });
        }
    }
    let refs: Vec<&[f64]> = d.iter().map(|v| &v[..]).collect();
    let f = ckm::instrument::crlb::fisher_poisson(&nu, &refs);
    let b = ckm::instrument::crlb::bounds_from_fisher(&f);
    [b[0].unwrap(), b[1].unwrap(), b[2].unwrap()]
}

fn std_mean(v: &[f64]) -> (f64, f64) {
    let n = v.len() as f64;
    let m = v.iter().sum::<f64>() / n;
    let s = (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0)).sqrt();
    (m, s)
}

#[test]
fn joint_mle_is_unbiased_efficient_and_reports_the_crlb() {
    let mut o = Optics::new(3.0);
    let model = Arc::new(spline_model(&mut o));
    let opts = MleOptions {
        window_px: 19,
        ..MleOptions::default()
    };
    let fitter = JointFitter::new(model, Affine, opts).unwrap();
    let mut s = fitter.scratch();
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    for &z in &[-900.0, 250.0] {
        let (mut ex, mut ey, mut ez) = (vec![], vec![], vec![]);
        let mut rep = [0.0; 3];
        let mut gof = vec![];
        let n = 150;
        let mut ana = [0.0; 3];
        for k in 0..n {
            let t = (
                40.0 + 0.37 * (k % 7) as f64 / 7.0,
                41.0 + 0.61 * (k % 5) as f64 / 5.0,
                z,
            );
            let spot = simulate_spot(&mut o, &fitter, t, 3000.0, 3.0, &mut rng, None, None);
            if k == 0 {
                ana = analytic_crlb(&mut o, &fitter, &spot);
            }
            // Start off the truth as a Gaussian pipeline would be: 0.3 px, 150 nm.
            let f = fitter.fit(
                &windows(&spot, 19, None),
                (t.0 + 0.3, t.1 - 0.3, z + 150.0),
                &mut s,
            );
            assert_eq!(f.status, FitStatus::Converged, "{f:?}");
            ex.push((f.params[0] - t.0) / f.crlb[0]);
            ey.push((f.params[1] - t.1) / f.crlb[1]);
            ez.push((f.params[2] - t.2) / f.crlb[2]);
            for i in 0..3 {
                rep[i] += f.crlb[i] / n as f64;
            }
            gof.push(f.gof_z);
        }
        // The fit's own CRLB (spline Fisher matrix) equals the analytic bound.
        for i in 0..3 {
            assert!(
                (rep[i] / ana[i] - 1.0).abs() < 0.08,
                "z {z}: reported {:?} vs analytic {:?}",
                rep,
                ana
            );
        }
        // Errors / reported uncertainty: mean ≈ 0 (no bias), std ≈ 1 (efficient and calibrated).
        for (name, e) in [("x", &ex), ("y", &ey), ("z", &ez)] {
            let (m, sd) = std_mean(e);
            assert!(m.abs() < 0.3, "z {z}: {name} bias {m:.3} σ");
            assert!(
                (0.85..1.18).contains(&sd),
                "z {z}: {name} error/crlb std {sd:.3}"
            );
        }
        let (gm, gs) = std_mean(&gof);
        assert!(
            gm.abs() < 1.0 && gs < 1.6,
            "gof of correct model: mean {gm:.2}, std {gs:.2}"
        );
    }
}

/// Fits on a pixel mask (`mask_pixels`: the most informative pixels of the window) stay unbiased and
/// calibrated, lose little information against the whole window (reported CRLB), and a bad start is still
/// recovered.
#[test]
fn masked_fits_are_unbiased_calibrated_and_nearly_as_precise() {
    let mut o = Optics::new(3.0);
    let model = Arc::new(spline_model(&mut o));
    let full = JointFitter::new(
        model.clone(),
        Affine,
        MleOptions {
            window_px: 19,
            ..MleOptions::default()
        },
    )
    .unwrap();
    let masked = JointFitter::new(
        model,
        Affine,
        MleOptions {
            window_px: 19,
            mask_pixels: 220,
            ..MleOptions::default()
        },
    )
    .unwrap();
    let (mut sf, mut sm) = (full.scratch(), masked.scratch());
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    for &z in &[-700.0, 400.0] {
        let (mut ex, mut ey, mut ez) = (vec![], vec![], vec![]);
        let (mut rep_f, mut rep_m) = ([0.0; 3], [0.0; 3]);
        let n = 150;
        for k in 0..n {
            let t = (
                40.0 + 0.37 * (k % 7) as f64 / 7.0,
                41.0 + 0.61 * (k % 5) as f64 / 5.0,
                z,
            );
            let spot = simulate_spot(&mut o, &masked, t, 3000.0, 3.0, &mut rng, None, None);
            let w = windows(&spot, 19, None);
            let start = (t.0 + 0.3, t.1 - 0.3, z + 150.0);
            let fm = masked.fit(&w, start, &mut sm);
            let ff = full.fit(&w, start, &mut sf);
            assert_eq!(fm.status, FitStatus::Converged, "{fm:?}");
            ex.push((fm.params[0] - t.0) / fm.crlb[0]);
            ey.push((fm.params[1] - t.1) / fm.crlb[1]);
            ez.push((fm.params[2] - t.2) / fm.crlb[2]);
            for i in 0..3 {
                rep_m[i] += fm.crlb[i] / n as f64;
                rep_f[i] += ff.crlb[i] / n as f64;
            }
        }
        for i in 0..3 {
            let r = rep_m[i] / rep_f[i];
            assert!(
                (1.0..1.15).contains(&r),
                "z {z}: masked / whole-window CRLB {r:.3} (axis {i}: {rep_m:?} vs {rep_f:?})"
            );
        }
        for (name, e) in [("x", &ex), ("y", &ey), ("z", &ez)] {
            let (m, sd) = std_mean(e);
            assert!(m.abs() < 0.3, "z {z}: masked {name} bias {m:.3} σ");
            assert!(
                (0.85..1.18).contains(&sd),
                "z {z}: masked {name} error/crlb std {sd:.3}"
            );
        }
    }
    // A start 1.2 µm off in z: the search runs on the whole windows, the final fit on the mask.
    let t = (40.4, 40.3, 700.0);
    let spot = simulate_spot(&mut o, &masked, t, 4000.0, 2.0, &mut rng, None, None);
    let f = masked.fit(&windows(&spot, 19, None), (t.0, t.1, -1400.0), &mut sm);
    assert_eq!(f.status, FitStatus::Converged);
    assert!(
        (f.params[2] - t.2).abs() < 4.0 * f.crlb[2],
        "z {} vs {}",
        f.params[2],
        t.2
    );
    assert!((f.params[0] - t.0).abs() < 4.0 * f.crlb[0]);
    // The coarse z search path on masks (scan on the whole windows, then the fit on the mask of the best
    // depth): with a small iteration budget a start 2.5 µm off does not converge, the search does.
    let short = JointFitter::new(
        masked.model().clone().into(),
        Affine,
        MleOptions {
            window_px: 19,
            mask_pixels: 220,
            max_iterations: 5,
            ..MleOptions::default()
        },
    )
    .unwrap();
    let mut searched = 0;
    for (k, &z) in [-1100.0, -900.0, 1000.0].iter().enumerate() {
        let t = (40.1 + 0.1 * k as f64, 40.6, z);
        let spot = simulate_spot(&mut o, &short, t, 4000.0, 2.0, &mut rng, None, None);
        let zs = if z < 0.0 { 1500.0 } else { -1500.0 };
        let f = short.fit(&windows(&spot, 19, None), (t.0, t.1, zs), &mut sm);
        searched += usize::from(f.searched);
        assert!(
            (f.params[2] - t.2).abs() < 4.0 * f.crlb[2],
            "z {} vs {} ({f:?})",
            f.params[2],
            t.2
        );
    }
    assert_eq!(searched, 3, "the search was not used");
}

/// The final Newton step (`MleOptions::final_step`) ends fits with fewer model evaluations at the same
/// answer: positions within a small fraction of the CRLB of fully converged fits, the same uncertainties,
/// and log-likelihood, deviance and significance moved to the returned parameters by the predicted gain.
#[test]
fn final_newton_step_saves_evaluations_without_moving_the_fit() {
    let mut o = Optics::new(3.0);
    let model = Arc::new(spline_model(&mut o));
    let opts = |final_step: f64, tolerance: f64| MleOptions {
        window_px: 19,
        final_step,
        tolerance,
        ..MleOptions::default()
    };
    let fs = MleOptions::default().final_step;
    let quick = JointFitter::new(model.clone(), Affine, opts(fs, 1e-3)).unwrap();
    let tight = JointFitter::new(model.clone(), Affine, opts(0.0, 1e-9)).unwrap();
    let plain = JointFitter::new(model, Affine, opts(0.0, 1e-3)).unwrap();
    let (mut sq, mut st, mut sp) = (quick.scratch(), tight.scratch(), plain.scratch());
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    // Iterations (= model evaluations after the start's) with and without the final step.
    let (mut it_q, mut it_p) = (0u32, 0u32);
    let (mut d_pos, mut d_ll, mut d_dev, mut d_llr) = (vec![], vec![], vec![], vec![]);
    let mut worst = 0.0f64;
    for k in 0..120 {
        let z = -1000.0 + 2000.0 * (k % 9) as f64 / 8.0;
        let t = (
            40.0 + 0.13 * (k % 7) as f64,
            41.0 + 0.11 * (k % 5) as f64,
            z,
        );
        let spot = simulate_spot(&mut o, &quick, t, 3000.0, 3.0, &mut rng, None, None);
        let w = windows(&spot, 19, None);
        let start = (t.0 + 0.3, t.1 - 0.3, z + 150.0);
        let a = quick.fit(&w, start, &mut sq);
        let b = tight.fit(&w, start, &mut st);
        assert_eq!(a.status, FitStatus::Converged, "{a:?}");
        assert_eq!(b.status, FitStatus::Converged, "{b:?}");
        it_q += a.iterations;
        it_p += plain.fit(&w, start, &mut sp).iterations;
        for i in 0..3 {
            let d = (a.params[i] - b.params[i]) / b.crlb[i];
            worst = worst.max(d.abs());
            d_pos.push(d);
            assert!(
                (a.crlb[i] / b.crlb[i] - 1.0).abs() < 0.03,
                "CRLB {i}: {} vs {}",
                a.crlb[i],
                b.crlb[i]
            );
        }
        d_ll.push(a.log_likelihood - b.log_likelihood);
        d_dev.push(a.deviance - b.deviance);
        d_llr.push(a.llr - b.llr);
    }
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt();
    let mean =
        |axis: usize| d_pos.iter().skip(axis).step_by(3).sum::<f64>() / (d_pos.len() / 3) as f64;
    eprintln!(
        "final step {fs}: positions worst {worst:.3} / rms {:.4} / mean x {:.4}, z {:.4} CRLB from converged \
         fits; ln L {:.4}, deviance {:.4}, llr {:.4} rms; iterations {it_q} vs {it_p} without it",
        rms(&d_pos),
        mean(0),
        mean(2),
        rms(&d_ll),
        rms(&d_dev),
        rms(&d_llr)
    );
    // (Default 0.3, measured: worst 0.20, rms 0.027, means ≤ 0.012 CRLB; ln L 0.011, deviance and llr
    // 0.023; 146 vs 296 iterations. Without the gain correction the statistics are off by about half the
    // step's gain.)
    assert!(worst < 0.3, "a position moved by {worst:.3} CRLB");
    assert!(rms(&d_pos) < 0.08, "positions rms {:.4} CRLB", rms(&d_pos));
    for axis in 0..3 {
        assert!(
            mean(axis).abs() < 0.03,
            "axis {axis} shifted by {:.4} CRLB",
            mean(axis)
        );
    }
    // The optimum's log-likelihood is at least the quick fit's; the predicted gain brings the quick fit's
    // statistics to within a small fraction of the step's gain (≤ final_step) of it.
    for (name, v, tol) in [
        ("ln L", &d_ll, 0.1 * fs),
        ("deviance", &d_dev, 0.2 * fs),
        ("llr", &d_llr, 0.2 * fs),
    ] {
        assert!(rms(v) < tol, "{name}: rms difference {:.4}", rms(v));
    }
    assert!(
        f64::from(it_q) < 0.8 * f64::from(it_p),
        "iterations {it_q} vs {it_p} without the final step"
    );
}

#[test]
fn goodness_of_fit_flags_overlapping_emitters_and_search_recovers_bad_starts() {
    let mut o = Optics::new(3.0);
    let model = Arc::new(spline_model(&mut o));
    let opts = MleOptions {
        window_px: 19,
        ..MleOptions::default()
    };
    let fitter = JointFitter::new(model, Affine, opts).unwrap();
    let mut s = fitter.scratch();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let (mut single, mut double) = (0, 0);
    let (mut gs, mut gd) = (vec![], vec![]);
    let n = 40;
    for k in 0..n {
        let t = (40.2, 40.7, -300.0 + 10.0 * k as f64);
        let one = simulate_spot(&mut o, &fitter, t, 5000.0, 3.0, &mut rng, None, None);
        let f = fitter.fit(&windows(&one, 19, None), (t.0, t.1, t.2), &mut s);
        single += usize::from(f.gof_flag);
        gs.push(f.gof_z);
        let two = simulate_spot(
            &mut o,
            &fitter,
            t,
            5000.0,
            3.0,
            &mut rng,
            Some((t.0 + 3.0, t.1 + 1.5, t.2 + 600.0)),
            None,
        );
        let f = fitter.fit(&windows(&two, 19, None), (t.0, t.1, t.2), &mut s);
        double += usize::from(f.gof_flag);
        gd.push(f.gof_z);
    }
    eprintln!(
        "gof single {:?}\ngof double {:?}",
        std_mean(&gs),
        std_mean(&gd)
    );
    assert!(single <= 2, "{single}/{n} single emitters flagged");
    assert!(
        double >= n * 9 / 10,
        "only {double}/{n} overlapping pairs flagged"
    );

    // A start 1.2 µm off in z (a failed disparity estimate) with the channel-1 image kept.
    let t = (40.4, 40.3, 700.0);
    let spot = simulate_spot(&mut o, &fitter, t, 4000.0, 2.0, &mut rng, None, None);
    let f = fitter.fit(&windows(&spot, 19, None), (t.0, t.1, -1400.0), &mut s);
    assert_eq!(f.status, FitStatus::Converged);
    assert!(
        (f.params[2] - t.2).abs() < 4.0 * f.crlb[2],
        "z {} vs {}",
        f.params[2],
        t.2
    );
    assert!((f.params[0] - t.0).abs() < 4.0 * f.crlb[0]);
}

/// The PSF-scale score `shape_z` is a calibrated N(0, 1) statistic when the data follow the model (here
/// the analytic PSF the spline was built from, not the spline), and it sees what the deviance hardly can:
/// data from optics with a 3 % stronger cubic mask (wider spots; nearly degenerate with a z shift of the
/// model) push it up, 3 % weaker down (measured at 20,000 photons: +1.51 / −1.76 against +0.07 nominal,
/// 7 and 10 standard errors, while the deviance's `gof_z` moves by 2).
#[test]
fn psf_scale_score_is_standard_normal_and_sees_an_alpha_error() {
    let mut o = Optics::new(3.0);
    let model = Arc::new(spline_model(&mut o));
    let opts = MleOptions {
        window_px: 19,
        ..MleOptions::default()
    };
    let fitter = JointFitter::new(model, Affine, opts).unwrap();
    let mut s = fitter.scratch();
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let n = 60;
    let mut run = |o: &mut Optics| {
        let (mut z, mut dev, mut flags) = (vec![], vec![], 0);
        for k in 0..n {
            let t = (40.3 + 0.01 * k as f64, 40.6, -900.0 + 30.0 * k as f64);
            let spot = simulate_spot(o, &fitter, t, 20_000.0, 3.0, &mut rng, None, None);
            let f = fitter.fit(&windows(&spot, 19, None), (t.0, t.1, t.2), &mut s);
            assert_eq!(f.status, FitStatus::Converged);
            assert!(f.shape_z.is_finite(), "{f:?}");
            z.push(f.shape_z);
            dev.push(f.gof_z);
            flags += usize::from(f.gof_flag);
        }
        (std_mean(&z), std_mean(&dev), flags)
    };
    let (nom, nom_dev, nom_flags) = run(&mut o);
    let (hi, hi_dev, _) = run(&mut Optics::new(3.09));
    let (lo, lo_dev, _) = run(&mut Optics::new(2.91));
    eprintln!(
        "(mean, sd) of shape_z / gof_z: nominal {nom:?} / {nom_dev:?} ({nom_flags} flagged), \
         α × 1.03 {hi:?} / {hi_dev:?}, α × 0.97 {lo:?} / {lo_dev:?}"
    );
    // Right model: mean within ≈ 2 s.e. (0.13) of 0, sd within 20 % of 1, no flags.
    assert!(nom.0.abs() < 0.3 && (0.8..1.2).contains(&nom.1), "{nom:?}");
    assert_eq!(nom_flags, 0);
    // Separation from the nominal mean in standard errors.
    let sep =
        |a: (f64, f64), b: (f64, f64)| (a.0 - b.0) / ((a.1 * a.1 + b.1 * b.1) / n as f64).sqrt();
    let (s_hi, s_lo) = (sep(hi, nom), sep(lo, nom));
    assert!(
        s_hi > 5.0 && s_lo < -5.0,
        "α × 1.03: {s_hi:.1} s.e., α × 0.97: {s_lo:.1} s.e."
    );
    let d_hi = sep(hi_dev, nom_dev);
    assert!(
        s_hi > 2.0 * d_hi.abs(),
        "shape {s_hi:.1} vs deviance {d_hi:.1} s.e."
    );
}

/// The significance `llr` (likelihood ratio against no emitter) follows Wilks: on emitter-free windows it
/// stays at the χ² level of the 4 emitter parameters, far below the default `min_llr` (36); with an emitter
/// its mean is the noise-free (Asimov) value `2Σ[μ ln(μ/b₀) − (μ − b₀)]` (b₀ the null's background fitted to
/// the expectation μ) plus the 4 degrees of freedom.
#[test]
fn significance_follows_the_likelihood_ratio_law() {
    let mut o = Optics::new(3.0);
    let model = Arc::new(spline_model(&mut o));
    let opts = MleOptions {
        window_px: 19,
        ..MleOptions::default()
    };
    let min_llr = opts.min_llr;
    let fitter = JointFitter::new(model, Affine, opts).unwrap();
    let mut s = fitter.scratch();
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let n = 40;
    let t = (40.3, 40.6, 200.0);
    let (mut empty, mut bright) = (vec![], vec![]);
    let mut asimov = 0.0;
    for _ in 0..n {
        let none = simulate_spot(&mut o, &fitter, t, 0.0, 3.0, &mut rng, None, None);
        let f = fitter.fit(&windows(&none, 19, None), (t.0, t.1, t.2), &mut s);
        if f.llr.is_finite() {
            empty.push(f.llr);
        }
        let one = simulate_spot(&mut o, &fitter, t, 600.0, 3.0, &mut rng, None, None);
        let f = fitter.fit(&windows(&one, 19, None), (t.0, t.1, t.2), &mut s);
        bright.push(f.llr);
        // The null's background is its MLE on the expected data: the window mean.
        asimov = (0..2)
            .map(|c| {
                let mu = &one.mu[c];
                let b0 = mu.iter().sum::<f64>() / mu.len() as f64;
                mu.iter()
                    .map(|&m| 2.0 * (m * (m / b0).ln() - (m - b0)))
                    .sum::<f64>()
            })
            .sum();
    }
    let (me, se) = std_mean(&empty);
    let (mb, sb) = std_mean(&bright);
    eprintln!(
        "llr empty {me:.1} ± {se:.1} ({} fits), emitter {mb:.1} ± {sb:.1}, Asimov {asimov:.1}",
        empty.len()
    );
    assert!(empty.len() >= n / 2, "{} empty-window fits", empty.len());
    assert!(empty.iter().all(|&v| v < min_llr), "{empty:?}");
    assert!(me < 12.0, "mean llr on empty windows {me}");
    assert!(
        (mb - (asimov + 4.0)).abs() < 0.1 * asimov + 4.0,
        "mean llr {mb} vs Asimov {asimov} + 4"
    );
    assert!(bright.iter().all(|&v| v > min_llr), "{bright:?}");
}

#[test]
fn scmos_variance_maps_keep_the_fit_calibrated() {
    let mut o = Optics::new(3.0);
    let model = Arc::new(spline_model(&mut o));
    let opts = MleOptions {
        window_px: 15,
        ..MleOptions::default()
    };
    let fitter = JointFitter::new(model, Affine, opts).unwrap();
    let mut s = fitter.scratch();
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    // Read-noise variance 1–60 e⁻² per pixel (a noisy sCMOS), same map for both windows.
    let var: Vec<f32> = (0..15 * 15).map(|i| 1.0 + ((i * 37) % 60) as f32).collect();
    let (mut with, mut without) = (vec![], vec![]);
    for k in 0..120 {
        let t = (40.0 + 0.1 * (k % 9) as f64, 40.5, 0.0);
        let spot = simulate_spot(&mut o, &fitter, t, 1500.0, 2.0, &mut rng, None, Some(&var));
        let f = fitter.fit(&windows(&spot, 15, Some(&var)), (t.0, t.1, t.2), &mut s);
        assert_eq!(f.status, FitStatus::Converged);
        with.push((f.params[2] - t.2) / f.crlb[2]);
        let g = fitter.fit(&windows(&spot, 15, None), (t.0, t.1, t.2), &mut s);
        if g.status == FitStatus::Converged {
            without.push((g.params[2] - t.2) / g.crlb[2]);
        }
    }
    let (m, sd) = std_mean(&with);
    assert!(
        m.abs() < 0.35 && (0.8..1.2).contains(&sd),
        "with the map: mean {m:.2}, std {sd:.2}"
    );
    // Ignoring the read noise makes the reported CRLB optimistic.
    let (_, sd0) = std_mean(&without);
    assert!(
        sd0 > 1.25,
        "without the map the error/crlb std is only {sd0:.2}"
    );
}

#[test]
fn spline_model_round_trips_through_files() {
    let mut o = Optics::new(3.0);
    let model = spline_model(&mut o);
    let dir = tempfile::tempdir().unwrap();
    model.save(dir.path()).unwrap();
    let back = SplineModel::load(dir.path()).unwrap().unwrap();
    assert_eq!(back.channel_fraction, 0.5);
    for c in 0..2 {
        for &(dx, dy, z) in &[(0.3, -0.2, -1000.0), (1.7, 2.2, 333.0)] {
            let (a, b) = (model.psf[c].value(dx, dy, z), back.psf[c].value(dx, dy, z));
            assert!((a - b).abs() <= 1e-6 * a.abs().max(1e-3), "{a} vs {b}");
        }
    }
    assert!(SplineModel::load(&dir.path().join("nothing"))
        .unwrap()
        .is_none());
}

/// Diagnostic (run by hand, see BENCHMARKS.md #7): replace a profile's spline by one built from the *exact*
/// pupil-model PSF, each plane registered to the calibrated stack's plane (Gauss–Newton least squares on the
/// unit-sum planes), so the spline-MLE can be run on the same data with the calibration's geometry and a
/// perfect PSF shape. `CKM_DIAG_PROFILE=in CKM_DIAG_OUT=out` (out: a copy of in whose psf_spline* files are
/// overwritten); `CKM_DIAG_ZSMOOTH_NM` (default 0). Prints the registration residuals per plane.
#[test]
#[ignore]
fn diag_exact_model_spline_for_profile() {
    let (Ok(inp), Ok(out)) = (
        std::env::var("CKM_DIAG_PROFILE"),
        std::env::var("CKM_DIAG_OUT"),
    ) else {
        eprintln!("set CKM_DIAG_PROFILE and CKM_DIAG_OUT");
        return;
    };
    let zs: f64 = std::env::var("CKM_DIAG_ZSMOOTH_NM")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0);
    let prof = ckm::profile::Profile::load(std::path::Path::new(&inp)).unwrap();
    let sp = prof.spline.clone().unwrap();
    let pupil = ckm::instrument::simulate::pupil_from_setup(&prof.setup);
    let pix = prof.setup.pixel_size_nm;
    let z = &prof.z_nm;
    let (zlo, zhi) = (z[0], z[z.len() - 1]);
    let mut stacks = Vec::new();
    for c in 0..2 {
        let off = prof.setup.channels[c].focus_offset_nm;
        let m = PsfModel::new(&pupil, pix, zlo - off - 500.0, zhi - off + 500.0, 0).unwrap();
        let mut s = m.scratch();
        let planes = &prof.psf_stacks[c];
        let (h, w) = planes[0].dim();
        let roi = Rect {
            x: 0,
            y: 0,
            width: w,
            height: h,
        };
        let origin = sp.psf[c].origin_px();
        let mut e = (origin.1, origin.0);
        let mut v = vec![0.0; w * h];
        let mut gx = vec![0.0; w * h];
        let mut gy = vec![0.0; w * h];
        let mut out_planes = Vec::new();
        for (k, st) in planes.iter().enumerate() {
            let spec = m.spectrum(z[k] - off, false, &mut s);
            if !st.iter().all(|x| x.is_finite()) {
                out_planes.push(st.clone());
                continue;
            }
            let sv: Vec<f64> = st.iter().map(|&x| f64::from(x)).collect();
            let mut rel = f64::NAN;
            for it in 0..12 {
                let tot = m
                    .render_roi(
                        &spec,
                        e.0 * pix,
                        e.1 * pix,
                        &roi,
                        Deriv::Value,
                        &mut s,
                        &mut v,
                    )
                    .unwrap();
                m.render_roi(&spec, e.0 * pix, e.1 * pix, &roi, Deriv::X, &mut s, &mut gx)
                    .unwrap();
                m.render_roi(&spec, e.0 * pix, e.1 * pix, &roi, Deriv::Y, &mut s, &mut gy)
                    .unwrap();
                if it == 0 && k == 0 {
                    // Coarse start from the centroids.
                    let cen = |a: &[f64]| {
                        let (mut sx, mut sy, mut s0) = (0.0, 0.0, 0.0);
                        for r in 0..h {
                            for q in 0..w {
                                let t = a[r * w + q].max(0.0);
                                sx += t * (q as f64 + 0.5);
                                sy += t * (r as f64 + 0.5);
                                s0 += t;
                            }
                        }
                        (sx / s0, sy / s0)
                    };
                    let (a, b) = (cen(&v), cen(&sv));
                    e = (e.0 + b.0 - a.0, e.1 + b.1 - a.1);
                    continue;
                }
                // Unit-sum model (the stacks are unit sum): residual r = v/tot − s; GN in (ex, ey).
                let (mut a11, mut a12, mut a22, mut b1, mut b2, mut ss, mut rr) =
                    (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
                for i in 0..w * h {
                    let r = v[i] / tot - sv[i];
                    let (jx, jy) = (gx[i] * pix / tot, gy[i] * pix / tot);
                    a11 += jx * jx;
                    a12 += jx * jy;
                    a22 += jy * jy;
                    b1 += jx * r;
                    b2 += jy * r;
                    ss += sv[i] * sv[i];
                    rr += r * r;
                }
                rel = (rr / ss).sqrt();
                let det = a11 * a22 - a12 * a12;
                let dx = -(a22 * b1 - a12 * b2) / det;
                let dy = -(a11 * b2 - a12 * b1) / det;
                e = (e.0 + dx.clamp(-2.0, 2.0), e.1 + dy.clamp(-2.0, 2.0));
            }
            let tot = m
                .render_roi(
                    &spec,
                    e.0 * pix,
                    e.1 * pix,
                    &roi,
                    Deriv::Value,
                    &mut s,
                    &mut v,
                )
                .unwrap();
            if k % 20 == 0 {
                eprintln!(
                    "ch{} z {:7.0}: emitter at ({:.3}, {:.3}) px in the window, energy in window {:.3}, rel. rms residual of the calibrated plane {:.4}",
                    c + 1,
                    z[k],
                    e.0,
                    e.1,
                    tot,
                    rel
                );
            }
            out_planes.push(Array2::from_shape_fn((h, w), |(r, q)| {
                (v[r * w + q] / tot) as f32
            }));
        }
        stacks.push(out_planes);
    }
    let model = SplineModel::build(
        &stacks,
        z,
        [sp.psf[0].origin_px(), sp.psf[1].origin_px()],
        sp.channel_fraction,
        zs,
    )
    .unwrap();
    model.save(std::path::Path::new(&out)).unwrap();
    eprintln!("exact-model spline written to {out}");
}

/// The AVX2 instance of the joint fit (runtime dispatch, `ckm::util::simd::set_simd_enabled`) returns exactly the
/// portable instance's fits — parameters, CRLB, iterations, deviance, significance — with and without an
/// sCMOS variance map and known neighbour counts (every branch of the per-pixel terms).
#[test]
fn avx2_and_portable_joint_fits_are_identical() {
    if !ckm::util::simd::simd_available() {
        eprintln!("CPU without AVX2/FMA: only the portable path exists");
        return;
    }
    let mut o = Optics::new(3.0);
    let model = Arc::new(spline_model(&mut o));
    let opts = MleOptions {
        window_px: 19,
        ..MleOptions::default()
    };
    let fitter = JointFitter::new(model, Affine, opts).unwrap();
    let mut s = fitter.scratch();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let var: Vec<f32> = (0..19 * 19).map(|i| 1.0 + (i % 7) as f32 * 0.5).collect();
    let known: Vec<f32> = (0..19 * 19).map(|i| 0.2 * (i % 5) as f32).collect();
    let mut compared = 0;
    for k in 0..12 {
        let t = (40.2 + 0.1 * k as f64, 41.3, -800.0 + 150.0 * k as f64);
        let with_var = k % 2 == 1;
        let spot = simulate_spot(
            &mut o,
            &fitter,
            t,
            2500.0,
            2.0,
            &mut rng,
            None,
            with_var.then_some(&var[..]),
        );
        let mut win = windows(&spot, 19, with_var.then_some(&var[..]));
        if k % 3 == 2 {
            win.known = [Some(&known[..]), Some(&known[..])];
        }
        let start = (t.0 + 0.3, t.1 - 0.2, t.2 + 120.0);
        ckm::util::simd::set_simd_enabled(false);
        let a = fitter.fit(&win, start, &mut s);
        ckm::util::simd::set_simd_enabled(true);
        let b = fitter.fit(&win, start, &mut s);
        assert_eq!(a.status, b.status);
        assert_eq!(a.iterations, b.iterations);
        for i in 0..N_PARAMS {
            assert_eq!(
                a.params[i].to_bits(),
                b.params[i].to_bits(),
                "param {i}: {a:?} vs {b:?}"
            );
            assert!(a.crlb[i] == b.crlb[i] || (a.crlb[i].is_nan() && b.crlb[i].is_nan()));
        }
        assert_eq!(a.deviance.to_bits(), b.deviance.to_bits());
        assert_eq!(a.llr.to_bits(), b.llr.to_bits());
        assert_eq!(a.log_likelihood.to_bits(), b.log_likelihood.to_bits());
        assert_eq!(a.shape_z.to_bits(), b.shape_z.to_bits());
        compared += usize::from(a.status == FitStatus::Converged);
    }
    assert!(compared >= 10, "only {compared} converged fits compared");
}

/// Background-free data: about half of the fitted backgrounds end at their lower bound, where the
/// projected step holds them (the rest within 0.05 photons/px of it). Without it every step asks for a negative background, the clamp spoils the rest of the step and
/// the fit zigzags with rejected steps (9 iterations on average in `ckm bench mle --background 0`); with
/// it the fits converge in a few iterations, unbiased and efficient.
#[test]
fn background_free_fits_hold_the_background_at_its_bound_and_converge_in_few_iterations() {
    let mut o = Optics::new(3.0);
    let model = Arc::new(spline_model(&mut o));
    let opts = MleOptions {
        window_px: 19,
        ..MleOptions::default()
    };
    let fitter = JointFitter::new(model, Affine, opts).unwrap();
    let mut s = fitter.scratch();
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let (mut ex, mut ey, mut ez) = (vec![], vec![], vec![]);
    let (mut its, mut at_bound) = (0u32, 0usize);
    let n = 120;
    for k in 0..n {
        let z = -1000.0 + 2000.0 * (k % 9) as f64 / 8.0;
        let t = (
            40.0 + 0.13 * (k % 7) as f64,
            41.0 + 0.11 * (k % 5) as f64,
            z,
        );
        let spot = simulate_spot(&mut o, &fitter, t, 3000.0, 0.0, &mut rng, None, None);
        let f = fitter.fit(
            &windows(&spot, 19, None),
            (t.0 + 0.3, t.1 - 0.3, z + 150.0),
            &mut s,
        );
        assert_eq!(f.status, FitStatus::Converged, "{f:?}");
        its += f.iterations;
        at_bound += f.params[4..].iter().filter(|&&b| b <= 1e-6).count();
        ex.push((f.params[0] - t.0) / f.crlb[0]);
        ey.push((f.params[1] - t.1) / f.crlb[1]);
        ez.push((f.params[2] - t.2) / f.crlb[2]);
    }
    let mean_it = f64::from(its) / n as f64;
    eprintln!(
        "{mean_it:.2} iterations per fit, {at_bound} of {} backgrounds at the bound",
        2 * n
    );
    // The premise (the bound is active in many fits; about half: a background-free channel's optimum is
    // at the bound when its data leave no counts for a background to explain; measured 125 of 240 with
    // `final_step` 0.1, 120 with 0.3, whose last Newton step leaves some within 0.05 photons/px of it).
    assert!(
        at_bound > n / 2,
        "the bound is rarely active: {at_bound} of {}",
        2 * n
    );
    assert!(mean_it < 3.5, "{mean_it:.2} iterations per fit");
    for (name, e) in [("x", &ex), ("y", &ey), ("z", &ez)] {
        let (m, sd) = std_mean(e);
        assert!(m.abs() < 0.3, "{name} bias {m:.3} σ");
        assert!((0.8..1.2).contains(&sd), "{name} error/crlb std {sd:.3}");
    }
}
