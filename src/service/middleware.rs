//! The layers every request passes before its handler: the bearer-token check, the request counter and the
//! early 413 from `Content-Length` ([`auth`]), and the request timeouts ([`timeouts`]).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{Request, State};
use axum::http::header;
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::error::{too_large, ApiError};
use super::state::AppState;

/// Count the request, check the bearer token (every route except `/healthz`; 401) and refuse a declared
/// body over the upload limit (413) before the handler runs.
pub(crate) async fn auth(State(st): State<AppState>, req: Request, next: Next) -> Response {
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

/// The timeouts of one route: the request timeout, and whether the route uploads ([`is_upload`]).
#[derive(Clone, Copy)]
pub(crate) struct TimeoutCfg {
    pub(crate) timeout: Duration,
    pub(crate) upload: bool,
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
pub(crate) async fn timeouts(State(t): State<TimeoutCfg>, req: Request, next: Next) -> Response {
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
