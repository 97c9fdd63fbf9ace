//! The server's configuration and shared state: the data directory's layout, the database, the worker
//! semaphore, cached profiles, running jobs' progress and the live sessions held in memory.

use std::collections::HashMap;
use std::net::IpAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use uuid::Uuid;

use super::db::Db;
use super::error::{poison, ApiError, ApiResult};
use crate::io::table::Localization;
use crate::io::tiff::ReadLimits;
use crate::localize::{LocalizeParams, LocalizeScratch, Localizer};
use crate::profile::Profile;

/// Server configuration (from `ckm serve` options).
#[derive(Debug, Clone)]
pub struct Config {
    /// Data directory (database, profiles, uploads, results).
    pub data_dir: PathBuf,
    /// Largest request body (bytes); larger → 413.
    pub max_upload_bytes: usize,
    /// Worker permits for CPU-heavy work (≥ 1).
    pub workers: usize,
    /// Most jobs + calibrations waiting for a worker; more → 429.
    pub max_queued: usize,
    /// Bearer token required on every route except `/healthz`, if set.
    pub token: Option<String>,
    /// Frame size and count limits for uploaded TIFFs and raw frames.
    pub limits: ReadLimits,
    /// Request timeout: idle time allowed while reading a body, and, on routes that do not upload, the
    /// whole time until the response head ([`super::is_upload`]); also the most time a connection may
    /// take to send a request's headers (or stay idle between requests) before it is closed.
    pub request_timeout: Duration,
    /// Most open client connections; further connections wait in the listen backlog.
    pub max_connections: usize,
    /// Most bytes one request may decode its frames into (f32 px × 4 bytes; a calibration stack whole,
    /// a session batch all its frames); also bounds an imported profile's unpacked size. More → 413.
    pub max_decoded_bytes: usize,
    /// Most open live sessions; more → 429.
    pub max_sessions: usize,
    /// A live session with no request for this long is closed (its table kept as a job).
    pub session_idle: Duration,
    /// Most session frame batches being received or localised at once; more → 429.
    pub max_session_uploads: usize,
    /// Host names (lower case, without port) accepted in `Host` besides `localhost` and the addresses
    /// the server listens on; `*` accepts any.
    pub allowed_hosts: Vec<String>,
    /// Origins (`scheme://host[:port]`) whose cross-origin requests are allowed (with CORS headers).
    pub cors_origins: Vec<String>,
    /// The address the server listens on (set by [`super::serve_on`]); `Host` may name it. None:
    /// loopback addresses only.
    pub bind_ip: Option<IpAddr>,
}

impl Config {
    /// Defaults for `data_dir`: 2 GiB uploads, 2 workers, 16 queued, no token, default read limits, 60 s,
    /// 512 connections, 1 GiB decoded per request, 16 sessions idle for at most 30 min, 4 session
    /// uploads at once, no extra hosts or origins.
    pub fn new(data_dir: impl Into<PathBuf>) -> Self {
        Self {
            data_dir: data_dir.into(),
            max_upload_bytes: 2048 * 1024 * 1024,
            workers: 2,
            max_queued: 16,
            token: None,
            limits: ReadLimits::default(),
            request_timeout: Duration::from_secs(60),
            max_connections: 512,
            max_decoded_bytes: 1024 * 1024 * 1024,
            max_sessions: 16,
            session_idle: Duration::from_secs(1800),
            max_session_uploads: 4,
            allowed_hosts: Vec::new(),
            cors_origins: Vec::new(),
            bind_ip: None,
        }
    }
}

/// Live progress (frames done) and cancellation flag of a running job.
#[derive(Debug, Default)]
pub struct JobCtl {
    pub(crate) cancel: AtomicBool,
    pub(crate) frames_done: AtomicUsize,
    /// Localisations written so far (while running).
    pub(crate) localizations: AtomicUsize,
}

/// Prometheus counters (frames, localisations, requests, busy workers).
#[derive(Debug, Default)]
pub struct Metrics {
    pub(crate) frames: AtomicU64,
    pub(crate) localizations: AtomicU64,
    pub(crate) requests: AtomicU64,
    pub(crate) busy_workers: AtomicUsize,
}

