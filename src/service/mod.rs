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
//! Loopback address by default. With `--token-file`, every route except `/healthz` requires
//! `Authorization: Bearer <token>` (compared in constant time); missing or wrong → 401.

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
pub use frames::decode_frame_batch;
pub use middleware::is_upload;
pub use routes::ROUTES;
pub use state::{AppState, Config, Inner, JobCtl, Metrics};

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
