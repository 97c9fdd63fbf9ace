//! # HTTP service (`ckm serve`)
//!
//! A small REST service around the library: calibrate from an uploaded bead stack, localise uploaded movies as
//! background jobs, localise frames live as they arrive from a camera (sessions), and compute depth maps of
//! extended scenes from one biplane frame (as `ckm depthmap`). Built on axum + tokio.
//!
//! ## Routes
//! [`ROUTES`] is the single list of (method, path) pairs: [`app`] builds the router from it and a test checks
//! it against `api/openapi.yaml` both ways. Ids are server-generated UUIDs; a path id that is not a UUID is
//! rejected (400) before anything else happens, so no user string ever becomes part of a file path.
//!
//! ## State on disk (`--data DIR`)
//! - `ckm.sqlite` — SQLite (WAL) with one row per calibration, job, session and depth map ([`db`]).
//! - `calibrations/<id>/` — calibration profiles (written with [`crate::profile::Profile::save`], atomic).
//! - `uploads/<id>.tif` — a job's uploaded frames (streamed to disk while uploading; removed when the job ends).
//! - `results/<id>.csv` + `results/<id>.json` — a finished job's table (ThunderSTORM CSV, frames 1-based) and
//!   its metadata; written to `tmp/` and renamed into place, and the row is marked `done` only afterwards.
//! - `depthmaps/<id>/` — a finished depth map's outputs (those of `ckm depthmap`), written into `tmp/` and
//!   the directory renamed into place before the row is marked `done`.
//! - `tmp/` — partial files; emptied at startup.
//!
//! On startup, calibrations and jobs left `queued` or `running` by a crash are marked `failed` with error
//! `"interrupted"`, and open sessions `failed`: nothing half-written is ever served.
//!
//! ## Work scheduling
//! CPU-heavy work (TIFF decoding of uploads, calibration, localisation, depth maps, rendering) runs in
//! `tokio::task::spawn_blocking` behind a semaphore of `--workers` permits, so the async runtime stays free:
//! `/healthz` answers while every worker is busy. At most `--max-queued` jobs + calibrations + depth maps wait for a
//! worker; beyond that submissions get `429 Too Many Requests` with `Retry-After`.
//!
//! ## Errors
//! Every error is one [`ApiError`] variant, rendered by one `IntoResponse` as `application/problem+json`
//! `{type, title, status, detail}`; 5xx details are logged with the request id (`x-request-id`) and never sent.
//!
//! ## Security
//! Loopback address by default. With `--token-file`, every route except `/healthz` requires
//! `Authorization: Bearer <token>` (compared in constant time); missing or wrong → 401.

pub mod db;
mod depthmaps;
pub mod error;
pub mod import;
mod jobs;
mod plots;
mod routes;
mod tables;

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use axum::extract::{DefaultBodyLimit, Request, State};
use axum::http::{header, HeaderValue};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};
use axum::Router;
use tokio::sync::Semaphore;

use crate::io::tiff::ReadLimits;
use crate::profile::Profile;

pub use error::{ApiError, ApiResult};
pub use routes::decode_frame_batch;

/// Every route of the API as (HTTP method, axum path); the router is built from this list and the OpenAPI
/// document must list exactly these.
pub const ROUTES: &[(&str, &str)] = &[
    ("GET", "/healthz"),
    ("GET", "/metrics"),
    ("GET", "/v1/calibrations"),
    ("POST", "/v1/calibrations"),
    ("GET", "/v1/calibrations/{id}"),
    ("POST", "/v1/calibrations:import"),
    ("DELETE", "/v1/calibrations/{id}"),
    ("GET", "/v1/calibrations/{id}/plots/{file}"),
    ("GET", "/v1/jobs"),
    ("POST", "/v1/jobs"),
    ("GET", "/v1/jobs/{id}"),
    ("DELETE", "/v1/jobs/{id}"),
    ("GET", "/v1/jobs/{id}/localizations"),
    ("GET", "/v1/jobs/{id}/render.png"),
    ("POST", "/v1/sessions"),
    ("GET", "/v1/sessions/{id}"),
    ("DELETE", "/v1/sessions/{id}"),
    ("POST", "/v1/sessions/{id}/frames"),
    ("GET", "/v1/sessions/{id}/localizations"),
    ("POST", "/v1/depthmaps"),
    ("GET", "/v1/depthmaps/{id}"),
    ("DELETE", "/v1/depthmaps/{id}"),
    ("GET", "/v1/depthmaps/{id}/{file}"),
];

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
    /// whole time until the response head ([`is_upload`]).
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

