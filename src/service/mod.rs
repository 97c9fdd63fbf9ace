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
//! ## Layout
//! `routes/` holds one module per resource (health, calibrations, import, plots, jobs, results, sessions,
//! depth maps) with its handlers. Handlers read requests through `request` (the one multipart loop, typed
//! fields, uploads, the localisation options), answer through `reply` and hand CPU-heavy work to `workers`;
//! `state` is the shared state ([`AppState`]), [`db`] the database, `tables` streams result tables,
//! `frames` decodes the frame batches of live sessions, [`import`] unpacks and validates imported
//! profiles and `middleware` checks tokens, body sizes and timeouts.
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
//! Loopback address by default (a warning at startup when it is not and no token is set). With
//! `--token-file`, every route except `/healthz` requires `Authorization: Bearer <token>` (compared in
//! constant time); missing or wrong → 401. Against web pages in a browser on the same machine: a `Host`
//! that is not `localhost`, a loopback or listening address or an allowed name → 403 (DNS rebinding), and
//! a state-changing request whose `Origin` is another site's → 403 (CSRF) unless that origin is allowed
//! (then with CORS headers) — see `middleware`.
//!
//! ## Resource bounds
//! [`serve_on`] serves HTTP/1.1 with a header-read timeout (a connection that does not send a request's
//! headers within `request_timeout`, or stays idle that long between requests, is closed) and at most
//! `max_connections` connections. Uploads decode to at most `max_decoded_bytes` per request (a
//! calibration stack whole, a session batch's frames), every page's declared size is checked before it
//! is decoded; decoding runs only on the `workers` permits, so the process decodes at most
//! `workers × max_decoded_bytes` at once. Queue admission is atomic; live sessions and their batches in
//! flight are capped (429 + `Retry-After`), and idle sessions are closed.

pub mod db;
pub mod error;
mod frames;
pub mod import;
mod middleware;
mod reply;
mod request;
mod routes;
mod state;
mod tables;
mod workers;

use axum::extract::{DefaultBodyLimit, Request};
use axum::Router;

pub use error::{ApiError, ApiResult};
pub use frames::{decode_frame_batch, BatchLimits};
pub use middleware::{host_allowed, is_upload};
pub use routes::ROUTES;
pub use state::{AppState, Config, Inner, JobCtl, Metrics, WorkersPaused};

