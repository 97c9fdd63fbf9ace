//! Drift correction and blink merging of a finished job's table: `POST /v1/jobs/{id}/drift` answers the
//! job's rows with x, y, z corrected (`measured − drift(frame)`, same rows in the same order), and
//! `POST /v1/jobs/{id}/merge` answers one row per blinking event (with `n_frames` and `n_locs` columns),
//! both as a new table in `?format=` (csv | json | ndjson, CSV by default; the JSON table's `metadata`
//! carries the run's report — for drift also the trajectory). The job's own result is not changed.
//!
//! Options come as an optional JSON body with the names of `ckm drift` / `ckm merge` (no body or `{}` =
//! their defaults). The work runs on a worker behind the worker semaphore. Errors: 404 unknown job,
//! 409 job not done, 400 malformed body or query, 415 a body that is not JSON, 422 invalid values or data
//! that cannot support the operation (too few localisations, too sparse for a drift estimate).

use axum::body::Bytes;
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Path as UrlPath, Query, State};
use axum::http::HeaderMap;
use axum::response::Response;
use serde::de::DeserializeOwned;
use serde::Deserialize;
use serde_json::{json, Value};

use super::results::{done_result, read_meta};
use crate::analysis::drift::{apply, estimate, DriftMethod, DriftParams, FiducialParams};
use crate::analysis::merge::{merge, MergeParams};
use crate::io::table::{LocTable, TableFormat};
use crate::service::error::{ApiError, ApiResult};
use crate::service::reply::typed;
use crate::service::request::{body_bytes, content_type, query, table_format};
use crate::service::state::AppState;

/// Query of both routes: the answer's table format.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct FormatQuery {
    format: Option<String>,
}

/// Body of `POST /v1/jobs/{id}/drift` (every field optional; defaults as `ckm drift`).
#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct DriftRequest {
    method: Option<String>,
    segment_frames: Option<usize>,
    max_shift_nm: Option<f64>,
    max_precision_xy_nm: Option<f64>,
    max_precision_z_nm: Option<f64>,
    fiducial_min_presence: Option<f64>,
    fiducial_max_distance_nm: Option<f64>,
}

/// A value that must be finite and > 0 (422 otherwise).
fn positive(name: &str, v: Option<f64>, default: f64) -> ApiResult<f64> {
    let v = v.unwrap_or(default);
    if v.is_finite() && v > 0.0 {
        Ok(v)
    } else {
        Err(ApiError::Unprocessable(format!(
            "{name}: must be a finite number > 0, got {v}"
        )))
    }
}

impl DriftRequest {
    /// The estimator's parameters; 422 for an unknown method or out-of-range values.
    fn into_params(self) -> ApiResult<DriftParams> {
        let d = DriftParams::default();
        let method = match self.method.as_deref().unwrap_or("auto") {
            "auto" => DriftMethod::Auto,
            "rcc" => DriftMethod::Rcc,
            "fiducial" => DriftMethod::Fiducial,
            other => {
                return Err(ApiError::Unprocessable(format!(
                    "method: expected auto, rcc or fiducial, got {other:?}"
                )))
            }
        };
        if self.segment_frames == Some(0) {
            return Err(ApiError::Unprocessable(
                "segment_frames: must be ≥ 1".into(),
            ));
        }
        let presence = self
            .fiducial_min_presence
            .unwrap_or(d.fiducial.min_presence);
        if !(presence > 0.0 && presence <= 1.0) {
            return Err(ApiError::Unprocessable(format!(
                "fiducial_min_presence: must be in (0, 1], got {presence}"
            )));
        }
        Ok(DriftParams {
            method,
            max_shift_nm: positive("max_shift_nm", self.max_shift_nm, d.max_shift_nm)?,
            segment_frames: self.segment_frames,
            max_precision_nm: [
                positive(
                    "max_precision_xy_nm",
                    self.max_precision_xy_nm,
                    d.max_precision_nm[0],
                )?,
                positive(
                    "max_precision_z_nm",
                    self.max_precision_z_nm,
                    d.max_precision_nm[1],
                )?,
            ],
            fiducial: FiducialParams {
                min_presence: presence,
                max_distance_nm: positive(
                    "fiducial_max_distance_nm",
                    self.fiducial_max_distance_nm,
                    d.fiducial.max_distance_nm,
                )?,
                ..d.fiducial
            },
        })
    }
}

/// Body of `POST /v1/jobs/{id}/merge` (defaults as `ckm merge`: the distance from the uncertainty
/// columns, one dark frame).
#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct MergeRequest {
    max_distance_nm: Option<f64>,
    max_gap_frames: Option<u32>,
}

