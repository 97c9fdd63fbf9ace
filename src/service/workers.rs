//! Background work: calibrations, localisation jobs and depth maps run on blocking threads behind the worker
//! semaphore ([`background`]), and each records its outcome in the database only after its files are in
//! place; a closed live session's table is written as a job result.

use std::io::Write;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use ndarray::Array2;
use tokio::task::JoinError;
use uuid::Uuid;

use super::db::state;
use super::error::ApiError;
use super::state::{AppState, JobCtl, Session};
use crate::calibrate::{calibrate, CalibrateParams, ZAxis};
use crate::depthmap::output::{self, DepthOptions};
use crate::depthmap::DepthCalibration;
use crate::instrument::setup::Setup;
use crate::io::table::{TableFormat, TableWriter};
use crate::io::tiff::{FrameReader, FrameSource};
use crate::localize::metadata::run_metadata;
use crate::localize::{run, FrameResult, LocalizeError, LocalizeParams, Localizer};
use crate::profile::Profile;

/// Why a background task failed.
enum WorkError {
    Cancelled,
    /// A message the client may see (bad data, calibration impossible).
    User(String),
    /// A server fault: logged, the client sees "internal error".
    Internal(String),
}

impl WorkError {
    fn message(&self) -> String {
        match self {
            WorkError::Cancelled => "cancelled".into(),
            WorkError::User(m) => m.clone(),
            WorkError::Internal(_) => "internal error (see the server log)".into(),
        }
    }
}

fn internal(e: impl std::fmt::Display) -> WorkError {
    WorkError::Internal(e.to_string())
}

/// Run `work` on a blocking thread once a worker permit is free, counted as a busy worker while it runs.
/// `start` is called with the permit held and may decline the work (`false`). `None` when the semaphore
/// is closed or `start` declined.
async fn background<T: Send + 'static>(
    st: &AppState,
    start: impl FnOnce() -> bool,
    work: impl FnOnce() -> T + Send + 'static,
) -> Option<Result<T, JoinError>> {
    let permit = st.sem.clone().acquire_owned().await.ok()?;
    if !start() {
        return None;
    }
    st.metrics.busy_workers.fetch_add(1, Ordering::Relaxed);
    let res = tokio::task::spawn_blocking(work).await;
    st.metrics.busy_workers.fetch_sub(1, Ordering::Relaxed);
    drop(permit);
    Some(res)
}

/// Start a calibration in the background.
pub(crate) fn spawn_calibration(
    st: AppState,
    id: Uuid,
    upload: PathBuf,
    setup: Setup,
    z: ZAxis,
    name: Option<String>,
) {
    tokio::spawn(async move {
        let ids = id.to_string();
        let running = || {
            if let Err(e) = st.db.set_calibration(&ids, state::RUNNING, None, None) {
                tracing::error!(error = %e, "db");
            }
            true
        };
        let st2 = st.clone();
        let up = upload.clone();
        let work = move || -> Result<String, WorkError> {
            let frames =
                crate::io::tiff::read_stack_with_limits(&up, &st2.cfg.limits).map_err(|e| {
                    if e.is_data_error() {
                        WorkError::User(format!("stack: {e}"))
                    } else {
                        internal(e)
                    }
                })?;
            let sha = crate::util::sha256_file(&up).ok();
            let profile = calibrate(
                &setup,
                &frames,
                &z,
                &CalibrateParams::default(),
                (name, sha),
                &|_, _, _| {},
            )
            .map_err(|e| WorkError::User(e.to_string()))?;
            drop(frames);
            let dir = st2.path("calibrations", &id, "");
            profile.save(&dir, false).map_err(internal)?;
            serde_json::to_string(&profile.summary).map_err(internal)
        };
        let Some(res) = background(&st, running, work).await else {
            return;
        };
        let _ = std::fs::remove_file(&upload);
        let r = match res {
            Ok(Ok(summary)) => st
                .db
                .set_calibration(&ids, state::DONE, None, Some(&summary)),
            Ok(Err(e)) => {
                if let WorkError::Internal(m) = &e {
                    tracing::error!(calibration = %ids, error = %m, "calibration failed");
                }
                st.db
                    .set_calibration(&ids, state::FAILED, Some(&e.message()), None)
            }
            Err(e) => {
                tracing::error!(calibration = %ids, error = %e, "calibration task panicked");
                st.db
                    .set_calibration(&ids, state::FAILED, Some("internal error"), None)
            }
        };
        if let Err(e) = r {
            tracing::error!(error = %e, "db");
        }
    });
}

