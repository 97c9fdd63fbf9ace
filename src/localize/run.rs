//! The streaming run over a movie ([`run`]): the calling thread reads frames, one worker per rayon thread
//! localises them with its own scratch, and the results reach the sink in frame order, with a bounded
//! number of frames in flight.

use ndarray::Array2;
use serde::Serialize;

use super::{FrameResult, FrameStats, LocalizeError, Localizer};
use crate::io::tiff::FrameSource;

/// Totals of a run.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RunStats {
    /// Summed counts.
    pub totals: FrameStats,
    /// Unpaired detections per frame (0-based frame, [channel 1, channel 2]).
    pub unpaired_per_frame: Vec<[usize; 2]>,
    /// Wall time (s).
    pub seconds: f64,
}

/// Frames in [`run`]'s pipeline at most, per worker: read and queued, being localised, or localised and
/// waiting for an earlier frame to reach the sink. Bounds the memory (frame buffers and results) whatever
/// the length of the movie; 8 per worker keeps every worker busy across frames of uneven cost.
pub const PIPELINE_FRAMES_PER_WORKER: usize = 8;

/// A frame a worker localised ([`WorkerReport::Frame`]).
struct FrameDone {
    /// Position in reading order, and frame index in the source (0-based).
    seq: usize,
    id: usize,
    result: Result<FrameResult, LocalizeError>,
    /// The frame's buffer, returned for reuse.
    buf: Array2<f32>,
}

/// A worker's report to [`run`]'s coordinator.
enum WorkerReport {
    /// A localised frame (boxed: the variants differ much in size).
    Frame(Box<FrameDone>),
    /// The worker could not plan its buffers and stopped.
    Failed(LocalizeError),
    /// Localising a frame panicked (a bug): the payload, re-raised on the calling thread.
    Panicked(Box<dyn std::any::Any + Send>),
}

/// Localise frames from a source in order, streaming: the calling thread reads frames and hands them to
/// one worker thread per thread of the rayon pool (`--threads`), each with its own scratch; results reach
/// `sink` in frame order. There is no barrier between frames (a worker takes the next frame as soon as it
/// is done; reading and the sink overlap the localisation), and at most [`PIPELINE_FRAMES_PER_WORKER`]
/// frames per worker are in flight, so memory is bounded whatever the movie's length. `range` = (first,
/// end) 0-based, end exclusive. `progress(frames_done)` after each frame reaches the sink; `cancel()` is
/// polled before each frame is read. After a read error the frames read before it still reach the sink,
/// then the error is returned.
///
/// # Errors
/// Read errors, frame-size mismatch, sink errors, cancellation.
pub fn run(
    loc: &Localizer,
    source: &mut dyn FrameSource,
    range: Option<(usize, usize)>,
    sink: &mut dyn FnMut(u32, FrameResult) -> Result<(), LocalizeError>,
    progress: &dyn Fn(usize),
    cancel: &dyn Fn() -> bool,
) -> Result<RunStats, LocalizeError> {
    use std::sync::mpsc;
    let t0 = std::time::Instant::now();
    let (fw, fh) = loc.frame_size();
    if source.width() != fw || source.height() != fh {
        return Err(LocalizeError::Input(format!(
            "frames are {}×{} px but the calibration is for {fw}×{fh} px",
            source.width(),
            source.height()
        )));
    }
    let (first, end) = range.unwrap_or((0, usize::MAX));
    let threads = rayon::current_num_threads().max(1);
    let window = PIPELINE_FRAMES_PER_WORKER * threads;
    std::thread::scope(|sc| {
        // Never full: at most `window` frames are in the pipeline, so `send` does not block.
        let (work_tx, work_rx) = mpsc::sync_channel::<(usize, usize, Array2<f32>)>(window);
        let work_rx = std::sync::Arc::new(std::sync::Mutex::new(work_rx));
        let (done_tx, done_rx) = mpsc::channel::<WorkerReport>();
        for _ in 0..threads {
            let (work_rx, done_tx) = (work_rx.clone(), done_tx.clone());
            sc.spawn(move || {
                // Planned here, so that the workers plan their Wiener filters in parallel.
                let mut s = match loc.scratch() {
                    Ok(s) => s,
                    Err(e) => {
                        let _ = done_tx.send(WorkerReport::Failed(e));
                        return;
                    }
                };
                loop {
                    // The lock is held only while waiting for the next frame.
                    let job = match work_rx.lock() {
                        Ok(rx) => rx.recv(),
                        Err(_) => return,
                    };
                    // Disconnected: the coordinator is done (finished, failed or cancelled).
                    let Ok((seq, id, buf)) = job else { return };
                    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                        loc.frame(id as u32, buf.view(), &mut s)
                    }));
                    let report = match r {
                        Ok(result) => WorkerReport::Frame(Box::new(FrameDone {
                            seq,
                            id,
                            result,
                            buf,
                        })),
                        Err(p) => WorkerReport::Panicked(p),
                    };
                    let stop = matches!(report, WorkerReport::Panicked(_));
                    if done_tx.send(report).is_err() || stop {
                        return;
                    }
                }
            });
        }
        drop(done_tx);
        let mut stats = RunStats::default();
        // Free frame buffers (returned by the workers), and results waiting for an earlier frame.
        let mut free: Vec<Array2<f32>> = Vec::with_capacity(window);
        let mut pending: std::collections::BTreeMap<
            usize,
            (usize, Result<FrameResult, LocalizeError>),
        > = std::collections::BTreeMap::new();
        let (mut index, mut sent, mut sunk) = (0usize, 0usize, 0usize);
        let mut read_err = None;
        let mut more = true;
        loop {
            while more && index < end && sent - sunk < window {
                if cancel() {
                    return Err(LocalizeError::Cancelled);
                }
                let mut buf = free.pop().unwrap_or_else(|| Array2::zeros((fh, fw)));
                match source.next_frame_into(&mut buf) {
                    Ok(true) => {}
                    Ok(false) => more = false,
                    Err(e) => {
                        read_err = Some(LocalizeError::Read(e.to_string()));
                        more = false;
                    }
                }
                if !more {
                    free.push(buf);
                    break;
                }
                if index >= first {
                    if work_tx.send((sent, index, buf)).is_err() {
                        return Err(LocalizeError::Input("localisation workers stopped".into()));
                    }
                    sent += 1;
                } else {
                    free.push(buf);
                }
                index += 1;
            }
            if sent == sunk {
                break;
            }
            match done_rx.recv() {
                Ok(WorkerReport::Frame(d)) => {
                    let d = *d;
                    free.push(d.buf);
                    pending.insert(d.seq, (d.id, d.result));
                }
                Ok(WorkerReport::Failed(e)) => return Err(e),
                Ok(WorkerReport::Panicked(p)) => std::panic::resume_unwind(p),
                Err(_) => return Err(LocalizeError::Input("localisation workers stopped".into())),
            }
            while let Some((id, r)) = pending.remove(&sunk) {
                let r = r?;
                stats.totals.add(&r.stats);
                stats.unpaired_per_frame.push(r.stats.unpaired);
                sink(id as u32, r)?;
                sunk += 1;
                progress(sunk);
            }
        }
        if let Some(e) = read_err {
            return Err(e);
        }
        if sunk == 0 {
            return Err(LocalizeError::Input(
                "no frames to localise (empty stack or range)".into(),
            ));
        }
        stats.seconds = t0.elapsed().as_secs_f64();
        Ok(stats)
    })
}