/// The optional JSON body: defaults when empty, 415 if not JSON, 400 if malformed.
fn options<T: DeserializeOwned + Default>(
    st: &AppState,
    headers: &HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<T> {
    let body = body_bytes(body, st.cfg.max_upload_bytes)?;
    if body.iter().all(u8::is_ascii_whitespace) {
        return Ok(T::default());
    }
    if content_type(headers) != "application/json" {
        return Err(ApiError::UnsupportedMediaType(
            "expected Content-Type: application/json (or no body)".into(),
        ));
    }
    serde_json::from_slice(&body).map_err(|e| ApiError::BadRequest(format!("request body: {e}")))
}

/// `metadata` with `key` set to `value` (an object is made if it is not one).
fn with_key(metadata: Value, key: &str, value: Value) -> Value {
    let mut m = match metadata {
        Value::Object(o) => o,
        _ => serde_json::Map::new(),
    };
    m.insert(key.to_owned(), value);
    Value::Object(m)
}

/// `table` (with `extra` columns) in `format`.
fn encode(table: &LocTable, format: TableFormat, extra: &[(&str, Vec<f64>)]) -> ApiResult<Vec<u8>> {
    let mut out = Vec::new();
    crate::io::table::write_with_extra(table, &mut out, format, extra)
        .map_err(ApiError::internal)?;
    Ok(out)
}

/// `POST /v1/jobs/{id}/drift?format=`: the job's table drift-corrected.
pub(crate) async fn post_drift(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
    q: Result<Query<FormatQuery>, QueryRejection>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<Response> {
    let format = table_format(query(q)?.format.as_deref())?;
    let params = options::<DriftRequest>(&st, &headers, body)?.into_params()?;
    let (id, path) = done_result(&st, &id)?;
    let meta = read_meta(&st, &id);
    let bytes = st
        .on_worker(move || {
            let t = crate::io::table::read_path(&path).map_err(ApiError::internal)?;
            let mut rows = t.rows;
            let est = estimate(&rows, &params)
                .map_err(|e| ApiError::Unprocessable(format!("drift of job {id}: {e}")))?;
            apply(&mut rows, &est.drift).map_err(|e| ApiError::Unprocessable(e.to_string()))?;
            let mut report = est.report();
            if let Value::Object(o) = &mut report {
                o.insert(
                    "trajectory_nm".into(),
                    json!({"dx": est.drift.dx_nm, "dy": est.drift.dy_nm, "dz": est.drift.dz_nm}),
                );
            }
            let table = LocTable {
                rows,
                metadata: with_key(meta, "drift", report),
            };
            encode(&table, format, &[])
        })
        .await?;
    Ok(typed(format.mime_type(), bytes))
}

/// `POST /v1/jobs/{id}/merge?format=`: the job's table merged into blinking events.
pub(crate) async fn post_merge(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
    q: Result<Query<FormatQuery>, QueryRejection>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
) -> ApiResult<Response> {
    let format = table_format(query(q)?.format.as_deref())?;
    let req: MergeRequest = options(&st, &headers, body)?;
    let max_distance_nm = match req.max_distance_nm {
        None => None,
        Some(d) => Some(positive("max_distance_nm", Some(d), 1.0)?),
    };
    let p = MergeParams {
        max_distance_nm,
        max_gap_frames: req.max_gap_frames.unwrap_or(1),
        to_last: false,
    };
    let (id, path) = done_result(&st, &id)?;
    let meta = read_meta(&st, &id);
    let bytes = st
        .on_worker(move || {
            let t = crate::io::table::read_path(&path).map_err(ApiError::internal)?;
            if t.rows.is_empty() {
                return Err(ApiError::Unprocessable(format!(
                    "job {id} has no localisations to merge"
                )));
            }
            let m = merge(&t.rows, &p)
                .map_err(|e| ApiError::Unprocessable(format!("merging job {id}: {e}")))?;
            let report = json!({
                "input_rows": t.rows.len(),
                "events": m.rows.len(),
                "max_distance_nm": p.max_distance_nm.map_or(json!("auto"), |d| json!(d)),
                "max_gap_frames": p.max_gap_frames,
            });
            let extra = [
                (
                    "n_frames",
                    m.n_frames.iter().map(|&v| f64::from(v)).collect(),
                ),
                ("n_locs", m.n_locs.iter().map(|&v| f64::from(v)).collect()),
            ];
            let table = LocTable {
                rows: m.rows,
                metadata: with_key(meta, "merge", report),
            };
            encode(&table, format, &extra)
        })
        .await?;
    Ok(typed(format.mime_type(), bytes))
}
