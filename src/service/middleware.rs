//! The layers every request passes before its handler: the browser checks (`Host`, `Origin`, CORS;
//! [`browser_guard`]), the bearer-token check, the request counter and the early 413 from
//! `Content-Length` ([`auth`]), and the request timeouts ([`timeouts`]).

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use axum::extract::{Request, State};
use axum::http::{header, HeaderValue, Method, StatusCode};
use axum::middleware::Next;
use axum::response::{IntoResponse, Response};

use super::error::{too_large, ApiError};
use super::state::{AppState, Config};

/// The host name of a `Host` value (or URI authority): lower case, without the port, the brackets of
/// an IPv6 literal or a trailing dot.
fn host_name(h: &str) -> String {
    let h = h.trim();
    let name = if let Some(rest) = h.strip_prefix('[') {
        rest.split(']').next().unwrap_or("")
    } else {
        match h.rsplit_once(':') {
            Some((n, port)) if port.bytes().all(|b| b.is_ascii_digit()) => n,
            _ => h,
        }
    };
    name.trim_end_matches('.').to_ascii_lowercase()
}

/// Whether the server answers to `Host: host`: `localhost`, a loopback address, the address it listens
/// on (any address when it listens on all of them), or a name of [`Config::allowed_hosts`] (`*`: any).
/// A page of another site that a DNS-rebinding attack points at this server carries that site's name
/// and is refused.
pub fn host_allowed(cfg: &Config, host: &str) -> bool {
    let name = host_name(host);
    if name == "localhost" || cfg.allowed_hosts.iter().any(|a| a == "*" || *a == name) {
        return true;
    }
    match name.parse::<std::net::IpAddr>() {
        Ok(ip) => ip.is_loopback() || cfg.bind_ip.is_some_and(|b| b.is_unspecified() || b == ip),
        Err(_) => false,
    }
}

/// Whether `origin` (`scheme://host[:port]`) is the origin of a page served by `host` itself.
fn same_origin(origin: &str, host: Option<&str>) -> bool {
    let Some(host) = host else { return false };
    origin
        .strip_prefix("http://")
        .or_else(|| origin.strip_prefix("https://"))
        .is_some_and(|o| o.eq_ignore_ascii_case(host.trim()))
}

fn forbidden(msg: String) -> Response {
    ApiError::Forbidden(msg).into_response()
}

/// The browser checks, before anything else: a `Host` the server does not answer to ([`host_allowed`])
/// → 403 (DNS rebinding); a state-changing request (any method but GET/HEAD/OPTIONS) with an `Origin`
/// that is neither this server's nor one of [`Config::cors_origins`] → 403 (cross-site request
/// forgery). Requests from an allowed origin get CORS headers, and their preflights (OPTIONS with
/// `Access-Control-Request-Method`) are answered here (204). Clients that are not browsers send no
/// `Origin` and pass.
pub(crate) async fn browser_guard(
    State(st): State<AppState>,
    req: Request,
    next: Next,
) -> Response {
    let host = req
        .headers()
        .get(header::HOST)
        .and_then(|v| v.to_str().ok())
        .map(str::to_string)
        .or_else(|| req.uri().authority().map(|a| a.to_string()));
    if let Some(h) = &host {
        if !host_allowed(&st.cfg, h) {
            let shown: String = h.chars().take(100).collect();
            return forbidden(format!(
                "this server does not answer to the host name {shown:?}; use its address or an allowed \
                 host name"
            ));
        }
    }
    let origin = req
        .headers()
        .get(header::ORIGIN)
        .and_then(|v| v.to_str().ok())
        .map(str::to_string);
    let cors_ok = origin.as_deref().is_some_and(|o| {
        st.cfg
            .cors_origins
            .iter()
            .any(|c| c.eq_ignore_ascii_case(o))
    });
    if req.method() == Method::OPTIONS
        && req
            .headers()
            .contains_key(header::ACCESS_CONTROL_REQUEST_METHOD)
    {
        if !cors_ok {
            return forbidden("cross-origin requests from this origin are not allowed".into());
        }
        let mut r = StatusCode::NO_CONTENT.into_response();
        let h = r.headers_mut();
        h.insert(
            header::ACCESS_CONTROL_ALLOW_METHODS,
            HeaderValue::from_static("GET, POST, DELETE"),
        );
        h.insert(
            header::ACCESS_CONTROL_ALLOW_HEADERS,
            HeaderValue::from_static("authorization, content-type, accept"),
        );
        h.insert(
            header::ACCESS_CONTROL_MAX_AGE,
            HeaderValue::from_static("600"),
        );
        cors_headers(&mut r, origin.as_deref());
        return r;
    }
    let safe = matches!(*req.method(), Method::GET | Method::HEAD | Method::OPTIONS);
    if let Some(o) = origin.as_deref() {
        if !safe && !cors_ok && !same_origin(o, host.as_deref()) {
            return forbidden(
                "cross-origin requests that change state are refused: this origin is not allowed"
                    .into(),
            );
        }
    }
    let mut resp = next.run(req).await;
    if cors_ok {
        cors_headers(&mut resp, origin.as_deref());
    }
    resp
}

/// `Access-Control-Allow-Origin: origin` (+ `Vary`, exposed headers) on a reply to an allowed origin.
fn cors_headers(r: &mut Response, origin: Option<&str>) {
    let Some(v) = origin.and_then(|o| HeaderValue::from_str(o).ok()) else {
        return;
    };
    let h = r.headers_mut();
    h.insert(header::ACCESS_CONTROL_ALLOW_ORIGIN, v);
    h.insert(header::VARY, HeaderValue::from_static("Origin"));
    h.insert(
        header::ACCESS_CONTROL_EXPOSE_HEADERS,
        HeaderValue::from_static("retry-after, x-request-id"),
    );
}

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
