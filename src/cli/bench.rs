//! `ckm bench …`: throughput measurements printed for BENCHMARKS.md.

use std::time::Instant;

use anyhow::Result;
use clap::{Args, Subcommand};
use rayon::prelude::*;

use ckm::instrument::psf::{Deriv, PsfModel};
use ckm::instrument::simulate::pupil_from_setup;
use ckm::util::geometry::Rect;

use super::SetupArg;

/// Which benchmark.
#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// PSF model: a 2-channel stack of N planes on an R×R-pixel window.
    Psf(PsfBench),
    /// Joint biplane spline MLE: fits/s on spots simulated from a calibration's spline PSFs.
    Mle(MleBench),
    /// Elliptical-Gaussian LM fitter: fits/s per thread (wall and thread CPU time), portable vs AVX2 path.
    Fit(FitBench),
    /// `ckm drift --method auto` and `ckm merge` on simulated drifting DNA-PAINT tables: time, drift
    /// residual against the truth, reported precision, merge scores.
    Drift(DriftBench),
    /// `ckm design`: wall and CPU time of one sweep (with the current setup's bound) and designs/s.
    Design(DesignBench),
}

/// Options of `ckm bench design`.
#[derive(Args, Debug)]
pub struct DesignBench {
    /// Timed runs; the fastest is reported (robust to a shared, noisy machine).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
    /// Options of `ckm design` for the timed sweep, after `--` (default: none, i.e. its default grid of
    /// 10 α × 20 δ over ±10 µm in 500 nm steps).
    #[arg(last = true, value_name = "DESIGN OPTIONS")]
    pub design: Vec<String>,
}

/// Options of `ckm bench drift`.
#[derive(Args, Debug)]
pub struct DriftBench {
    /// Localisations per simulated table (one run each).
    #[arg(long, value_delimiter = ',', default_value = "10000,100000,1000000")]
    pub locs: Vec<usize>,
    /// Frames per movie.
    #[arg(long, default_value_t = 20000)]
    pub frames: u32,
    /// Random seed of the first table (the others use seed + 1, + 2, …).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Drift method.
    #[arg(long, value_enum, default_value_t = super::drift::MethodArg::Auto)]
    pub method: super::drift::MethodArg,
}

/// Options of `ckm bench fit`.
#[derive(Args, Debug)]
pub struct FitBench {
    /// Window sides to measure (px).
    #[arg(long, value_delimiter = ',', default_value = "7,9,11")]
    pub window_px: Vec<usize>,
    /// Windows per size.
    #[arg(long, default_value_t = 20000)]
    pub count: usize,
    /// Fixed orientation of the elliptical Gaussian (rad).
    #[arg(long, default_value_t = 0.5)]
    pub theta_rad: f64,
    /// Repeats per case (the best is reported, which filters out interference from other processes).
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
}

/// Options of `ckm bench mle`.
#[derive(Args, Debug)]
pub struct MleBench {
    /// Calibration profile directory.
    #[arg(long, value_name = "CALDIR")]
    pub calibration: std::path::PathBuf,
    /// Spots to fit.
    #[arg(long, default_value_t = 20000)]
    pub spots: usize,
    /// Photons per spot (both channels).
    #[arg(long, default_value_t = 4000.0)]
    pub photons: f64,
    /// Background per pixel per channel (e⁻).
    #[arg(long, default_value_t = 5.0)]
    pub background: f64,
    /// Fit window side (px, odd).
    #[arg(long, default_value_t = 31)]
    pub window_px: usize,
    /// Pixels per channel the fit uses (the most informative of the window; 0 = all).
    #[arg(long, default_value_t = ckm::localize::fit::spline_mle::MleOptions::default().mask_pixels)]
    pub mask_pixels: usize,
    /// Timed passes over the spots per thread count; the fastest is reported (robust to a shared,
    /// noisy machine).
    #[arg(long, default_value_t = 3)]
    pub repeats: usize,
}

/// Options of `ckm bench psf`.
#[derive(Args, Debug)]
pub struct PsfBench {
    #[command(flatten)]
    pub setup: SetupArg,
    /// Number of z planes per channel.
    #[arg(long, default_value_t = 201)]
    pub planes: usize,
    /// Window side (px).
    #[arg(long, default_value_t = 64)]
    pub roi_px: usize,
    /// Depth range half-width (nm): planes span −Z…+Z.
    #[arg(long, default_value_t = 10000.0)]
    pub z_half_range_nm: f64,
}