/// A live session: the localiser, its buffers (one per rayon thread) and the table so far.
pub struct Session {
    pub(crate) loc: Localizer,
    /// One scratch per rayon thread that has worked on this session (frames of a batch run in parallel).
    pub(crate) scratch: Vec<Mutex<LocalizeScratch>>,
    pub(crate) rows: Vec<Localization>,
    pub(crate) frames: u32,
    pub(crate) calibration_id: Uuid,
    pub(crate) params: LocalizeParams,
    /// When the session last served a request (for the idle expiry).
    pub(crate) last_used: Instant,
    /// The session's place among `max_sessions` (released when the session is dropped).
    pub(crate) _slot: OwnedSemaphorePermit,
}

/// Shared state of the server (cheap to clone).
#[derive(Clone)]
pub struct AppState {
    inner: Arc<Inner>,
}

/// The state behind [`AppState`] (fields are private to the crate).
pub struct Inner {
    pub(crate) cfg: Config,
    pub(crate) db: Db,
    pub(crate) sem: Arc<Semaphore>,
    pub(crate) profiles: Mutex<HashMap<String, Arc<Profile>>>,
    pub(crate) jobs: Mutex<HashMap<String, Arc<JobCtl>>>,
    pub(crate) sessions: Mutex<HashMap<String, Arc<Mutex<Session>>>>,
    /// Places for open sessions (`max_sessions` permits).
    pub(crate) session_slots: Arc<Semaphore>,
    /// Places for session batches in flight (`max_session_uploads` permits).
    pub(crate) upload_slots: Arc<Semaphore>,
    /// Admissions to the queue checked but not yet inserted; the lock also orders admissions against
    /// deleting a calibration ([`AppState::reserve_queue`]).
    pub(crate) admission: Mutex<usize>,
    pub(crate) metrics: Metrics,
}

impl std::ops::Deref for AppState {
    type Target = Inner;
    fn deref(&self) -> &Inner {
        &self.inner
    }
}

impl AppState {
    /// Open the data directory: create its folders, open the database, mark interrupted work failed, empty
    /// `tmp/`.
    ///
    /// # Errors
    /// The directory or database cannot be created.
    pub fn open(cfg: Config) -> Result<Self, ApiError> {
        for d in ["calibrations", "uploads", "results", "depthmaps", "tmp"] {
            std::fs::create_dir_all(cfg.data_dir.join(d))?;
        }
        if let Ok(rd) = std::fs::read_dir(cfg.data_dir.join("tmp")) {
            for e in rd.flatten() {
                let p = e.path();
                let _ = if p.is_dir() {
                    std::fs::remove_dir_all(&p)
                } else {
                    std::fs::remove_file(&p)
                };
            }
        }
        let db = Db::open(&cfg.data_dir.join("ckm.sqlite"))?;
        let (c, j, s) = db.recover()?;
        if c + j + s > 0 {
            tracing::warn!(
                calibrations = c,
                jobs = j,
                sessions = s,
                "marked work interrupted by a previous shutdown as failed"
            );
        }
        // Uploads of jobs that will never run.
        if let Ok(rd) = std::fs::read_dir(cfg.data_dir.join("uploads")) {
            for e in rd.flatten() {
                let _ = std::fs::remove_file(e.path());
            }
        }
        let workers = cfg.workers.max(1);
        Ok(Self {
            inner: Arc::new(Inner {
                sem: Arc::new(Semaphore::new(workers)),
                session_slots: Arc::new(Semaphore::new(cfg.max_sessions)),
                upload_slots: Arc::new(Semaphore::new(cfg.max_session_uploads.max(1))),
                admission: Mutex::new(0),
                cfg,
                db,
                profiles: Mutex::new(HashMap::new()),
                jobs: Mutex::new(HashMap::new()),
                sessions: Mutex::new(HashMap::new()),
                metrics: Metrics::default(),
            }),
        })
    }

    /// `<data>/<sub>/<id><ext>`.
    pub(crate) fn path(&self, sub: &str, id: &Uuid, ext: &str) -> PathBuf {
        // `id` is a parsed UUID: its canonical text is the only id-derived part of any path.
        self.cfg.data_dir.join(sub).join(format!("{id}{ext}"))
    }

    /// `<data>/tmp`, where partial files are written before they are renamed into place.
    pub(crate) fn tmp_dir(&self) -> PathBuf {
        self.cfg.data_dir.join("tmp")
    }

    /// True if `p` is inside the data directory (defence in depth for file operations).
    pub(crate) fn inside_data(&self, p: &Path) -> bool {
        p.starts_with(&self.cfg.data_dir)
    }