/// Start a localisation job in the background.
pub(crate) fn spawn_job(
    st: AppState,
    id: Uuid,
    calibration: Uuid,
    params: LocalizeParams,
    range: Option<(usize, usize)>,
    ctl: Arc<JobCtl>,
) {
    tokio::spawn(async move {
        let ids = id.to_string();
        let upload = st.path("uploads", &id, ".tif");
        let finish = |st: &AppState| {
            let _ = std::fs::remove_file(&upload);
            if let Ok(mut m) = st.jobs.lock() {
                m.remove(&ids);
            }
        };
        let running = || {
            if ctl.cancel.load(Ordering::SeqCst)
                || !st
                    .db
                    .transition_job(&ids, state::QUEUED, state::RUNNING)
                    .unwrap_or(false)
            {
                // Cancelled while queued (the DELETE handler already recorded it).
                finish(&st);
                return false;
            }
            true
        };
        let st2 = st.clone();
        let ctl2 = ctl.clone();
        let work = move || localize_job(&st2, id, calibration, &params, range, &ctl2);
        let Some(res) = background(&st, running, work).await else {
            return;
        };
        let done = ctl.frames_done.load(Ordering::Relaxed) as i64;
        let r = match res {
            Ok(Ok(n)) => st.db.set_job(&ids, state::DONE, None, done, n as i64),
            Ok(Err(WorkError::Cancelled)) => st.db.set_job(&ids, state::CANCELLED, None, done, 0),
            Ok(Err(e)) => {
                if let WorkError::Internal(m) = &e {
                    tracing::error!(job = %ids, error = %m, "job failed");
                }
                st.db
                    .set_job(&ids, state::FAILED, Some(&e.message()), done, 0)
            }
            Err(e) => {
                tracing::error!(job = %ids, error = %e, "job task panicked");
                st.db
                    .set_job(&ids, state::FAILED, Some("internal error"), done, 0)
            }
        };
        if let Err(e) = r {
            tracing::error!(error = %e, "db");
        }
        finish(&st);
    });
}

/// Localise a job's upload into `results/<id>.csv` (temp file + rename) and its metadata sidecar; returns the
/// number of localisations.
fn localize_job(
    st: &AppState,
    id: Uuid,
    calibration: Uuid,
    params: &LocalizeParams,
    range: Option<(usize, usize)>,
    ctl: &JobCtl,
) -> Result<usize, WorkError> {
    let profile = st.profile(&calibration).map_err(internal)?;
    let loc = Localizer::new(&profile, params).map_err(|e| WorkError::User(e.to_string()))?;
    let upload = st.path("uploads", &id, ".tif");
    let mut source = FrameReader::open_with_limits(&upload, st.cfg.limits).map_err(|e| {
        if e.is_data_error() {
            WorkError::User(format!("frames: {e}"))
        } else {
            internal(e)
        }
    })?;
    let tmp = tempfile::Builder::new()
        .prefix(".job-")
        .tempfile_in(st.tmp_dir())
        .map_err(internal)?;
    let mut w = TableWriter::new(
        std::io::BufWriter::new(tmp.reopen().map_err(internal)?),
        TableFormat::Csv,
    )
    .map_err(internal)?;
    let mut n = 0u64;
    let mut sink_err: Option<std::io::Error> = None;
    let res = run(
        &loc,
        &mut source as &mut dyn FrameSource,
        range,
        &mut |_, r: FrameResult| {
            for l in &r.locs {
                n += 1;
                if let Err(e) = w.write_row(l, n) {
                    let m = e.to_string();
                    sink_err = Some(e);
                    return Err(LocalizeError::Sink(m));
                }
            }
            ctl.localizations.fetch_add(r.locs.len(), Ordering::Relaxed);
            st.metrics.frames.fetch_add(1, Ordering::Relaxed);
            st.metrics
                .localizations
                .fetch_add(r.locs.len() as u64, Ordering::Relaxed);
            Ok(())
        },
        &|d| ctl.frames_done.store(d, Ordering::Relaxed),
        &|| ctl.cancel.load(Ordering::Relaxed),
    );
    let stats = match res {
        Ok(s) => s,
        Err(LocalizeError::Cancelled) => return Err(WorkError::Cancelled),
        Err(e) => {
            if let Some(se) = sink_err {
                return Err(internal(se));
            }
            return Err(WorkError::User(e.to_string()));
        }
    };
    let mut inner = w.finish(&serde_json::Value::Null).map_err(internal)?;
    inner.flush().map_err(internal)?;
    drop(inner);
    tmp.as_file().sync_all().map_err(internal)?;
    let meta = run_metadata(
        &profile,
        params,
        &stats,
        &["upload".to_string()],
        Some(&calibration.to_string()),
    );
    let side = st.path("results", &id, ".json");
    let text = serde_json::to_string_pretty(&meta).map_err(internal)?;
    crate::util::write_atomic(&side, text.as_bytes()).map_err(internal)?;
    publish(tmp, &st.path("results", &id, ".csv")).map_err(internal)?;
    Ok(n as usize)
}