/// Run a benchmark.
pub fn run(c: BenchCommand) -> Result<()> {
    match c {
        BenchCommand::Psf(a) => psf(a),
        BenchCommand::Mle(a) => mle(a),
        BenchCommand::Fit(a) => fit(a),
        BenchCommand::Drift(a) => drift(a),
        BenchCommand::Design(a) => design(a),
    }
}

fn design(a: DesignBench) -> Result<()> {
    use clap::Parser;
    /// `ckm design`'s options, parsed from the forwarded arguments.
    #[derive(Parser, Debug)]
    struct DesignCli {
        #[command(flatten)]
        args: super::design::DesignArgs,
    }
    let cli =
        DesignCli::try_parse_from(std::iter::once("design".to_string()).chain(a.design.clone()))
            .map_err(|e| anyhow::anyhow!("ckm design options after `--`: {e}"))?;
    if a.repeats == 0 {
        anyhow::bail!("--repeats must be ≥ 1");
    }
    let mut best = (f64::INFINITY, f64::INFINITY);
    let mut last = None;
    for _ in 0..a.repeats {
        let wall = Instant::now();
        let cpu = cpu_time::ProcessTime::now();
        let r = super::design::report(&cli.args)?;
        let (w, c) = (wall.elapsed().as_secs_f64(), cpu.elapsed().as_secs_f64());
        if w < best.0 {
            best = (w, c);
        }
        last = Some(r);
    }
    let Some((r, current)) = last else {
        anyhow::bail!("no run");
    };
    let p = &r.params;
    let designs = r.points.len();
    let setup_evals = 2 * current.z_nm.len();
    println!(
        "bench design: {} α × {} δ = {designs} designs, aperture {}, z {} … {} nm step {} nm ({} depths); \
         {} distinct channel PSF evaluations + {setup_evals} for the current setup",
        p.alphas_waves.len(),
        p.separations_nm.len(),
        p.aperture.name(),
        p.z_min_nm,
        p.z_max_nm,
        p.z_step_nm,
        r.z_nm.len(),
        r.defocus_evaluations
    );
    println!(
        "  fastest of {}: wall {:.3} s ({:.1} designs/s), CPU {:.3} s, {} threads; optimum mean σz {}",
        a.repeats,
        best.0,
        designs as f64 / best.0,
        best.1,
        rayon::current_num_threads(),
        r.optimum
            .and_then(|i| r.points[i].mean.sigma_z_nm)
            .map_or("–".to_string(), |v| format!("{v:.3} nm"))
    );
    Ok(())
}

fn drift(a: DriftBench) -> Result<()> {
    use ckm::analysis::drift::{
        estimate, residual_rms_nm, simulate, DriftMethod, DriftParams, SimParams,
    };
    use ckm::analysis::merge::{merge, MergeParams};
    println!(
        "| localisations | frames | time (s) | residual x / y / z (nm) | reported precision x / y / z (nm) | \
         segments xy / z (frames, iterations of pass 1 + 2) | merge: events merged / true | merge rms / ideal x, y, z | \
         merge rms(err/unc) x, y, z |"
    );
    println!("|---|---|---|---|---|---|---|---|---|");
    for (k, &n) in a.locs.iter().enumerate() {
        let sim = simulate(&SimParams::standard(n, a.frames, a.seed + k as u64))?;
        let p = DriftParams {
            method: match a.method {
                super::drift::MethodArg::Auto => DriftMethod::Auto,
                super::drift::MethodArg::Rcc => DriftMethod::Rcc,
                super::drift::MethodArg::Fiducial => DriftMethod::Fiducial,
            },
            ..DriftParams::default()
        };
        let t = Instant::now();
        let est = estimate(&sim.rows, &p);
        let secs = t.elapsed().as_secs_f64();
        let (res, prec, segs) = match &est {
            Ok(e) => {
                let r = residual_rms_nm(&e.drift, &sim.drift);
                (
                    format!("{:.2} / {:.2} / {:.2}", r[0], r[1], r[2]),
                    format!(
                        "{:.2} / {:.2} / {:.2}",
                        e.precision_nm[0], e.precision_nm[1], e.precision_nm[2]
                    ),
                    format!(
                        "{} / {} ({} + {} iterations)",
                        e.choices.segment_frames_xy,
                        e.choices.segment_frames_z,
                        e.choices.iterations.0,
                        e.choices.iterations.1
                    ),
                )
            }
            Err(e) => (format!("error: {e}"), String::new(), String::new()),
        };
        // Merge on the table with the true drift removed (merging is independent of the drift estimate).
        let mut rows = sim.rows.clone();
        ckm::analysis::drift::apply(&mut rows, &sim.drift)?;
        let clean = ckm::analysis::drift::SimTable {
            rows,
            ..sim.clone()
        };
        let m = merge(&clean.rows, &MergeParams::default())?;
        let sc = ckm::analysis::drift::merge_scores(&clean, &m);
        let q: Vec<String> = (0..3)
            .map(|a| format!("{:.3}", sc.rms_nm[a] / sc.ideal_rms_nm[a]))
            .collect();
        let c: Vec<String> = sc.calibration.iter().map(|v| format!("{v:.3}")).collect();
        println!(
            "| {} | {} | {secs:.2} | {res} | {prec} | {segs} | {} / {} | {} | {} |",
            sim.rows.len(),
            a.frames,
            sc.merged_events,
            sc.true_events,
            q.join(", "),
            c.join(", ")
        );
    }
    Ok(())
}

