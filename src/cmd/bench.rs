//! `ckm bench …`: throughput measurements printed for BENCHMARKS.md.

use std::time::Instant;

use anyhow::Result;
use clap::{Args, Subcommand};
use rayon::prelude::*;

use ckm::geometry::Rect;
use ckm::psf::{Deriv, PsfModel};
use ckm::simulate::pupil_from_setup;

use super::SetupArg;

/// Which benchmark.
#[derive(Subcommand, Debug)]
pub enum BenchCommand {
    /// PSF model: a 2-channel stack of N planes on an R×R-pixel window.
    Psf(PsfBench),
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
    }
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