/// Shared state of the server (cheap to clone).
#[derive(Clone)]
pub struct AppState {
    inner: Arc<Inner>,
}

/// The state behind [`AppState`] (fields are private to the crate).
pub struct Inner {
    pub(crate) cfg: Config,
    pub(crate) db: db::Db,
    pub(crate) sem: Arc<Semaphore>,
    pub(crate) profiles: Mutex<HashMap<String, Arc<Profile>>>,
    pub(crate) jobs: Mutex<HashMap<String, Arc<JobCtl>>>,
    pub(crate) sessions: Mutex<HashMap<String, Arc<Mutex<jobs::Session>>>>,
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
        let db = db::Db::open(&cfg.data_dir.join("ckm.sqlite"))?;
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

    pub(crate) fn path(&self, sub: &str, id: &uuid::Uuid, ext: &str) -> PathBuf {
        // `id` is a parsed UUID: its canonical text is the only id-derived part of any path.
        self.cfg.data_dir.join(sub).join(format!("{id}{ext}"))
    }

    pub(crate) fn tmp_dir(&self) -> PathBuf {
        self.cfg.data_dir.join("tmp")
    }

    /// Full profile of a finished calibration (cached). Blocking: call from a worker thread.
    pub(crate) fn profile(&self, id: &uuid::Uuid) -> Result<Arc<Profile>, ApiError> {
        let key = id.to_string();
        if let Some(p) = self.profiles.lock().map_err(poison)?.get(&key) {
            return Ok(p.clone());
        }
        let dir = self.path("calibrations", id, "");
        let p = Arc::new(Profile::load(&dir).map_err(ApiError::internal)?);
        self.profiles.lock().map_err(poison)?.insert(key, p.clone());
        Ok(p)
    }
}

pub(crate) fn poison<T>(_: T) -> ApiError {
    ApiError::Internal("lock poisoned".into())
}

/// Parse a path id: only canonical UUIDs are accepted (400 otherwise).
pub(crate) fn parse_id(s: &str) -> Result<uuid::Uuid, ApiError> {
    uuid::Uuid::try_parse(s).map_err(|_| ApiError::BadRequest("malformed id: ids are UUIDs".into()))
}

async fn auth(State(st): State<AppState>, req: Request, next: Next) -> Response {
    st.metrics.requests.fetch_add(1, Ordering::Relaxed);
    if let Some(token) = &st.cfg.token {
        if req.uri().path() != "/healthz" {
            use subtle::ConstantTimeEq;
            let given = req
                .headers()
                .get(header::AUTHORIZATION)
                .and_then(|v| v.to_str().ok())
                .and_then(|v| v.strip_prefix("Bearer "))
                .unwrap_or("");
            // ct_eq on slices of different lengths is false (length is not secret).
            if !bool::from(given.as_bytes().ct_eq(token.as_bytes())) {
                return ApiError::Unauthorized.into_response();
            }
        }
    }
    if let Some(len) = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok())
    {
        if len > st.cfg.max_upload_bytes as u64 {
            return too_large(st.cfg.max_upload_bytes).into_response();
        }
    }
    next.run(req).await
}

/// Routes whose body is an upload of unbounded length: they get an idle timeout on the body (no bytes for
/// `request_timeout` → 408) instead of a timeout on the whole request.
pub fn is_upload(method: &str, path: &str) -> bool {
    method == "POST"
        && matches!(
            path,
            "/v1/calibrations"
                | "/v1/calibrations:import"
                | "/v1/jobs"
                | "/v1/depthmaps"
                | "/v1/sessions/{id}/frames"
        )
}

#[derive(Clone, Copy)]
struct TimeoutCfg {
    timeout: Duration,
    upload: bool,
}

fn timeout_error(t: Duration, what: &str) -> Response {
    ApiError::RequestTimeout(format!(
        "{what} within the request timeout of {:.1} s",
        t.as_secs_f64()
    ))
    .into_response()
}