fn fit(a: FitBench) -> Result<()> {
    use ckm::localize::fit::gaussian::{EllipticalGaussian, FitOptions, FitPrecision, Fitter};
    if a.count == 0 || a.repeats == 0 {
        anyhow::bail!("--count and --repeats must be ≥ 1");
    }
    let model = EllipticalGaussian::new(a.theta_rad)?;
    println!(
        "elliptical Gaussian, θ = {} rad, least squares, sandwich errors, {} windows per size, best of {}",
        a.theta_rad, a.count, a.repeats
    );
    println!("paths: f64 = double-precision kernel (reference); portable / avx2 = the default single-precision kernel");
    println!("window  path      fits/s (wall)  fits/s (thread CPU)  mean iter  x error std (px)  max |Δx| vs f64 (px)");
    for &size in &a.window_px {
        if size < 3 {
            anyhow::bail!("--window-px must be ≥ 3, got {size}");
        }
        let (rois, truth) =
            ckm::localize::fit::gaussian::benchmark_windows(&model, size, a.count, size as u64);
        let n = size * size;
        let mut reference: Vec<f64> = Vec::new();
        let simd = ckm::util::simd::simd_available();
        let paths: &[(&str, bool, FitPrecision)] = if simd {
            &[
                ("f64", true, FitPrecision::Double),
                ("portable", false, FitPrecision::Auto),
                ("avx2", true, FitPrecision::Auto),
            ]
        } else {
            &[
                ("f64", false, FitPrecision::Double),
                ("portable", false, FitPrecision::Auto),
            ]
        };
        for &(name, simd, precision) in paths {
            ckm::util::simd::set_simd_enabled(simd);
            let opts = FitOptions {
                precision,
                ..FitOptions::default()
            };
            let mut f = Fitter::new(model, opts)?;
            let (mut best_wall, mut best_cpu) = (f64::INFINITY, f64::INFINITY);
            let mut xs = Vec::with_capacity(a.count);
            let mut iters = 0u64;
            for _ in 0..a.repeats {
                xs.clear();
                iters = 0;
                let wall = Instant::now();
                let cpu = cpu_time::ThreadTime::now();
                for w in rois.chunks_exact(n) {
                    let r = f.fit(w, size, size, None);
                    iters += u64::from(r.iterations);
                    xs.push(r.params[0]);
                }
                let (cw, cc) = (wall.elapsed().as_secs_f64(), cpu.elapsed().as_secs_f64());
                best_wall = best_wall.min(cw);
                best_cpu = best_cpu.min(cc);
            }
            let errs: Vec<f64> = xs.iter().zip(&truth).map(|(x, t)| x - t.0).collect();
            let mean = errs.iter().sum::<f64>() / errs.len() as f64;
            let std =
                (errs.iter().map(|e| (e - mean).powi(2)).sum::<f64>() / errs.len() as f64).sqrt();
            let dmax = if reference.is_empty() {
                reference = xs.clone();
                0.0
            } else {
                xs.iter()
                    .zip(&reference)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0.0, f64::max)
            };
            println!(
                "{size:>3}×{size:<3} {name:<9} {:>13.3e}  {:>19.3e}  {:>9.2}  {:>16.4}  {:>20.2e}",
                a.count as f64 / best_wall,
                a.count as f64 / best_cpu,
                iters as f64 / a.count as f64,
                std,
                dmax
            );
        }
        ckm::util::simd::set_simd_enabled(true);
    }
    Ok(())
}

