//! Liveness and Prometheus metrics.

use std::sync::atomic::Ordering;

use axum::extract::State;
use axum::http::StatusCode;
use axum::response::Response;
use serde_json::json;

use crate::service::error::ApiResult;
use crate::service::reply::{json_response, typed};
use crate::service::state::AppState;

/// `GET /healthz`: `{"status": "ok"}` (no token needed, answered while every worker is busy).
pub(crate) async fn healthz() -> Response {
    json_response(StatusCode::OK, json!({"status": "ok"}))
}

/// `GET /metrics`: Prometheus text (items by state, frames and localisations, queue, workers, requests).
pub(crate) async fn metrics(State(st): State<AppState>) -> ApiResult<Response> {
    let counts = st.db.counts()?;
    let mut s = String::new();
    s += "# HELP ckm_items Calibrations, jobs and sessions by state.\n# TYPE ckm_items gauge\n";
    for (kind, stt, n) in &counts {
        s += &format!("ckm_items{{kind=\"{kind}\",state=\"{stt}\"}} {n}\n");
    }
    let m = &st.metrics;
    s += "# HELP ckm_frames_processed_total Frames localised by jobs and sessions.\n# TYPE ckm_frames_processed_total counter\n";
    s += &format!(
        "ckm_frames_processed_total {}\n",
        m.frames.load(Ordering::Relaxed)
    );
    s += "# HELP ckm_localizations_total Localisations produced.\n# TYPE ckm_localizations_total counter\n";
    s += &format!(
        "ckm_localizations_total {}\n",
        m.localizations.load(Ordering::Relaxed)
    );
    s += "# HELP ckm_queue_depth Jobs and calibrations waiting for a worker.\n# TYPE ckm_queue_depth gauge\n";
    s += &format!("ckm_queue_depth {}\n", st.db.queued()?);
    s += "# HELP ckm_busy_workers Workers running a job or calibration.\n# TYPE ckm_busy_workers gauge\n";
    s += &format!(
        "ckm_busy_workers {}\n",
        m.busy_workers.load(Ordering::Relaxed)
    );
    s += "# HELP ckm_workers Worker permits.\n# TYPE ckm_workers gauge\n";
    s += &format!("ckm_workers {}\n", st.cfg.workers);
    s += "# HELP ckm_http_requests_total HTTP requests received.\n# TYPE ckm_http_requests_total counter\n";
    s += &format!(
        "ckm_http_requests_total {}\n",
        m.requests.load(Ordering::Relaxed)
    );
    Ok(typed("text/plain; version=0.0.4", s))
}