    /// Full profile of a finished calibration (cached). Blocking: call from a worker thread.
    pub(crate) fn profile(&self, id: &Uuid) -> Result<Arc<Profile>, ApiError> {
        let key = id.to_string();
        if let Some(p) = self.profiles.lock().map_err(poison)?.get(&key) {
            return Ok(p.clone());
        }
        let dir = self.path("calibrations", id, "");
        let p = Arc::new(Profile::load(&dir).map_err(ApiError::internal)?);
        self.profiles.lock().map_err(poison)?.insert(key, p.clone());
        Ok(p)
    }

    /// Run `work` on a blocking thread while holding a worker permit (waiting for one if all are busy).
    pub(crate) async fn on_worker<T: Send + 'static>(
        &self,
        work: impl FnOnce() -> ApiResult<T> + Send + 'static,
    ) -> ApiResult<T> {
        let permit = self
            .sem
            .clone()
            .acquire_owned()
            .await
            .map_err(ApiError::internal)?;
        tokio::task::spawn_blocking(move || {
            let _permit = permit;
            work()
        })
        .await?
    }

    /// A place in the queue of jobs, calibrations and depth maps waiting for a worker, or 429 when
    /// `max_queued` are already waiting. The place counts as queued from now on; [`QueueSlot::commit`]
    /// inserts the row under the same lock, so parallel submissions can never exceed the bound.
    pub(crate) fn reserve_queue(&self) -> ApiResult<QueueSlot> {
        let mut pending = self.admission.lock().map_err(poison)?;
        if self.db.queued()? as usize + *pending >= self.cfg.max_queued {
            return Err(ApiError::TooManyRequests {
                msg: format!(
                    "{} jobs/calibrations/depth maps are already waiting for a worker; retry later",
                    self.cfg.max_queued
                ),
                retry_after_s: 5,
            });
        }
        *pending += 1;
        Ok(QueueSlot {
            st: self.clone(),
            live: true,
        })
    }

    /// Take every worker permit until the returned guard is dropped: queued work waits (maintenance,
    /// e.g. before a backup of the data directory); running work finishes first.
    ///
    /// # Errors
    /// The worker semaphore is closed (never while the state lives).
    pub async fn pause_workers(&self) -> ApiResult<WorkersPaused> {
        let n = u32::try_from(self.cfg.workers.max(1)).map_err(ApiError::internal)?;
        let p = self
            .sem
            .clone()
            .acquire_many_owned(n)
            .await
            .map_err(ApiError::internal)?;
        Ok(WorkersPaused { _permit: p })
    }

    /// Close every live session idle for longer than `session_idle`: each is stored as a job like
    /// `DELETE /v1/sessions/{id}` would. A session busy with a batch is never idle. Blocking (writes the
    /// tables): call from a blocking thread.
    pub(crate) fn expire_sessions(&self) -> ApiResult<usize> {
        let idle: Vec<(String, Arc<Mutex<Session>>)> = {
            let mut map = self.sessions.lock().map_err(poison)?;
            let ids: Vec<String> = map
                .iter()
                .filter(|(_, s)| {
                    s.try_lock()
                        .is_ok_and(|s| s.last_used.elapsed() > self.cfg.session_idle)
                })
                .map(|(k, _)| k.clone())
                .collect();
            ids.into_iter()
                .filter_map(|k| map.remove(&k).map(|s| (k, s)))
                .collect()
        };
        let n = idle.len();
        for (id, s) in idle {
            let id = Uuid::try_parse(&id).map_err(ApiError::internal)?;
            super::routes::close_session(self, id, &s)?;
            tracing::info!(session = %id, "closed an idle session");
        }
        Ok(n)
    }
}

/// Every worker permit, held ([`AppState::pause_workers`]); dropping it resumes the workers.
pub struct WorkersPaused {
    _permit: OwnedSemaphorePermit,
}

/// A reserved place in the queue ([`AppState::reserve_queue`]); released when dropped uncommitted.
pub(crate) struct QueueSlot {
    st: AppState,
    live: bool,
}

impl QueueSlot {
    /// Run `insert` (which must insert the queued row) under the admission lock and give the place up
    /// to that row.
    pub(crate) fn commit<T>(mut self, insert: impl FnOnce() -> ApiResult<T>) -> ApiResult<T> {
        let mut pending = self.st.admission.lock().map_err(poison)?;
        let r = insert();
        *pending = pending.saturating_sub(1);
        self.live = false;
        r
    }
}

impl Drop for QueueSlot {
    fn drop(&mut self) {
        if self.live {
            if let Ok(mut p) = self.st.admission.lock() {
                *p = p.saturating_sub(1);
            }
        }
    }
}
