//! A finished job's results: `GET /v1/jobs/{id}/localizations` streams its table as CSV, JSON or NDJSON,
//! optionally only some frames; `GET /v1/jobs/{id}/render.png` renders it coloured by z.

use axum::extract::rejection::QueryRejection;
use axum::extract::{Path as UrlPath, Query, State};
use axum::response::Response;
use serde::Deserialize;
use serde_json::json;
use uuid::Uuid;

use super::jobs::job_row;
use crate::analysis::render::{render_png_bytes, RenderError, RenderOptions};
use crate::service::db::state;
use crate::service::error::{ApiError, ApiResult};
use crate::service::reply::typed;
use crate::service::request::{frame_range, number, query, table_format};
use crate::service::state::AppState;
use crate::service::tables::{stream_body, write_table};

/// Query of a table download: `format` (csv | json | ndjson) and `frames` (1-based `A:B`).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct TableQuery {
    format: Option<String>,
    frames: Option<String>,
}

/// A done job's id and result table (409 until it is done).
pub(crate) fn done_result(st: &AppState, id: &str) -> ApiResult<(Uuid, std::path::PathBuf)> {
    let (id, row) = job_row(st, id)?;
    if row.state != state::DONE {
        return Err(ApiError::Conflict(format!(
            "job {id} is {}; results exist only when it is done",
            row.state
        )));
    }
    let p = st.path("results", &id, ".csv");
    if !st.inside_data(&p) || !p.exists() {
        return Err(ApiError::Internal(format!(
            "result file of job {id} is missing"
        )));
    }
    Ok((id, p))
}

/// The job's metadata sidecar (`{}` if unreadable).
pub(crate) fn read_meta(st: &AppState, id: &Uuid) -> serde_json::Value {
    std::fs::read_to_string(st.path("results", id, ".json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_else(|| json!({}))
}

/// `GET /v1/jobs/{id}/localizations?format=&frames=A:B`: the table, streamed.
pub(crate) async fn job_localizations(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
    q: Result<Query<TableQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let q = query(q)?;
    let format = table_format(q.format.as_deref())?;
    let frames = match &q.frames {
        Some(s) => {
            let (a, b) = frame_range("frames", s)?;
            Some((
                a.min(u32::MAX as usize) as u32,
                b.min(u32::MAX as usize) as u32,
            ))
        }
        None => None,
    };
    let (id, path) = done_result(&st, &id)?;
    let meta = read_meta(&st, &id);
    let body = stream_body(move |w| write_table(&path, &meta, format, frames, w));
    Ok(typed(format.mime_type(), body))
}

/// Query of a rendering: pixel size and z range of the colour scale (nm).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RenderQuery {
    pixel_nm: Option<String>,
    z_min_nm: Option<String>,
    z_max_nm: Option<String>,
}

/// `GET /v1/jobs/{id}/render.png?pixel_nm=&z_min_nm=&z_max_nm=`: the table rendered on a worker.
pub(crate) async fn job_render(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
    q: Result<Query<RenderQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let q = query(q)?;
    let mut opts = RenderOptions::default();
    if let Some(p) = &q.pixel_nm {
        opts.pixel_nm = number("pixel_nm", p)?;
    }
    match (&q.z_min_nm, &q.z_max_nm) {
        (Some(a), Some(b)) => {
            opts.z_range_nm = Some([number("z_min_nm", a)?, number("z_max_nm", b)?])
        }
        (None, None) => {}
        _ => {
            return Err(ApiError::BadRequest(
                "give both z_min_nm and z_max_nm, or neither".into(),
            ))
        }
    }
    let (_, path) = done_result(&st, &id)?;
    let png = st
        .on_worker(move || {
            let t = crate::io::table::read_path(&path).map_err(ApiError::internal)?;
            render_png_bytes(&t.rows, &opts).map_err(|e| match e {
                RenderError::Encode(_) => ApiError::internal(e),
                e => ApiError::Unprocessable(e.to_string()),
            })
        })
        .await?;
    Ok(typed("image/png", png))
}
