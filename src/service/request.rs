//! Reading requests at the edge: the one multipart loop of every upload route ([`Form`]), text fields
//! and query values parsed into typed values with the field's name in the error, uploads streamed to disk,
//! and the localisation options that jobs and sessions share ([`SessionOptions`] → [`LocalizeParams`]).

use std::path::{Path, PathBuf};

use axum::body::{Body, Bytes};
use axum::extract::multipart::{Field, MultipartError, MultipartRejection};
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Multipart, Query};
use axum::http::{header, HeaderMap, StatusCode};
use futures_util::StreamExt;
use serde::Deserialize;
use tokio::io::AsyncWriteExt;

use super::error::{too_large, ApiError, ApiResult};
use crate::io::table::TableFormat;
use crate::io::tiff::{FrameReader, ReadLimits};
use crate::localize::{LateralMode, LocalizeMethod, LocalizeParams};

// ---------------------------------------------------------------------------------------------------------
// Multipart forms

/// Why a form field was refused.
pub(crate) enum FieldError {
    /// Answer with this error once the rest of the body has been read (so that clients that send the whole
    /// body before reading the reply see it instead of a reset connection).
    Reject(ApiError),
    /// Answer with this error at once, without reading further.
    Abort(ApiError),
}

impl From<ApiError> for FieldError {
    fn from(e: ApiError) -> Self {
        FieldError::Reject(e)
    }
}

/// One field of a multipart body, with the server's body limit (bytes) for reading it.
pub(crate) struct FormField<'a> {
    field: Field<'a>,
    limit: usize,
    /// The field's name (empty if it has none).
    pub(crate) name: String,
}

impl FormField<'_> {
    /// The file name the client gave, if any.
    pub(crate) fn file_name(&self) -> Option<&str> {
        self.field.file_name()
    }

    /// The whole field as text (at most 1 MiB; 400 beyond).
    pub(crate) async fn text(self) -> ApiResult<String> {
        let t = self.field.text().await.map_err(|e| mp_err(e, self.limit))?;
        if t.len() > 1024 * 1024 {
            return Err(ApiError::BadRequest(format!(
                "field {} is too long",
                self.name
            )));
        }
        Ok(t)
    }

    /// The field as a finite number ([`number`]).
    pub(crate) async fn number(self) -> ApiResult<f64> {
        let name = self.name.clone();
        number(&name, &self.text().await?)
    }

    /// The field as a boolean ([`boolean`]).
    pub(crate) async fn boolean(self) -> ApiResult<bool> {
        let name = self.name.clone();
        boolean(&name, &self.text().await?)
    }

    /// The field as a non-negative integer ([`integer`]).
    pub(crate) async fn integer(self) -> ApiResult<usize> {
        let name = self.name.clone();
        integer(&name, &self.text().await?)
    }

    /// Stream the field to a new file at `path` chunk by chunk (never whole in memory); returns the bytes
    /// written.
    pub(crate) async fn save(mut self, path: &Path) -> ApiResult<u64> {
        let mut file = tokio::fs::File::create(path).await?;
        let mut n = 0u64;
        while let Some(chunk) = self
            .field
            .chunk()
            .await
            .map_err(|e| mp_err(e, self.limit))?
        {
            n += chunk.len() as u64;
            file.write_all(&chunk).await?;
        }
        file.flush().await?;
        file.sync_all().await?;
        Ok(n)
    }
}

/// A multipart body read field by field, the one loop of every upload route:
///
/// ```ignore
/// let mut form = Form::new(mp, limit)?;
/// while let Some(f) = form.next().await? {
///     let r = async { /* match f.name.as_str() … */ Ok(()) }.await;
///     form.record(r)?;
/// }
/// form.finish()?;
/// ```
///
/// After the first rejected field ([`FieldError::Reject`]) the remaining fields are read and discarded and
/// [`Form::finish`] returns that error; an [`FieldError::Abort`] is returned by [`Form::record`] at once.
pub(crate) struct Form {
    mp: Multipart,
    limit: usize,
    problem: Option<ApiError>,
}