/// Write a closed session's table to `results/<job>.csv` (+ sidecar) atomically.
pub(crate) fn save_session_table(st: &AppState, job: &Uuid, s: &Session) -> Result<(), ApiError> {
    let tmp = tempfile::Builder::new()
        .prefix(".session-")
        .tempfile_in(st.tmp_dir())?;
    let mut w = TableWriter::new(std::io::BufWriter::new(tmp.reopen()?), TableFormat::Csv)?;
    for (i, l) in s.rows.iter().enumerate() {
        w.write_row(l, i as u64 + 1)?;
    }
    w.finish(&serde_json::Value::Null)?.flush()?;
    tmp.as_file().sync_all()?;
    let meta = serde_json::json!({
        "ckm_version": env!("CARGO_PKG_VERSION"),
        "calibration_id": s.loc.profile().summary.id,
        "server_calibration_id": s.calibration_id.to_string(),
        "params": s.params,
        "frames": s.frames,
        "localizations": s.rows.len(),
        "source": "live session",
        "frame_numbering": "1-based in CSV, 0-based in JSON/NDJSON",
    });
    let text = serde_json::to_string_pretty(&meta).map_err(ApiError::internal)?;
    crate::util::write_atomic(&st.path("results", job, ".json"), text.as_bytes())?;
    publish(tmp, &st.path("results", job, ".csv"))?;
    Ok(())
}

/// Move a finished (synced) temporary result file into place with the mode of every other output file
/// (tempfile creates 0600, sidecars are 0644), and sync the directory.
fn publish(tmp: tempfile::NamedTempFile, dest: &std::path::Path) -> std::io::Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        tmp.as_file()
            .set_permissions(std::fs::Permissions::from_mode(0o644))?;
    }
    tmp.persist(dest).map_err(|e| e.error)?;
    match dest.parent() {
        Some(d) => crate::util::sync_dir(d),
        None => Ok(()),
    }
}

/// Run a queued depth map on a worker and record the outcome.
pub(crate) fn spawn_depthmap(
    st: AppState,
    id: Uuid,
    profile: Arc<Profile>,
    cal: DepthCalibration,
    frame: Array2<f32>,
    opts: DepthOptions,
) {
    tokio::spawn(async move {
        let ids = id.to_string();
        let running = || {
            if let Err(e) = st.db.set_depthmap(&ids, state::RUNNING, None, None) {
                tracing::error!(error = %e, "db");
            }
            true
        };
        let st2 = st.clone();
        let work = move || -> Result<String, ApiError> {
            let run = output::run(&profile, &cal, frame.view(), &opts)?;
            let summary = output::summary_json(&run.result, &run.params, run.seconds);
            let part = st2.tmp_dir().join(format!("{id}.depthmap"));
            output::write_outputs(&part, &run.result, &summary)?;
            crate::util::rename_synced(&part, &st2.path("depthmaps", &id, ""))?;
            serde_json::to_string(&summary).map_err(ApiError::internal)
        };
        let Some(res) = background(&st, running, work).await else {
            return;
        };
        let r = match res {
            Ok(Ok(summary)) => st.db.set_depthmap(&ids, state::DONE, None, Some(&summary)),
            Ok(Err(e)) => {
                let msg = if e.status().is_server_error() {
                    tracing::error!(depthmap = %ids, error = %e, "depth map failed");
                    "internal error (see the server log)".to_string()
                } else {
                    e.to_string()
                };
                st.db.set_depthmap(&ids, state::FAILED, Some(&msg), None)
            }
            Err(e) => {
                tracing::error!(depthmap = %ids, error = %e, "depth-map task panicked");
                st.db
                    .set_depthmap(&ids, state::FAILED, Some("internal error"), None)
            }
        };
        if let Err(e) = r {
            tracing::error!(error = %e, "db");
        }
    });
}