fn mle(a: MleBench) -> Result<()> {
    use ckm::localize::fit::spline_mle::{JointFitter, JointWindows, MleOptions, ProfileGeometry};
    use rand::SeedableRng;
    use rand_distr::{Distribution, Poisson};
    let prof = ckm::profile::Profile::load(&a.calibration)?;
    let model = prof
        .spline
        .clone()
        .ok_or_else(|| anyhow::anyhow!("the profile has no spline PSF"))?;
    let opts = MleOptions {
        window_px: a.window_px,
        mask_pixels: a.mask_pixels,
        ..MleOptions::default()
    };
    let fitter = JointFitter::new(model, ProfileGeometry::new(&prof)?, opts)?;
    let (zlo, zhi) = fitter.z_range();
    let (w, h) = (prof.rects[0].width, prof.rects[0].height);
    let side = a.window_px;
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let mut s = fitter.scratch();
    let mut mu: [Vec<f64>; 2] = [Vec::new(), Vec::new()];
    // Spots near the field centre, z uniform over the model's range (500 nm from the ends).
    let mut spots = Vec::with_capacity(a.spots);
    for i in 0..a.spots {
        let f = i as f64 / a.spots.max(1) as f64;
        let z = zlo
            + 500.0
            + (zhi - zlo - 1000.0) * ((i * 7919) % a.spots.max(1)) as f64 / a.spots as f64;
        let (x, y) = (0.5 * w as f64 + 3.0 * f, 0.5 * h as f64 - 2.0 * f);
        let corner = [
            fitter
                .window_corner(0, x, y, z, w, h)
                .ok_or_else(|| anyhow::anyhow!("window"))?,
            fitter
                .window_corner(1, x, y, z, w, h)
                .ok_or_else(|| anyhow::anyhow!("window"))?,
        ];
        let p = [x, y, z, a.photons, a.background, a.background];
        fitter.expected(&p, corner, side, &mut mu, &mut s);
        let data: Vec<Vec<f32>> = mu
            .iter()
            .map(|m| {
                m.iter()
                    .map(|&v| {
                        if v > 0.0 {
                            Poisson::new(v).map_or(0.0, |d| d.sample(&mut rng)) as f32
                        } else {
                            0.0
                        }
                    })
                    .collect()
            })
            .collect();
        // Start as the Gaussian pipeline would: 0.2 px, 100 nm off.
        spots.push((data, corner, (x + 0.2, y - 0.2, z + 100.0), z));
    }
    type Rates = (f64, usize, f64, f64, f64, f64, f64);
    let fit_all = |threads: usize| -> Result<Rates> {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()?;
        let t = Instant::now();
        let cpu = cpu_time::ProcessTime::now();
        let res: Vec<(bool, f64, u32, f64, f64)> = pool.install(|| {
            spots
                .par_iter()
                .map_init(
                    || fitter.scratch(),
                    |s, (d, corner, start, z)| {
                        let win = JointWindows {
                            data: [&d[0], &d[1]],
                            var_map: [None, None],
                            var_e2: [0.0, 0.0],
                            known: [None, None],
                            corner: *corner,
                            side,
                        };
                        let f = fitter.fit(&win, *start, s);
                        (
                            f.status == ckm::localize::fit::FitStatus::Converged,
                            f.params[2] - z,
                            f.iterations,
                            f.params[0] - (start.0 - 0.2),
                            f.crlb[2],
                        )
                    },
                )
                .collect()
        });
        let dt = t.elapsed().as_secs_f64();
        let dcpu = cpu.elapsed().as_secs_f64();
        let ok = res.iter().filter(|r| r.0).count();
        let rms = (res.iter().map(|r| r.1 * r.1).sum::<f64>() / res.len().max(1) as f64).sqrt();
        let iters = res.iter().map(|r| f64::from(r.2)).sum::<f64>() / res.len().max(1) as f64;
        let rms_x = (res.iter().map(|r| r.3 * r.3).sum::<f64>() / res.len().max(1) as f64).sqrt();
        let crlb_z = res
            .iter()
            .map(|r| r.4)
            .filter(|v| v.is_finite())
            .sum::<f64>()
            / res.iter().filter(|r| r.4.is_finite()).count().max(1) as f64;
        Ok((
            res.len() as f64 / dt,
            ok,
            rms,
            iters,
            res.len() as f64 / dcpu,
            rms_x,
            crlb_z,
        ))
    };
    let best = |threads: usize| -> Result<Rates> {
        let mut best = fit_all(threads)?;
        for _ in 1..a.repeats.max(1) {
            let r = fit_all(threads)?;
            if r.0 > best.0 {
                best = r;
            }
        }
        Ok(best)
    };
    let one = best(1)?;
    let all = best(rayon::current_num_threads())?;
    let pixels = if a.mask_pixels > 0 {
        format!(
            ", {} pixels per channel (mask)",
            a.mask_pixels.min(side * side)
        )
    } else {
        String::new()
    };
    println!(
        "joint spline MLE, 2×{side}×{side} px windows{pixels}, {} photons, background {} e⁻/px, z {:.0}…{:.0} nm:",
        a.photons, a.background, zlo + 500.0, zhi - 500.0
    );
    println!(
        "  (fastest of {} passes) 1 thread: {:.0} fits/s ({:.0} per CPU-second); {} threads: {:.0} fits/s; converged {}/{}; \
         rms error x {:.3} px, z {:.1} nm (mean CRLB z {:.1} nm); {:.1} LM iterations per fit",
        a.repeats.max(1),
        one.0,
        one.4,
        rayon::current_num_threads(),
        all.0,
        all.1,
        a.spots,
        all.5,
        all.2,
        all.6,
        all.3
    );
    Ok(())
}

