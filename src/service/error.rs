//! The one error type of the HTTP layer and its single mapping to `application/problem+json` responses.

use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use serde_json::json;

/// Errors of the HTTP API; each variant maps to one status code in [`IntoResponse`].
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ApiError {
    /// The request is malformed (bad multipart field, unparsable number, malformed id) → 400.
    #[error("{0}")]
    BadRequest(String),
    /// Missing or wrong bearer token → 401.
    #[error("a valid bearer token is required")]
    Unauthorized,
    /// The request is refused: a `Host` the server does not answer to, or a cross-origin request from
    /// an origin that is not allowed → 403.
    #[error("{0}")]
    Forbidden(String),
    /// No such resource → 404.
    #[error("{0}")]
    NotFound(String),
    /// The method is not allowed on this path → 405.
    #[error("method not allowed")]
    MethodNotAllowed,
    /// The client sent nothing for `--request-timeout-s`, or the response was not ready in time → 408.
    #[error("{0}")]
    RequestTimeout(String),
    /// The resource is in the wrong state for the request (e.g. results of a running job) → 409.
    #[error("{0}")]
    Conflict(String),
    /// The request body exceeds `--max-upload-mb` → 413.
    #[error("{0}")]
    PayloadTooLarge(String),
    /// Wrong `Content-Type` → 415.
    #[error("{0}")]
    UnsupportedMediaType(String),
    /// Well-formed request whose content is invalid (bad TIFF, bad setup, NaN option, size mismatch) → 422.
    #[error("{0}")]
    Unprocessable(String),
    /// Too many queued jobs → 429 with `Retry-After` (seconds).
    #[error("{msg}")]
    TooManyRequests {
        /// What is full.
        msg: String,
        /// Suggested wait (s).
        retry_after_s: u64,
    },
    /// A server-side failure; the detail is logged, never sent → 500.
    #[error("internal error: {0}")]
    Internal(String),
    /// The server is shutting down or overloaded → 503.
    #[error("{0}")]
    Unavailable(String),
    /// The server's disk is full → 507.
    #[error("{0}")]
    InsufficientStorage(String),
}

impl ApiError {
    /// HTTP status of this error.
    pub fn status(&self) -> StatusCode {
        match self {
            ApiError::BadRequest(_) => StatusCode::BAD_REQUEST,
            ApiError::Unauthorized => StatusCode::UNAUTHORIZED,
            ApiError::Forbidden(_) => StatusCode::FORBIDDEN,
            ApiError::NotFound(_) => StatusCode::NOT_FOUND,
            ApiError::MethodNotAllowed => StatusCode::METHOD_NOT_ALLOWED,
            ApiError::RequestTimeout(_) => StatusCode::REQUEST_TIMEOUT,
            ApiError::Conflict(_) => StatusCode::CONFLICT,
            ApiError::PayloadTooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ApiError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ApiError::Unprocessable(_) => StatusCode::UNPROCESSABLE_ENTITY,
            ApiError::TooManyRequests { .. } => StatusCode::TOO_MANY_REQUESTS,
            ApiError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
            ApiError::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            ApiError::InsufficientStorage(_) => StatusCode::INSUFFICIENT_STORAGE,
        }
    }

    /// Short machine-readable slug of the problem type (last segment of `type`).
    pub fn slug(&self) -> &'static str {
        match self {
            ApiError::BadRequest(_) => "bad-request",
            ApiError::Unauthorized => "unauthorized",
            ApiError::Forbidden(_) => "forbidden",
            ApiError::NotFound(_) => "not-found",
            ApiError::MethodNotAllowed => "method-not-allowed",
            ApiError::RequestTimeout(_) => "request-timeout",
            ApiError::Conflict(_) => "conflict",
            ApiError::PayloadTooLarge(_) => "payload-too-large",
            ApiError::UnsupportedMediaType(_) => "unsupported-media-type",
            ApiError::Unprocessable(_) => "invalid-input",
            ApiError::TooManyRequests { .. } => "too-many-requests",
            ApiError::Internal(_) => "internal",
            ApiError::Unavailable(_) => "unavailable",
            ApiError::InsufficientStorage(_) => "insufficient-storage",
        }
    }

    /// An internal error from anything displayable (logged, not sent).
    pub fn internal(e: impl std::fmt::Display) -> Self {
        ApiError::Internal(e.to_string())
    }
}