impl Form {
    /// The form of a request body with the server's body limit `limit` (bytes); 415 when the body is not
    /// multipart.
    pub(crate) fn new(mp: Result<Multipart, MultipartRejection>, limit: usize) -> ApiResult<Self> {
        let mp = mp.map_err(|e| {
            ApiError::UnsupportedMediaType(format!(
                "expected a multipart/form-data body: {}",
                e.body_text()
            ))
        })?;
        Ok(Self {
            mp,
            limit,
            problem: None,
        })
    }

    /// The next field to handle, `None` at the end of the body (or, after a rejected field, once the rest
    /// of the body has been read).
    ///
    /// # Errors
    /// 400 for a malformed body, 413 over the limit.
    pub(crate) async fn next(&mut self) -> ApiResult<Option<FormField<'_>>> {
        let limit = self.limit;
        if self.problem.is_some() {
            while let Some(mut f) = self.mp.next_field().await.map_err(|e| mp_err(e, limit))? {
                while f.chunk().await.map_err(|e| mp_err(e, limit))?.is_some() {}
            }
            return Ok(None);
        }
        let field = self.mp.next_field().await.map_err(|e| mp_err(e, limit))?;
        Ok(field.map(|field| FormField {
            name: field.name().unwrap_or("").to_string(),
            field,
            limit,
        }))
    }

    /// Record how handling a field went: a rejection is kept for [`Form::finish`], an abort is returned.
    pub(crate) fn record(&mut self, r: Result<(), FieldError>) -> ApiResult<()> {
        match r {
            Ok(()) => Ok(()),
            Err(FieldError::Reject(e)) => {
                self.problem = Some(e);
                Ok(())
            }
            Err(FieldError::Abort(e)) => Err(e),
        }
    }

    /// The first rejection, if any, once the whole body has been read.
    pub(crate) fn finish(self) -> ApiResult<()> {
        self.problem.map_or(Ok(()), Err)
    }
}

fn mp_err(e: MultipartError, limit: usize) -> ApiError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        too_large(limit)
    } else {
        ApiError::BadRequest(format!("malformed multipart body: {}", e.body_text()))
    }
}

// ---------------------------------------------------------------------------------------------------------
// Uploads and raw bodies

/// Removes a temporary file or directory when dropped, unless disarmed (`.0 = None`).
pub(crate) struct Cleanup(pub(crate) Option<PathBuf>);

impl Drop for Cleanup {
    fn drop(&mut self) {
        if let Some(p) = self.0.take() {
            let _ = if p.is_dir() {
                std::fs::remove_dir_all(&p)
            } else {
                std::fs::remove_file(&p)
            };
        }
    }
}

/// Stream a request body to `path` chunk by chunk, at most `limit` bytes (413 beyond); returns the size.
pub(crate) async fn save_body(body: Body, path: &Path, limit: usize) -> ApiResult<u64> {
    let mut s = body.into_data_stream();
    let mut file = tokio::fs::File::create(path).await?;
    let mut n = 0u64;
    while let Some(chunk) = s.next().await {
        let chunk =
            chunk.map_err(|e| ApiError::BadRequest(format!("reading the request body: {e}")))?;
        n += chunk.len() as u64;
        if n > limit as u64 {
            return Err(too_large(limit));
        }
        file.write_all(&chunk).await?;
    }
    file.flush().await?;
    Ok(n)
}

/// A whole request body read chunk by chunk, at most `limit` bytes (413 as soon as it is exceeded).
pub(crate) async fn read_body(body: Body, limit: usize) -> ApiResult<Bytes> {
    let mut s = body.into_data_stream();
    let mut buf: Vec<u8> = Vec::new();
    while let Some(chunk) = s.next().await {
        let chunk =
            chunk.map_err(|e| ApiError::BadRequest(format!("reading the request body: {e}")))?;
        if buf.len() + chunk.len() > limit {
            return Err(too_large(limit));
        }
        buf.extend_from_slice(&chunk);
    }
    Ok(Bytes::from(buf))
}

/// Read and discard a request body (at most `limit` bytes; stops at the first error), so that an early
/// reply reaches a client that sends its whole body first.
pub(crate) async fn drain_body(body: Body, limit: usize) {
    let mut s = body.into_data_stream();
    let mut n = 0usize;
    while let Some(Ok(chunk)) = s.next().await {
        n += chunk.len();
        if n > limit {
            break;
        }
    }
}

