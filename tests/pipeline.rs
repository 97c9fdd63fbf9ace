//! The streaming run (`ckm::localize::run`): frames reach the sink in order and equal to frame-by-frame
//! localisation whatever the number of workers, a range selects frames, and a read error, a bad frame, a
//! failing sink or a cancellation stop the run with the frames before them delivered and nothing after.
mod common;

use std::sync::atomic::{AtomicUsize, Ordering};

use ckm::instrument::setup::Setup;
use ckm::instrument::simulate::{simulate_calibration, CalibrationSim};
use ckm::io::tiff::{FrameSource, TiffError};
use ckm::localize::{run, FrameResult, LocalizeError, LocalizeMethod, LocalizeParams, Localizer};
use ndarray::Array2;

/// Frames of a bead layer stepping through focus (demo instrument, 2 × 128² px): different beads'
/// images in every frame.
fn movie(n: usize) -> Vec<Array2<f32>> {
    let s = simulate_calibration(
        &Setup::demo(),
        &CalibrationSim {
            beads: 8,
            z_start_nm: -4000.0,
            z_step_nm: 8000.0 / n as f64,
            z_count: n,
            photons: 20_000.0,
            background: 5.0,
            noise_seed: Some(5),
            ..CalibrationSim::default()
        },
        None,
        &|_| {},
    )
    .expect("simulate");
    s.frames.iter().map(|f| f.mapv(f32::from)).collect()
}

fn localizer() -> Localizer {
    let p = common::demo_profile();
    Localizer::new(&p, &LocalizeParams::for_method(LocalizeMethod::Gaussian)).expect("localizer")
}

/// Frames from memory; reading frame `fail_at` (if any) fails; counts the frames read.
struct Frames<'a> {
    frames: &'a [Array2<f32>],
    next: usize,
    fail_at: Option<usize>,
}

impl<'a> Frames<'a> {
    fn new(frames: &'a [Array2<f32>], fail_at: Option<usize>) -> Self {
        Self {
            frames,
            next: 0,
            fail_at,
        }
    }
}

impl FrameSource for Frames<'_> {
    fn width(&self) -> usize {
        self.frames[0].ncols()
    }
    fn height(&self) -> usize {
        self.frames[0].nrows()
    }
    fn next_frame_into(&mut self, out: &mut Array2<f32>) -> Result<bool, TiffError> {
        if Some(self.next) == self.fail_at {
            return Err(TiffError::Read {
                page: self.next,
                source: std::io::Error::other("disk gone"),
            });
        }
        let Some(f) = self.frames.get(self.next) else {
            return Ok(false);
        };
        out.assign(f);
        self.next += 1;
        Ok(true)
    }
}

fn rows(r: &FrameResult) -> Vec<[f64; 3]> {
    r.locs.iter().map(|l| [l.x_nm, l.y_nm, l.z_nm]).collect()
}

/// `run` on `frames` inside a pool of `threads`: the frames the sink got (id, rows), the progress reports,
/// and the result.
#[allow(clippy::type_complexity)]
fn streamed(
    loc: &Localizer,
    src: &mut Frames,
    range: Option<(usize, usize)>,
    threads: usize,
    sink_fails_at: Option<u32>,
    cancel_after: Option<usize>,
) -> (
    Vec<(u32, Vec<[f64; 3]>)>,
    Vec<usize>,
    Result<ckm::localize::RunStats, LocalizeError>,
) {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .expect("pool");
    let mut got = Vec::new();
    let progress = std::sync::Mutex::new(Vec::new());
    let done = AtomicUsize::new(0);
    let res = pool.install(|| {
        run(
            loc,
            src,
            range,
            &mut |id, r| {
                if Some(id) == sink_fails_at {
                    return Err(LocalizeError::Sink("disk full".into()));
                }
                got.push((id, rows(&r)));
                Ok(())
            },
            &|d| {
                done.store(d, Ordering::Relaxed);
                progress.lock().expect("lock").push(d);
            },
            &|| cancel_after.is_some_and(|k| done.load(Ordering::Relaxed) >= k),
        )
    });
    (got, progress.into_inner().expect("lock"), res)
}