/// Request timeouts. Every request body gets an idle timeout: when the client sends nothing for
/// `timeout` while the handler waits for data, the body fails and the response is 408. Non-upload routes
/// also get a timeout on the whole exchange up to the response head (408); a streamed response body (a
/// large table) is not cut.
async fn timeouts(State(t): State<TimeoutCfg>, req: Request, next: Next) -> Response {
    use futures_util::StreamExt;
    let stalled = Arc::new(AtomicBool::new(false));
    let (parts, body) = req.into_parts();
    let flag = stalled.clone();
    let d = t.timeout;
    let stream = futures_util::stream::unfold(Some(body.into_data_stream()), move |s| {
        let flag = flag.clone();
        async move {
            let mut s = s?;
            match tokio::time::timeout(d, s.next()).await {
                Ok(Some(item)) => Some((item, Some(s))),
                Ok(None) => None,
                Err(_) => {
                    flag.store(true, Ordering::SeqCst);
                    let e = std::io::Error::new(
                        std::io::ErrorKind::TimedOut,
                        "the client sent no data within the request timeout",
                    );
                    Some((Err(axum::Error::new(e)), None))
                }
            }
        }
    });
    let req = Request::from_parts(parts, axum::body::Body::from_stream(stream));
    let resp = if t.upload {
        next.run(req).await
    } else {
        match tokio::time::timeout(t.timeout, next.run(req)).await {
            Ok(r) => r,
            Err(_) => return timeout_error(t.timeout, "the request was not completed"),
        }
    };
    if stalled.load(Ordering::SeqCst) {
        return timeout_error(t.timeout, "the client sent no data");
    }
    resp
}

pub(crate) fn too_large(limit: usize) -> ApiError {
    ApiError::PayloadTooLarge(format!(
        "the request body exceeds the server's limit of {} MiB",
        limit / (1024 * 1024)
    ))
}

/// The router with every route of [`ROUTES`], auth, body limit, request ids, tracing and timeouts.
pub fn app(state: AppState) -> Router {
    use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
    let mut r: Router<AppState> = Router::new();
    for &(m, p) in ROUTES {
        if let Some(h) = routes::handler(m, p) {
            let t = TimeoutCfg {
                timeout: state.cfg.request_timeout,
                upload: is_upload(m, p),
            };
            r = r.route(
                p,
                h.layer(axum::middleware::from_fn_with_state(t, timeouts)),
            );
        }
    }
    let limit = state.cfg.max_upload_bytes;
    let trace = tower_http::trace::TraceLayer::new_for_http().make_span_with(|req: &Request| {
        let rid = req
            .headers()
            .get("x-request-id")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("-");
        tracing::info_span!("request", method = %req.method(), path = %req.uri().path(), request_id = %rid)
    });
    r.fallback(routes::not_found)
        .method_not_allowed_fallback(routes::method_not_allowed)
        .layer(DefaultBodyLimit::max(limit))
        .layer(axum::middleware::from_fn_with_state(state.clone(), auth))
        .layer(trace)
        .layer(PropagateRequestIdLayer::x_request_id())
        .layer(SetRequestIdLayer::x_request_id(MakeRequestUuid))
        .with_state(state)
}

/// Run the server on `addr` until SIGTERM or Ctrl-C, then finish in-flight requests.
///
/// # Errors
/// The address cannot be bound, or the data directory cannot be opened.
pub async fn serve(addr: std::net::SocketAddr, cfg: Config) -> Result<(), ApiError> {
    let state = AppState::open(cfg)?;
    let listener = tokio::net::TcpListener::bind(addr).await?;
    let local = listener.local_addr()?;
    tracing::info!(%local, data = %state.cfg.data_dir.display(), workers = state.cfg.workers, "ckm serve listening");
    eprintln!("ckm serve listening on http://{local}");
    axum::serve(listener, app(state))
        .with_graceful_shutdown(shutdown_signal())
        .await?;
    tracing::info!("ckm serve stopped");
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {},
        _ = term => {},
    }
    tracing::info!("shutdown signal received");
}

/// Problem-free JSON response with a status.
pub(crate) fn json_response(status: axum::http::StatusCode, v: serde_json::Value) -> Response {
    let mut r = (status, v.to_string()).into_response();
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("application/json"),
    );
    r
}

/// True if `p` is inside the data directory (defence in depth for file operations).
pub(crate) fn inside(base: &Path, p: &Path) -> bool {
    p.starts_with(base)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_route_has_a_handler_and_routes_are_unique() {
        let mut seen = std::collections::HashSet::new();
        for &(m, p) in ROUTES {
            assert!(routes::handler(m, p).is_some(), "no handler for {m} {p}");
            assert!(seen.insert((m, p)), "duplicate route {m} {p}");
        }
        assert!(routes::handler("GET", "/nope").is_none());
    }

    #[test]
    fn ids_must_be_uuids() {
        for bad in [
            "../../etc",
            "..%2F..%2Fetc",
            "",
            "abc",
            "00000000-0000-0000-0000-00000000000g",
        ] {
            assert!(
                matches!(parse_id(bad), Err(ApiError::BadRequest(_))),
                "{bad}"
            );
        }
        let u = uuid::Uuid::new_v4();
        assert_eq!(parse_id(&u.to_string()).unwrap(), u);
    }
}