/// A whole (small) request body, or 413 / 400.
pub(crate) fn body_bytes(b: Result<Bytes, BytesRejection>, limit: usize) -> ApiResult<Bytes> {
    b.map_err(|e| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            too_large(limit)
        } else {
            ApiError::BadRequest(format!("reading the body: {}", e.body_text()))
        }
    })
}

/// Validate an uploaded TIFF on a worker thread: (width, height, frames).
pub(crate) async fn probe_tiff(
    path: PathBuf,
    limits: ReadLimits,
) -> ApiResult<(usize, usize, usize)> {
    tokio::task::spawn_blocking(move || -> ApiResult<(usize, usize, usize)> {
        let r = FrameReader::open_with_limits(&path, limits)?;
        let file = std::fs::File::open(&path)?;
        let n = crate::io::tiff::count_frames_in(
            &mut std::io::BufReader::with_capacity(512, file),
            &limits,
        )?;
        Ok((r.width(), r.height(), n))
    })
    .await?
}

// ---------------------------------------------------------------------------------------------------------
// Values

/// Parse a path id: only canonical UUIDs (36 characters, lower-case hex and hyphens, as the server
/// writes them) are accepted (400 otherwise; braced, URN, upper-case and unhyphenated forms included).
pub(crate) fn parse_id(s: &str) -> ApiResult<uuid::Uuid> {
    let bad = || ApiError::BadRequest("malformed id: ids are canonical lower-case UUIDs".into());
    let u = uuid::Uuid::try_parse(s).map_err(|_| bad())?;
    if u.hyphenated().to_string() != s {
        return Err(bad());
    }
    Ok(u)
}

/// The query string as `T` (400 for unknown keys or bad values).
pub(crate) fn query<T: serde::de::DeserializeOwned>(
    q: Result<Query<T>, QueryRejection>,
) -> ApiResult<T> {
    q.map(|Query(t)| t)
        .map_err(|e| ApiError::BadRequest(format!("query: {}", e.body_text())))
}

/// The media type of `Content-Type`, lower case, without parameters ("" if absent).
pub(crate) fn content_type(h: &HeaderMap) -> String {
    h.get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .map(|v| {
            v.split(';')
                .next()
                .unwrap_or("")
                .trim()
                .to_ascii_lowercase()
        })
        .unwrap_or_default()
}

/// A finite number (400 if unparsable, 422 if NaN or infinite).
pub(crate) fn number(name: &str, text: &str) -> ApiResult<f64> {
    let v: f64 = text
        .trim()
        .parse()
        .map_err(|_| ApiError::BadRequest(format!("{name}: not a number: {:?}", text.trim())))?;
    if !v.is_finite() {
        return Err(ApiError::Unprocessable(format!(
            "{name} must be finite, got {v}"
        )));
    }
    Ok(v)
}

/// `true`/`1`/`yes` or `false`/`0`/`no`/empty (400 otherwise).
pub(crate) fn boolean(name: &str, text: &str) -> ApiResult<bool> {
    match text.trim() {
        "true" | "1" | "yes" => Ok(true),
        "false" | "0" | "no" | "" => Ok(false),
        t => Err(ApiError::BadRequest(format!(
            "{name}: expected true or false, got {t:?}"
        ))),
    }
}

/// A non-negative integer (400 otherwise).
pub(crate) fn integer(name: &str, text: &str) -> ApiResult<usize> {
    text.trim().parse::<usize>().map_err(|_| {
        ApiError::BadRequest(format!(
            "{name}: expected a non-negative integer, got {:?}",
            text.trim()
        ))
    })
}

/// An optional count or size from the query (400 if not an integer).
pub(crate) fn dim(name: &str, v: Option<&str>) -> ApiResult<Option<usize>> {
    match v {
        None => Ok(None),
        Some(t) => t.trim().parse::<usize>().map(Some).map_err(|_| {
            ApiError::BadRequest(format!("{name}: expected a positive integer, got {t:?}"))
        }),
    }
}

/// A table format from the query (`csv`, `json`, `ndjson`; CSV when absent; 400 otherwise).
pub(crate) fn table_format(s: Option<&str>) -> ApiResult<TableFormat> {
    match s {
        None => Ok(TableFormat::Csv),
        Some(f) => f.parse().map_err(|_| {
            ApiError::BadRequest(format!("format: expected csv, json or ndjson, got {f:?}"))
        }),
    }
}

