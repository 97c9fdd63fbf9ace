//! The server's configuration and shared state: the data directory's layout, the database, the worker
//! semaphore, cached profiles, running jobs' progress and the live sessions held in memory.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use tokio::sync::Semaphore;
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
    /// whole time until the response head ([`super::is_upload`]).
    pub request_timeout: Duration,
}

impl Config {
    /// Defaults for `data_dir`: 2 GiB uploads, 2 workers, 16 queued, no token, default read limits, 60 s.
    pub fn new(data_dir: impl Into<PathBuf>) -> Self {
        Self {
            data_dir: data_dir.into(),
            max_upload_bytes: 2048 * 1024 * 1024,
            workers: 2,
            max_queued: 16,
            token: None,
            limits: ReadLimits::default(),
            request_timeout: Duration::from_secs(60),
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

    /// 429 when `max_queued` jobs, calibrations and depth maps already wait for a worker.
    pub(crate) fn check_queue(&self) -> ApiResult<()> {
        if self.db.queued()? as usize >= self.cfg.max_queued {
            return Err(ApiError::TooManyRequests {
                msg: format!(
                    "{} jobs/calibrations/depth maps are already waiting for a worker; retry later",
                    self.cfg.max_queued
                ),
                retry_after_s: 5,
            });
        }
        Ok(())
    }
}