#[test]
fn streamed_frames_arrive_in_order_and_equal_frame_by_frame_results() {
    let f = movie(48);
    let loc = localizer();
    let mut s = loc.scratch().expect("scratch");
    let want: Vec<Vec<[f64; 3]>> = f
        .iter()
        .enumerate()
        .map(|(k, g)| rows(&loc.frame(k as u32, g.view(), &mut s).expect("frame")))
        .collect();
    assert!(
        want.iter().filter(|r| !r.is_empty()).count() > 40,
        "the movie should have localisations in most frames"
    );
    // More frames than the pipeline holds (8 per worker), on 1, 2 and 3 workers.
    for threads in [1, 2, 3] {
        let mut src = Frames::new(&f, None);
        let (got, progress, res) = streamed(&loc, &mut src, None, threads, None, None);
        let stats = res.expect("run");
        assert_eq!(stats.totals.frames, 48);
        assert_eq!(got.len(), 48, "{threads} workers");
        for (k, (id, r)) in got.iter().enumerate() {
            assert_eq!(*id as usize, k, "{threads} workers: frames out of order");
            assert_eq!(r, &want[k], "{threads} workers: frame {k} differs");
        }
        assert_eq!(progress, (1..=48).collect::<Vec<_>>());
    }
    // A range: frames 5 … 22 only, numbered as in the source.
    let mut src = Frames::new(&f, None);
    let (got, _, res) = streamed(&loc, &mut src, Some((5, 23)), 2, None, None);
    res.expect("run");
    let ids: Vec<u32> = got.iter().map(|g| g.0).collect();
    assert_eq!(ids, (5..23).collect::<Vec<_>>());
    assert_eq!(got[0].1, want[5]);
    assert_eq!(src.next, 23, "frames past the range were read");
}

#[test]
fn failures_stop_the_run_after_delivering_the_frames_before_them() {
    let mut f = movie(40);
    let loc = localizer();
    let ids = |got: &[(u32, Vec<[f64; 3]>)]| got.iter().map(|g| g.0).collect::<Vec<_>>();

    // A read error at frame 25: frames 0 … 24 are localised and delivered, then the error.
    let mut src = Frames::new(&f, Some(25));
    let (got, _, res) = streamed(&loc, &mut src, None, 2, None, None);
    assert!(
        matches!(&res, Err(LocalizeError::Read(m)) if m.contains("disk gone")),
        "{res:?}"
    );
    assert_eq!(ids(&got), (0..25).collect::<Vec<_>>());

    // The sink failing at frame 7: nothing after it reaches the sink.
    let mut src = Frames::new(&f, None);
    let (got, _, res) = streamed(&loc, &mut src, None, 2, Some(7), None);
    assert!(
        matches!(&res, Err(LocalizeError::Sink(m)) if m == "disk full"),
        "{res:?}"
    );
    assert_eq!(ids(&got), (0..7).collect::<Vec<_>>());

    // Cancelled once 10 frames are done: the rest of the movie is not read.
    let mut src = Frames::new(&f, None);
    let (got, _, res) = streamed(&loc, &mut src, None, 2, None, Some(10));
    assert!(matches!(res, Err(LocalizeError::Cancelled)), "{res:?}");
    assert!(
        got.len() >= 10 && got.len() < 40,
        "{} frames delivered",
        got.len()
    );
    assert!(
        src.next < 40,
        "the whole movie was read after the cancellation"
    );

    // A frame with a non-finite pixel fails with the frames before it delivered.
    f[12][[40, 30]] = f32::NAN;
    let mut src = Frames::new(&f, None);
    let (got, _, res) = streamed(&loc, &mut src, None, 2, None, None);
    assert!(res.is_err(), "a NaN frame was accepted");
    assert_eq!(ids(&got), (0..12).collect::<Vec<_>>());
}