/// Parse `A:B` (1-based inclusive, either side may be empty) into a 0-based half-open range.
pub(crate) fn frame_range(name: &str, s: &str) -> ApiResult<(usize, usize)> {
    let bad = || {
        ApiError::BadRequest(format!(
            "{name}: expected A:B with 1-based frames, got {s:?}"
        ))
    };
    let (a, b) = s.split_once(':').ok_or_else(bad)?;
    let a: usize = if a.trim().is_empty() {
        1
    } else {
        a.trim().parse().map_err(|_| bad())?
    };
    let b: usize = if b.trim().is_empty() {
        usize::MAX
    } else {
        b.trim().parse().map_err(|_| bad())?
    };
    if a == 0 || b < a {
        return Err(bad());
    }
    Ok((a - 1, b))
}

// ---------------------------------------------------------------------------------------------------------
// Localisation options of jobs and sessions

/// The localisation options a job (multipart fields) or a session (JSON `options`) may set; the method's
/// defaults fill in the rest.
#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
pub(crate) struct SessionOptions {
    pub(crate) z_relative_to_focus: Option<bool>,
    pub(crate) threshold_sigma: Option<f64>,
    pub(crate) joint_detection: Option<bool>,
    pub(crate) residual_detection: Option<bool>,
    pub(crate) pair_max_px: Option<f64>,
    pub(crate) lateral: Option<LateralMode>,
    pub(crate) method: Option<LocalizeMethod>,
}

impl TryFrom<SessionOptions> for LocalizeParams {
    type Error = ApiError;
    fn try_from(o: SessionOptions) -> ApiResult<Self> {
        let d = LocalizeParams::for_method(o.method.unwrap_or_default());
        let p = LocalizeParams {
            z_relative_to_focus: o.z_relative_to_focus.unwrap_or(d.z_relative_to_focus),
            threshold_sigma: o.threshold_sigma.unwrap_or(d.threshold_sigma),
            joint_detection: o.joint_detection.unwrap_or(d.joint_detection),
            residual_detection: o.residual_detection.unwrap_or(d.residual_detection),
            pair_max_perp_px: o.pair_max_px.unwrap_or(d.pair_max_perp_px),
            lateral: o.lateral.unwrap_or(d.lateral),
            method: o.method.unwrap_or(d.method),
            ..d
        };
        p.validate()
            .map_err(|e| ApiError::Unprocessable(api_names(&e.to_string())))?;
        Ok(p)
    }
}

/// A library message with command-line option names (`--pair-max-px`) written as the API's field
/// names (`pair_max_px`).
fn api_names(msg: &str) -> String {
    let mut out = String::with_capacity(msg.len());
    let mut rest = msg;
    while let Some(i) = rest.find("--") {
        out.push_str(&rest[..i]);
        let after = &rest[i + 2..];
        let end = after
            .find(|c: char| !(c.is_ascii_alphanumeric() || c == '-'))
            .unwrap_or(after.len());
        if end == 0 {
            out.push_str("--");
        } else {
            out.push_str(&after[..end].replace('-', "_"));
        }
        rest = &after[end..];
    }
    out.push_str(rest);
    out
}

/// `weighted`, `average` or `reference` (400 otherwise).
pub(crate) fn lateral(text: &str) -> ApiResult<LateralMode> {
    match text.trim() {
        "weighted" => Ok(LateralMode::Weighted),
        "average" => Ok(LateralMode::Average),
        "reference" => Ok(LateralMode::Reference),
        t => Err(ApiError::BadRequest(format!(
            "lateral: expected weighted, average or reference, got {t:?}"
        ))),
    }
}

/// `gaussian` or `spline-mle` (400 otherwise).
pub(crate) fn method(text: &str) -> ApiResult<LocalizeMethod> {
    match text.trim() {
        "gaussian" => Ok(LocalizeMethod::Gaussian),
        "spline-mle" => Ok(LocalizeMethod::SplineMle),
        t => Err(ApiError::BadRequest(format!(
            "method: expected gaussian or spline-mle, got {t:?}"
        ))),
    }
}