impl From<rusqlite::Error> for ApiError {
    fn from(e: rusqlite::Error) -> Self {
        ApiError::Internal(format!("database: {e}"))
    }
}

impl From<tokio::task::JoinError> for ApiError {
    fn from(e: tokio::task::JoinError) -> Self {
        ApiError::Internal(format!("worker task: {e}"))
    }
}

impl From<std::io::Error> for ApiError {
    /// 507 for a full disk (or quota), 500 for any other I/O failure.
    fn from(e: std::io::Error) -> Self {
        if matches!(
            e.kind(),
            std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded
        ) {
            ApiError::InsufficientStorage(
                "the server's disk is full; free space on it and retry".into(),
            )
        } else {
            ApiError::Internal(format!("I/O: {e}"))
        }
    }
}

impl From<crate::io::tiff::TiffError> for ApiError {
    fn from(e: crate::io::tiff::TiffError) -> Self {
        if e.is_data_error() {
            ApiError::Unprocessable(format!("frames: {e}"))
        } else {
            ApiError::Internal(e.to_string())
        }
    }
}

impl From<crate::depthmap::output::DepthIoError> for ApiError {
    /// 422 for problems of the input (frame, options), 500 for server faults.
    fn from(e: crate::depthmap::output::DepthIoError) -> Self {
        if e.is_input_error() {
            ApiError::Unprocessable(e.to_string())
        } else {
            ApiError::internal(e)
        }
    }
}

impl From<crate::localize::LocalizeError> for ApiError {
    fn from(e: crate::localize::LocalizeError) -> Self {
        use crate::localize::LocalizeError as L;
        match e {
            L::Input(_) | L::Read(_) => ApiError::Unprocessable(e.to_string()),
            L::Cancelled => ApiError::Conflict("cancelled".into()),
            _ => ApiError::Internal(e.to_string()),
        }
    }
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let status = self.status();
        let detail = if status.is_server_error() {
            // Internals are logged (inside the request's span, which carries the request id), never sent.
            tracing::error!(error = %self, "request failed");
            match &self {
                ApiError::Unavailable(m) | ApiError::InsufficientStorage(m) => m.clone(),
                _ => "the server failed to process the request; see its log".to_string(),
            }
        } else {
            self.to_string()
        };
        let body = json!({
            "type": format!("/problems/{}", self.slug()),
            "title": status.canonical_reason().unwrap_or("error"),
            "status": status.as_u16(),
            "detail": detail,
        });
        let mut resp = (status, body.to_string()).into_response();
        let h = resp.headers_mut();
        h.insert(
            header::CONTENT_TYPE,
            HeaderValue::from_static("application/problem+json"),
        );
        if let ApiError::TooManyRequests { retry_after_s, .. } = &self {
            if let Ok(v) = HeaderValue::from_str(&retry_after_s.to_string()) {
                h.insert(header::RETRY_AFTER, v);
            }
        }
        if let ApiError::Unauthorized = &self {
            h.insert(header::WWW_AUTHENTICATE, HeaderValue::from_static("Bearer"));
        }
        resp
    }
}

/// Result of a handler.
pub type ApiResult<T> = Result<T, ApiError>;

/// 413 for a body over the server's limit of `limit` bytes.
pub(crate) fn too_large(limit: usize) -> ApiError {
    ApiError::PayloadTooLarge(format!(
        "the request body exceeds the server's limit of {} MiB",
        limit / (1024 * 1024)
    ))
}

/// 500 for a poisoned lock (a worker panicked while holding it).
pub(crate) fn poison<T>(_: T) -> ApiError {
    ApiError::Internal("lock poisoned".into())
}