/// The router with every route of [`ROUTES`], auth, body limit, request ids, tracing and timeouts.
pub fn app(state: AppState) -> Router {
    use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
    let mut r: Router<AppState> = Router::new();
    for &(m, p) in ROUTES {
        if let Some(h) = routes::handler(m, p) {
            let t = middleware::TimeoutCfg {
                timeout: state.cfg.request_timeout,
                upload: is_upload(m, p),
            };
            r = r.route(
                p,
                h.layer(axum::middleware::from_fn_with_state(
                    t,
                    middleware::timeouts,
                )),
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
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            middleware::auth,
        ))
        .layer(axum::middleware::from_fn_with_state(
            state.clone(),
            middleware::browser_guard,
        ))
        .layer(trace)
        .layer(PropagateRequestIdLayer::x_request_id())
        .layer(SetRequestIdLayer::x_request_id(MakeRequestUuid))
        .with_state(state)
}

/// Run the server on `addr` until SIGTERM or Ctrl-C, then finish in-flight requests.
///
/// # Errors
/// The address cannot be bound (the message names it), or the data directory cannot be opened.
pub async fn serve(addr: std::net::SocketAddr, cfg: Config) -> Result<(), ApiError> {
    let listener = tokio::net::TcpListener::bind(addr).await.map_err(|e| {
        let hint = match e.kind() {
            std::io::ErrorKind::AddrInUse => {
                "; another program (perhaps another ckm serve) uses it: stop it or choose another address"
            }
            std::io::ErrorKind::AddrNotAvailable => "; it is not an address of this machine",
            std::io::ErrorKind::PermissionDenied => "; ports below 1024 need privileges",
            _ => "",
        };
        ApiError::Unavailable(format!("cannot listen on {addr}: {e}{hint}"))
    })?;
    serve_on(listener, cfg, shutdown_signal()).await
}

/// The warning to print when the server listens on `addr` with no token (`token` false): None on a
/// loopback address.
pub fn exposure_warning(addr: &std::net::SocketAddr, token: bool) -> Option<String> {
    (!addr.ip().is_loopback() && !token).then(|| {
        format!(
            "listening on {addr}, which is not a loopback address, without a token: anyone who can reach \
             it can use this server; set a token file"
        )
    })
}

/// Serve on `listener` until `shutdown` completes, then finish in-flight requests: HTTP/1.1 with a
/// header-read timeout of `cfg.request_timeout` and at most `cfg.max_connections` open connections
/// (further ones wait in the listen backlog); idle live sessions are closed in the background.
///
/// # Errors
/// The data directory cannot be opened.
pub async fn serve_on(
    listener: tokio::net::TcpListener,
    mut cfg: Config,
    shutdown: impl std::future::Future<Output = ()> + Send + 'static,
) -> Result<(), ApiError> {
    use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
    use hyper_util::server::conn::auto::Builder;
    use hyper_util::service::TowerToHyperService;

    let local = listener.local_addr()?;
    cfg.bind_ip = Some(local.ip());
    if let Some(w) = exposure_warning(&local, cfg.token.is_some()) {
        tracing::warn!("{w}");
        eprintln!("warning: {w}");
    }
    let data = cfg.data_dir.clone();
    let state = AppState::open(cfg).map_err(|e| {
        ApiError::Unavailable(format!(
            "cannot open the data directory {}: {e}",
            data.display()
        ))
    })?;
    tracing::info!(%local, data = %state.cfg.data_dir.display(), workers = state.cfg.workers, "ckm serve listening");
    eprintln!("ckm serve listening on http://{local}");
    let sweeper = tokio::spawn(sweep_sessions(state.clone()));
    let router = app(state.clone());
    let conns = std::sync::Arc::new(tokio::sync::Semaphore::new(
        state.cfg.max_connections.max(1),
    ));
    let mut builder = Builder::new(TokioExecutor::new()).http1_only();
    builder
        .http1()
        .timer(TokioTimer::new())
        .header_read_timeout(state.cfg.request_timeout);
    let graceful = hyper_util::server::graceful::GracefulShutdown::new();
    let mut shutdown = std::pin::pin!(shutdown);
    loop {
        let permit = tokio::select! {
            p = conns.clone().acquire_owned() => p.map_err(ApiError::internal)?,
            _ = &mut shutdown => break,
        };
        let stream = tokio::select! {
            r = listener.accept() => r,
            _ = &mut shutdown => break,
        };
        let stream = match stream {
            Ok((s, _)) => s,
            Err(e) => {
                // Out of file descriptors or a connection reset before it was accepted: keep serving.
                tracing::warn!(error = %e, "accepting a connection failed");
                tokio::time::sleep(std::time::Duration::from_millis(50)).await;
                continue;
            }
        };
        let svc = TowerToHyperService::new(router.clone());
        let conn = builder
            .serve_connection(TokioIo::new(stream), svc)
            .into_owned();
        let fut = graceful.watch(conn);
        tokio::spawn(async move {
            if let Err(e) = fut.await {
                tracing::debug!(error = %e, "connection ended with an error");
            }
            drop(permit);
        });
    }
    tracing::info!("shutdown signal received");
    drop(listener);
    sweeper.abort();
    graceful.shutdown().await;
    tracing::info!("ckm serve stopped");
    Ok(())
}

/// Close idle live sessions every `session_idle / 4` (at least 1 s, at most 60 s).
async fn sweep_sessions(st: AppState) {
    let every = (st.cfg.session_idle / 4).clamp(
        std::time::Duration::from_secs(1),
        std::time::Duration::from_secs(60),
    );
    loop {
        tokio::time::sleep(every).await;
        let s2 = st.clone();
        match tokio::task::spawn_blocking(move || s2.expire_sessions()).await {
            Ok(Ok(_)) => {}
            Ok(Err(e)) => tracing::error!(error = %e, "closing idle sessions"),
            Err(e) => tracing::error!(error = %e, "closing idle sessions"),
        }
    }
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
}

#[cfg(test)]
mod tests {
    use super::request::parse_id;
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