fn psf(a: PsfBench) -> Result<()> {
    let setup = a.setup.load()?;
    let base = pupil_from_setup(&setup);
    let p = setup.pixel_size_nm;
    let z = a.z_half_range_nm;
    let t0 = Instant::now();
    let models = setup
        .channels
        .iter()
        .map(|c| PsfModel::new(&base, p, -z - c.focus_offset_nm, z - c.focus_offset_nm, 0))
        .collect::<Result<Vec<_>, _>>()?;
    let plan = t0.elapsed();
    let roi = Rect {
        x: 0,
        y: 0,
        width: a.roi_px,
        height: a.roi_px,
    };
    let jobs: Vec<(usize, f64)> = (0..2)
        .flat_map(|c| {
            (0..a.planes).map(move |k| {
                let zk = -z + 2.0 * z * k as f64 / (a.planes.max(2) - 1) as f64;
                (c, zk)
            })
        })
        .collect();
    let t1 = Instant::now();
    let sums: Vec<f64> = jobs
        .par_iter()
        .map_init(
            || {
                (
                    models.iter().map(|m| m.scratch()).collect::<Vec<_>>(),
                    vec![0.0; a.roi_px * a.roi_px],
                )
            },
            |(scr, out), &(c, zk)| {
                let m = &models[c];
                let d = zk - setup.channels[c].focus_offset_nm;
                let spec = m.spectrum(d, false, &mut scr[c]);
                let centre = a.roi_px as f64 * p / 2.0;
                m.render_roi(&spec, centre, centre, &roi, Deriv::Value, &mut scr[c], out)
                    .unwrap_or(0.0)
            },
        )
        .collect();
    let dt = t1.elapsed();
    let mean: f64 = sums.iter().sum::<f64>() / sums.len().max(1) as f64;
    println!(
        "bench psf: {} PSFs ({} planes × 2 channels) on {}×{} px in {:.3} s ({:.0} PSFs/s, {} threads); \
         planning {:.3} s; domain {} px, oversampling {}; mean window energy {:.3}",
        jobs.len(),
        a.planes,
        a.roi_px,
        a.roi_px,
        dt.as_secs_f64(),
        jobs.len() as f64 / dt.as_secs_f64(),
        rayon::current_num_threads(),
        plan.as_secs_f64(),
        models[0].domain_px(),
        models[0].oversampling(),
        mean
    );
    Ok(())
}
