//! Request handlers. Each validates its input at the edge (ids → UUIDs, numbers → finite values, options →
//! [`LocalizeParams`]) and hands CPU-heavy work to a worker.

use std::io::Cursor;
use std::path::{Path, PathBuf};
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};

use axum::body::{Body, Bytes};
use axum::extract::multipart::{Field, MultipartError, MultipartRejection};
use axum::extract::{Multipart, Path as UrlPath, Query, State};
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::routing::{delete, get, post, MethodRouter};
use ndarray::Array2;
use rayon::prelude::*;
use serde::Deserialize;
use serde_json::json;
use tokio::io::AsyncWriteExt;
use uuid::Uuid;

use super::db::state;
use super::jobs::{self, Session};
use super::{json_response, parse_id, poison, too_large, ApiError, ApiResult, AppState, JobCtl};
use crate::calibrate::ZAxis;
use crate::instrument::setup::Setup;
use crate::io::table::{TableFormat, TableWriter};
use crate::io::tiff::FrameReader;
use crate::localize::{LateralMode, LocalizeParams, Localizer};

/// The method router of one (method, path) of [`super::ROUTES`].
pub(crate) fn handler(method: &str, path: &str) -> Option<MethodRouter<AppState>> {
    Some(match (method, path) {
        ("GET", "/healthz") => get(healthz),
        ("GET", "/metrics") => get(metrics),
        ("GET", "/v1/calibrations") => get(list_calibrations),
        ("POST", "/v1/calibrations") => post(post_calibration),
        ("GET", "/v1/calibrations/{id}") => get(get_calibration),
        ("POST", "/v1/calibrations:import") => post(super::import::import_calibration),
        ("DELETE", "/v1/calibrations/{id}") => delete(delete_calibration),
        ("GET", "/v1/calibrations/{id}/plots/{file}") => get(super::plots::calibration_plot),
        ("GET", "/v1/jobs") => get(list_jobs),
        ("POST", "/v1/jobs") => post(post_job),
        ("GET", "/v1/jobs/{id}") => get(get_job),
        ("DELETE", "/v1/jobs/{id}") => delete(delete_job),
        ("GET", "/v1/jobs/{id}/localizations") => get(job_localizations),
        ("GET", "/v1/jobs/{id}/render.png") => get(job_render),
        ("POST", "/v1/sessions") => post(post_session),
        ("GET", "/v1/sessions/{id}") => get(get_session),
        ("DELETE", "/v1/sessions/{id}") => delete(delete_session),
        ("POST", "/v1/sessions/{id}/frames") => post(post_frames),
        ("GET", "/v1/sessions/{id}/localizations") => get(session_localizations),
        ("POST", "/v1/depthmaps") => post(super::depthmaps::post_depthmap),
        ("GET", "/v1/depthmaps/{id}") => get(super::depthmaps::get_depthmap),
        ("DELETE", "/v1/depthmaps/{id}") => delete(super::depthmaps::delete_depthmap),
        ("GET", "/v1/depthmaps/{id}/{file}") => get(super::depthmaps::depthmap_file),
        _ => return None,
    })
}

/// Fallback for unknown paths.
pub(crate) async fn not_found() -> ApiError {
    ApiError::NotFound("no such route".into())
}

/// Fallback for known paths with another method.
pub(crate) async fn method_not_allowed() -> ApiError {
    ApiError::MethodNotAllowed
}

async fn healthz() -> Response {
    json_response(StatusCode::OK, json!({"status": "ok"}))
}

async fn metrics(State(st): State<AppState>) -> ApiResult<Response> {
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
    let mut r = s.into_response();
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static("text/plain; version=0.0.4"),
    );
    Ok(r)
}

// ---------------------------------------------------------------------------------------------------------
// Multipart helpers

pub(crate) fn mp_rejection(e: MultipartRejection) -> ApiError {
    ApiError::UnsupportedMediaType(format!(
        "expected a multipart/form-data body: {}",
        e.body_text()
    ))
}

pub(crate) fn mp_err(e: MultipartError, limit: usize) -> ApiError {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        too_large(limit)
    } else {
        ApiError::BadRequest(format!("malformed multipart body: {}", e.body_text()))
    }
}

pub(crate) async fn field_text(f: Field<'_>, limit: usize) -> ApiResult<String> {
    let name = f.name().unwrap_or("").to_string();
    let t = f.text().await.map_err(|e| mp_err(e, limit))?;
    if t.len() > 1024 * 1024 {
        return Err(ApiError::BadRequest(format!("field {name} is too long")));
    }
    Ok(t)
}

/// Read the rest of a field and discard it: after a bad field the body is still consumed, so that clients
/// that send the whole body before reading the reply see the error instead of a reset connection.
pub(crate) async fn drain_field(mut f: Field<'_>, limit: usize) -> ApiResult<()> {
    while f.chunk().await.map_err(|e| mp_err(e, limit))?.is_some() {}
    Ok(())
}

/// Stream a file field to `path` chunk by chunk (never whole in memory); returns the bytes written.
pub(crate) async fn save_field(mut f: Field<'_>, path: &Path, limit: usize) -> ApiResult<u64> {
    let mut file = tokio::fs::File::create(path).await?;
    let mut n = 0u64;
    while let Some(chunk) = f.chunk().await.map_err(|e| mp_err(e, limit))? {
        n += chunk.len() as u64;
        file.write_all(&chunk).await?;
    }
    file.flush().await?;
    file.sync_all().await?;
    Ok(n)
}

/// Removes a temporary upload when dropped unless it was moved.
pub(crate) struct TempFile(pub(crate) Option<PathBuf>);

impl Drop for TempFile {
    fn drop(&mut self) {
        if let Some(p) = self.0.take() {
            let _ = std::fs::remove_file(p);
        }
    }
}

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

pub(crate) fn boolean(name: &str, text: &str) -> ApiResult<bool> {
    match text.trim() {
        "true" | "1" | "yes" => Ok(true),
        "false" | "0" | "no" | "" => Ok(false),
        t => Err(ApiError::BadRequest(format!(
            "{name}: expected true or false, got {t:?}"
        ))),
    }
}

fn lateral(text: &str) -> ApiResult<LateralMode> {
    match text.trim() {
        "weighted" => Ok(LateralMode::Weighted),
        "average" => Ok(LateralMode::Average),
        "reference" => Ok(LateralMode::Reference),
        t => Err(ApiError::BadRequest(format!(
            "lateral: expected weighted, average or reference, got {t:?}"
        ))),
    }
}

fn method(text: &str) -> ApiResult<crate::localize::LocalizeMethod> {
    match text.trim() {
        "gaussian" => Ok(crate::localize::LocalizeMethod::Gaussian),
        "spline-mle" => Ok(crate::localize::LocalizeMethod::SplineMle),
        t => Err(ApiError::BadRequest(format!(
            "method: expected gaussian or spline-mle, got {t:?}"
        ))),
    }
}

/// Parse `A:B` (1-based inclusive, either side may be empty) into a 0-based half-open range.
fn frame_range(name: &str, s: &str) -> ApiResult<(usize, usize)> {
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

pub(crate) fn check_queue(st: &AppState) -> ApiResult<()> {
    if st.db.queued()? as usize >= st.cfg.max_queued {
        return Err(ApiError::TooManyRequests {
            msg: format!(
                "{} jobs/calibrations/depth maps are already waiting for a worker; retry later",
                st.cfg.max_queued
            ),
            retry_after_s: 5,
        });
    }
    Ok(())
}

/// Validate an uploaded TIFF on a worker thread: (width, height, frames).
async fn probe_tiff(
    path: PathBuf,
    limits: crate::io::tiff::ReadLimits,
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
// Calibrations

async fn post_calibration(
    State(st): State<AppState>,
    mp: Result<Multipart, MultipartRejection>,
) -> ApiResult<Response> {
    let mut mp = mp.map_err(mp_rejection)?;
    let limit = st.cfg.max_upload_bytes;
    let id = Uuid::new_v4();
    let tmp_path = st.tmp_dir().join(format!("{id}.upload"));
    let mut tmp = TempFile(None);
    let (mut name, mut setup_text, mut z_start, mut z_step) = (None, None, None, None);
    let mut problem: Option<ApiError> = None;
    while let Some(f) = mp.next_field().await.map_err(|e| mp_err(e, limit))? {
        if problem.is_some() {
            drain_field(f, limit).await?;
            continue;
        }
        let r: ApiResult<()> = async {
            match f.name().unwrap_or("") {
                "stack" => {
                    if tmp.0.is_some() {
                        return Err(ApiError::BadRequest("field stack given twice".into()));
                    }
                    name = f
                        .file_name()
                        .map(|s| s.chars().take(200).collect::<String>());
                    tmp.0 = Some(tmp_path.clone());
                    save_field(f, &tmp_path, limit).await?;
                }
                "setup" => setup_text = Some(field_text(f, limit).await?),
                "z_start_nm" => z_start = Some(number("z_start_nm", &field_text(f, limit).await?)?),
                "z_step_nm" => z_step = Some(number("z_step_nm", &field_text(f, limit).await?)?),
                other => {
                    return Err(ApiError::BadRequest(format!(
                        "unknown field {other:?} (expected stack, setup, z_start_nm, z_step_nm)"
                    )))
                }
            }
            Ok(())
        }
        .await;
        problem = r.err();
    }
    if let Some(e) = problem {
        return Err(e);
    }
    if tmp.0.is_none() {
        return Err(ApiError::BadRequest(
            "missing field stack (the bead z-stack TIFF)".into(),
        ));
    }
    let (Some(start_nm), Some(step_nm)) = (z_start, z_step) else {
        return Err(ApiError::BadRequest(
            "missing field z_start_nm or z_step_nm".into(),
        ));
    };
    if step_nm == 0.0 {
        return Err(ApiError::Unprocessable("z_step_nm must be non-zero".into()));
    }
    // Checked after the body is read: clients that send a whole body before reading fail on early replies.
    check_queue(&st)?;
    let setup = match setup_text {
        Some(t) => {
            Setup::from_json_str(&t).map_err(|e| ApiError::Unprocessable(format!("setup: {e}")))?
        }
        None => Setup::demo(),
    };
    let (w, h, n) = probe_tiff(tmp_path.clone(), st.cfg.limits).await?;
    if n < 5 {
        return Err(ApiError::Unprocessable(format!(
            "the stack has {n} planes; at least 5 are needed"
        )));
    }
    setup.channel_rects(w, h).map_err(|e| {
        ApiError::Unprocessable(format!(
            "stack size {w}×{h} px does not match the setup: {e}"
        ))
    })?;
    let upload = st.path("uploads", &id, ".tif");
    std::fs::rename(&tmp_path, &upload)?;
    tmp.0 = None;
    let ids = id.to_string();
    st.db.insert_calibration(&ids, name.as_deref())?;
    jobs::spawn_calibration(
        st.clone(),
        id,
        upload,
        setup,
        ZAxis::Uniform { start_nm, step_nm },
        name,
    );
    Ok(json_response(
        StatusCode::ACCEPTED,
        json!({"id": ids, "state": state::QUEUED, "status_url": format!("/v1/calibrations/{ids}")}),
    ))
}

async fn list_calibrations(State(st): State<AppState>) -> ApiResult<Response> {
    let rows = st.db.calibrations()?;
    Ok(json_response(
        StatusCode::OK,
        json!({ "calibrations": rows }),
    ))
}

async fn get_calibration(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
) -> ApiResult<Response> {
    let id = parse_id(&id)?;
    let row = st
        .db
        .calibration(&id.to_string())?
        .ok_or_else(|| ApiError::NotFound(format!("no calibration {id}")))?;
    Ok(json_response(
        StatusCode::OK,
        serde_json::to_value(row).map_err(ApiError::internal)?,
    ))
}

async fn delete_calibration(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
) -> ApiResult<Response> {
    let id = parse_id(&id)?;
    let ids = id.to_string();
    let row = st
        .db
        .calibration(&ids)?
        .ok_or_else(|| ApiError::NotFound(format!("no calibration {id}")))?;
    if row.state == state::QUEUED || row.state == state::RUNNING {
        return Err(ApiError::Conflict(format!(
            "calibration {id} is {}; delete it when it has finished",
            row.state
        )));
    }
    st.profiles.lock().map_err(poison)?.remove(&ids);
    st.db.delete_calibration(&ids)?;
    let dir = st.path("calibrations", &id, "");
    if dir.exists() {
        std::fs::remove_dir_all(&dir)?;
    }
    Ok(StatusCode::NO_CONTENT.into_response())
}

/// A calibration that is done, or the right error.
pub(crate) fn done_calibration(st: &AppState, text: &str) -> ApiResult<Uuid> {
    let id = Uuid::try_parse(text.trim())
        .map_err(|_| ApiError::BadRequest("calibration_id: malformed id (ids are UUIDs)".into()))?;
    let row = st
        .db
        .calibration(&id.to_string())?
        .ok_or_else(|| ApiError::NotFound(format!("no calibration {id}")))?;
    if row.state != state::DONE {
        return Err(ApiError::Conflict(format!(
            "calibration {id} is {}, not done",
            row.state
        )));
    }
    Ok(id)
}

// ---------------------------------------------------------------------------------------------------------
// Jobs

async fn post_job(
    State(st): State<AppState>,
    mp: Result<Multipart, MultipartRejection>,
) -> ApiResult<Response> {
    let mut mp = mp.map_err(mp_rejection)?;
    let limit = st.cfg.max_upload_bytes;
    let id = Uuid::new_v4();
    let tmp_path = st.tmp_dir().join(format!("{id}.upload"));
    let mut tmp = TempFile(None);
    let mut cal = None;
    // The same options as a live session's, with the method's defaults for those not given.
    let mut opts = SessionOptions::default();
    let mut range = None;
    let mut problem: Option<ApiError> = None;
    while let Some(f) = mp.next_field().await.map_err(|e| mp_err(e, limit))? {
        if problem.is_some() {
            drain_field(f, limit).await?;
            continue;
        }
        let r: ApiResult<()> = async {
            let name = f.name().unwrap_or("").to_string();
            match name.as_str() {
                "frames" => {
                    if tmp.0.is_some() {
                        return Err(ApiError::BadRequest("field frames given twice".into()));
                    }
                    tmp.0 = Some(tmp_path.clone());
                    save_field(f, &tmp_path, limit).await?;
                }
                "calibration_id" => cal = Some(field_text(f, limit).await?),
                "z_relative_to_focus" => {
                    opts.z_relative_to_focus = Some(boolean(&name, &field_text(f, limit).await?)?)
                }
                "threshold_sigma" => {
                    opts.threshold_sigma = Some(number(&name, &field_text(f, limit).await?)?)
                }
                "joint_detection" => {
                    opts.joint_detection = Some(boolean(&name, &field_text(f, limit).await?)?)
                }
                "residual_detection" => {
                    opts.residual_detection = Some(boolean(&name, &field_text(f, limit).await?)?)
                }
                "pair_max_px" => {
                    opts.pair_max_px = Some(number(&name, &field_text(f, limit).await?)?)
                }
                "lateral" => opts.lateral = Some(lateral(&field_text(f, limit).await?)?),
                "method" => opts.method = Some(method(&field_text(f, limit).await?)?),
                "frame_range" => range = Some(frame_range(&name, &field_text(f, limit).await?)?),
                other => {
                    return Err(ApiError::BadRequest(format!(
                "unknown field {other:?} (expected frames, calibration_id, z_relative_to_focus, \
                     threshold_sigma, joint_detection, residual_detection, pair_max_px, lateral, method, \
                     frame_range)"
            )))
                }
            }
            Ok(())
        }
        .await;
        problem = r.err();
    }
    if let Some(e) = problem {
        return Err(e);
    }
    let cal = cal.ok_or_else(|| ApiError::BadRequest("missing field calibration_id".into()))?;
    if tmp.0.is_none() {
        return Err(ApiError::BadRequest(
            "missing field frames (the movie TIFF)".into(),
        ));
    }
    let params = LocalizeParams::try_from(opts)?;
    let cal = done_calibration(&st, &cal)?;
    check_queue(&st)?;
    let (w, h, n) = probe_tiff(tmp_path.clone(), st.cfg.limits).await?;
    let st2 = st.clone();
    let profile = tokio::task::spawn_blocking(move || st2.profile(&cal)).await??;
    let (fw, fh) = profile.frame_size_px;
    if (w, h) != (fw, fh) {
        return Err(ApiError::Unprocessable(format!(
            "frames are {w}×{h} px but the calibration is for {fw}×{fh} px"
        )));
    }
    let (first, end) = range.unwrap_or((0, usize::MAX));
    let total = end.min(n).saturating_sub(first);
    if total == 0 {
        return Err(ApiError::Unprocessable(format!(
            "no frames to localise: the movie has {n} frames and frame_range starts at {}",
            first + 1
        )));
    }
    std::fs::rename(&tmp_path, st.path("uploads", &id, ".tif"))?;
    tmp.0 = None;
    let ids = id.to_string();
    let pj = serde_json::to_string(
        &json!({"localize": params, "frame_range": range.map(|(a, b)| [a + 1, b.min(n)])}),
    )
    .map_err(ApiError::internal)?;
    st.db.insert_job(
        &ids,
        "job",
        &cal.to_string(),
        state::QUEUED,
        total as i64,
        0,
        &pj,
    )?;
    let ctl = Arc::new(JobCtl::default());
    st.jobs
        .lock()
        .map_err(poison)?
        .insert(ids.clone(), ctl.clone());
    jobs::spawn_job(st.clone(), id, cal, params, range, ctl);
    Ok(json_response(
        StatusCode::ACCEPTED,
        json!({"id": ids, "state": state::QUEUED, "frames_total": total, "status_url": format!("/v1/jobs/{ids}")}),
    ))
}

fn job_json(st: &AppState, mut row: super::db::JobRow) -> ApiResult<serde_json::Value> {
    if row.state == state::RUNNING {
        if let Some(c) = st.jobs.lock().map_err(poison)?.get(&row.id) {
            row.frames_done = c.frames_done.load(Ordering::Relaxed) as i64;
            row.localizations = c.localizations.load(Ordering::Relaxed) as i64;
        }
    }
    let mut v = serde_json::to_value(&row).map_err(ApiError::internal)?;
    if row.state == state::DONE {
        if let Some(o) = v.as_object_mut() {
            o.insert(
                "localizations_url".into(),
                json!(format!("/v1/jobs/{}/localizations", row.id)),
            );
        }
    }
    Ok(v)
}

async fn list_jobs(State(st): State<AppState>) -> ApiResult<Response> {
    let rows = st.db.jobs()?;
    let v: Vec<serde_json::Value> = rows
        .into_iter()
        .map(|r| job_json(&st, r))
        .collect::<ApiResult<_>>()?;
    Ok(json_response(StatusCode::OK, json!({ "jobs": v })))
}

fn job_row(st: &AppState, id: &str) -> ApiResult<(Uuid, super::db::JobRow)> {
    let id = parse_id(id)?;
    let row = st
        .db
        .job(&id.to_string())?
        .ok_or_else(|| ApiError::NotFound(format!("no job {id}")))?;
    Ok((id, row))
}

async fn get_job(State(st): State<AppState>, UrlPath(id): UrlPath<String>) -> ApiResult<Response> {
    let (_, row) = job_row(&st, &id)?;
    Ok(json_response(StatusCode::OK, job_json(&st, row)?))
}

async fn delete_job(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
) -> ApiResult<Response> {
    let (id, row) = job_row(&st, &id)?;
    let ids = id.to_string();
    if row.state == state::QUEUED || row.state == state::RUNNING {
        if let Some(c) = st.jobs.lock().map_err(poison)?.get(&ids) {
            c.cancel.store(true, Ordering::SeqCst);
        }
        st.db
            .transition_job(&ids, state::QUEUED, state::CANCELLED)?;
        return Ok(json_response(
            StatusCode::ACCEPTED,
            json!({"id": ids, "cancel_requested": true}),
        ));
    }
    st.db.delete_job(&ids)?;
    for ext in [".csv", ".json"] {
        let p = st.path("results", &id, ext);
        if p.exists() {
            std::fs::remove_file(p)?;
        }
    }
    Ok(StatusCode::NO_CONTENT.into_response())
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct TableQuery {
    format: Option<String>,
    frames: Option<String>,
}

fn table_format(s: Option<&str>) -> ApiResult<TableFormat> {
    match s {
        None => Ok(TableFormat::Csv),
        Some(f) => f.parse().map_err(|_| {
            ApiError::BadRequest(format!("format: expected csv, json or ndjson, got {f:?}"))
        }),
    }
}

pub(crate) fn query<T: serde::de::DeserializeOwned>(
    q: Result<Query<T>, axum::extract::rejection::QueryRejection>,
) -> ApiResult<T> {
    q.map(|Query(t)| t)
        .map_err(|e| ApiError::BadRequest(format!("query: {}", e.body_text())))
}

fn done_result(st: &AppState, id: &str) -> ApiResult<(Uuid, PathBuf)> {
    let (id, row) = job_row(st, id)?;
    if row.state != state::DONE {
        return Err(ApiError::Conflict(format!(
            "job {id} is {}; results exist only when it is done",
            row.state
        )));
    }
    let p = st.path("results", &id, ".csv");
    if !super::inside(&st.cfg.data_dir, &p) || !p.exists() {
        return Err(ApiError::Internal(format!(
            "result file of job {id} is missing"
        )));
    }
    Ok((id, p))
}

fn read_meta(st: &AppState, id: &Uuid) -> serde_json::Value {
    std::fs::read_to_string(st.path("results", id, ".json"))
        .ok()
        .and_then(|t| serde_json::from_str(&t).ok())
        .unwrap_or_else(|| json!({}))
}

async fn job_localizations(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
    q: Result<Query<TableQuery>, axum::extract::rejection::QueryRejection>,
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
    let body = super::tables::stream_body(move |w| {
        super::tables::write_table(&path, &meta, format, frames, w)
    });
    let mut r = Response::new(body);
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(format.mime_type()),
    );
    Ok(r)
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RenderQuery {
    pixel_nm: Option<String>,
    z_min_nm: Option<String>,
    z_max_nm: Option<String>,
}

async fn job_render(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
    q: Result<Query<RenderQuery>, axum::extract::rejection::QueryRejection>,
) -> ApiResult<Response> {
    let q = query(q)?;
    let mut opts = crate::analysis::render::RenderOptions::default();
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
    let permit = st
        .sem
        .clone()
        .acquire_owned()
        .await
        .map_err(ApiError::internal)?;
    let png = tokio::task::spawn_blocking(move || -> ApiResult<Vec<u8>> {
        let _permit = permit;
        let t = crate::io::table::read_path(&path).map_err(ApiError::internal)?;
        crate::analysis::render::render_png_bytes(&t.rows, &opts).map_err(|e| match e {
            crate::analysis::render::RenderError::Encode(_) => ApiError::internal(e),
            e => ApiError::Unprocessable(e.to_string()),
        })
    })
    .await??;
    let mut r = Response::new(Body::from(png));
    r.headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static("image/png"));
    Ok(r)
}

// ---------------------------------------------------------------------------------------------------------
// Live sessions

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct SessionOptions {
    z_relative_to_focus: Option<bool>,
    threshold_sigma: Option<f64>,
    joint_detection: Option<bool>,
    residual_detection: Option<bool>,
    pair_max_px: Option<f64>,
    lateral: Option<LateralMode>,
    method: Option<crate::localize::LocalizeMethod>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SessionRequest {
    calibration_id: String,
    #[serde(default)]
    options: SessionOptions,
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
            .map_err(|e| ApiError::Unprocessable(e.to_string()))?;
        Ok(p)
    }
}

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

fn body_bytes(
    b: Result<Bytes, axum::extract::rejection::BytesRejection>,
    limit: usize,
) -> ApiResult<Bytes> {
    b.map_err(|e| {
        if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
            too_large(limit)
        } else {
            ApiError::BadRequest(format!("reading the body: {}", e.body_text()))
        }
    })
}

async fn post_session(
    State(st): State<AppState>,
    headers: HeaderMap,
    body: Result<Bytes, axum::extract::rejection::BytesRejection>,
) -> ApiResult<Response> {
    if content_type(&headers) != "application/json" {
        return Err(ApiError::UnsupportedMediaType(
            "expected Content-Type: application/json".into(),
        ));
    }
    let body = body_bytes(body, st.cfg.max_upload_bytes)?;
    let req: SessionRequest = serde_json::from_slice(&body)
        .map_err(|e| ApiError::BadRequest(format!("request body: {e}")))?;
    let params = LocalizeParams::try_from(req.options)?;
    let cal = done_calibration(&st, &req.calibration_id)?;
    let st2 = st.clone();
    let p2 = params.clone();
    let session = tokio::task::spawn_blocking(move || -> ApiResult<Session> {
        let profile = st2.profile(&cal)?;
        let loc =
            Localizer::new(&profile, &p2).map_err(|e| ApiError::Unprocessable(e.to_string()))?;
        let scratch = vec![Mutex::new(loc.scratch().map_err(ApiError::internal)?)];
        Ok(Session {
            loc,
            scratch,
            rows: Vec::new(),
            frames: 0,
            calibration_id: cal,
            params: p2,
        })
    })
    .await??;
    let (w, h) = session.loc.frame_size();
    let id = Uuid::new_v4();
    let ids = id.to_string();
    let pj = serde_json::to_string(&params).map_err(ApiError::internal)?;
    st.db.insert_session(&ids, &cal.to_string(), &pj)?;
    st.sessions
        .lock()
        .map_err(poison)?
        .insert(ids.clone(), Arc::new(Mutex::new(session)));
    Ok(json_response(
        StatusCode::CREATED,
        json!({"id": ids, "state": state::OPEN, "frame_width": w, "frame_height": h,
               "frames_url": format!("/v1/sessions/{ids}/frames")}),
    ))
}

fn open_session(st: &AppState, id: &str) -> ApiResult<(Uuid, Arc<Mutex<Session>>)> {
    let id = parse_id(id)?;
    let ids = id.to_string();
    if let Some(s) = st.sessions.lock().map_err(poison)?.get(&ids) {
        return Ok((id, s.clone()));
    }
    match st.db.session(&ids)? {
        Some(row) => Err(ApiError::Conflict(match row.job_id {
            Some(j) => format!("session {id} is {}; its table is job {j}", row.state),
            None => format!("session {id} is {}", row.state),
        })),
        None => Err(ApiError::NotFound(format!("no session {id}"))),
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RawQuery {
    width: Option<String>,
    height: Option<String>,
    count: Option<String>,
}

fn dim(name: &str, v: Option<&str>) -> ApiResult<Option<usize>> {
    match v {
        None => Ok(None),
        Some(t) => t.trim().parse::<usize>().map(Some).map_err(|_| {
            ApiError::BadRequest(format!("{name}: expected a positive integer, got {t:?}"))
        }),
    }
}

/// Decode a session batch body into frames (ADU): TIFF (`ct` = `image/tiff`) or raw little-endian u16
/// (`application/octet-stream`, with the `width`, `height` and optional `count` query values as given).
///
/// # Errors
/// 415 for another content type, 400 for unparsable query values, 422 for a body that does not decode or
/// breaks `limits`.
pub fn decode_frame_batch(
    ct: &str,
    width: Option<&str>,
    height: Option<&str>,
    count: Option<&str>,
    body: &[u8],
    limits: crate::io::tiff::ReadLimits,
) -> ApiResult<Vec<Array2<f32>>> {
    match ct {
        "image/tiff" | "image/tif" => {
            let mut r = FrameReader::with_limits(Cursor::new(body), limits)?;
            let mut out = Vec::new();
            loop {
                let mut f = Array2::<f32>::zeros((r.height(), r.width()));
                if !r.next_frame_into(&mut f)? {
                    break;
                }
                out.push(f);
            }
            if out.is_empty() {
                return Err(ApiError::Unprocessable(
                    "the TIFF contains no frames".into(),
                ));
            }
            Ok(out)
        }
        "application/octet-stream" => {
            let (Some(w), Some(h)) = (dim("width", width)?, dim("height", height)?) else {
                return Err(ApiError::BadRequest(
                    "raw frames need ?width=&height= (px) and optionally &count=".into(),
                ));
            };
            if w == 0 || h == 0 || w > limits.max_width || h > limits.max_height {
                return Err(ApiError::Unprocessable(format!(
                    "frame size {w}×{h} px is outside 1…{}×{} px",
                    limits.max_width, limits.max_height
                )));
            }
            let frame_bytes = w
                .checked_mul(h)
                .and_then(|n| n.checked_mul(2))
                .ok_or_else(|| ApiError::Unprocessable("frame size overflows".into()))?;
            if body.is_empty() || !body.len().is_multiple_of(frame_bytes) {
                return Err(ApiError::Unprocessable(format!(
                    "body is {} bytes, not a whole number (≥ 1) of {w}×{h} u16 frames ({frame_bytes} bytes each)",
                    body.len()
                )));
            }
            let n = body.len() / frame_bytes;
            if let Some(c) = dim("count", count)? {
                if c != n {
                    return Err(ApiError::Unprocessable(format!(
                        "count={c} but the body holds {n} frames of {w}×{h} px"
                    )));
                }
            }
            if n > limits.max_frames {
                return Err(ApiError::Unprocessable(format!(
                    "{n} frames exceed the limit of {}",
                    limits.max_frames
                )));
            }
            Ok(body
                .chunks_exact(frame_bytes)
                .map(|c| {
                    Array2::from_shape_fn((h, w), |(r, col)| {
                        let i = 2 * (r * w + col);
                        f32::from(u16::from_le_bytes([c[i], c[i + 1]]))
                    })
                })
                .collect())
        }
        "" => Err(ApiError::UnsupportedMediaType(
            "missing Content-Type: use image/tiff or application/octet-stream".into(),
        )),
        other => Err(ApiError::UnsupportedMediaType(format!(
            "Content-Type {other} is not accepted: use image/tiff or application/octet-stream"
        ))),
    }
}

fn decode_frames(
    ct: &str,
    q: &RawQuery,
    body: &[u8],
    limits: crate::io::tiff::ReadLimits,
) -> ApiResult<Vec<Array2<f32>>> {
    decode_frame_batch(
        ct,
        q.width.as_deref(),
        q.height.as_deref(),
        q.count.as_deref(),
        body,
        limits,
    )
}

fn wants_ndjson(h: &HeaderMap) -> bool {
    h.get(header::ACCEPT)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.contains("application/x-ndjson"))
}

async fn post_frames(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
    q: Result<Query<RawQuery>, axum::extract::rejection::QueryRejection>,
    headers: HeaderMap,
    body: Result<Bytes, axum::extract::rejection::BytesRejection>,
) -> ApiResult<Response> {
    let (id, session) = open_session(&st, &id)?;
    let q = query(q)?;
    let ct = content_type(&headers);
    if !matches!(
        ct.as_str(),
        "image/tiff" | "image/tif" | "application/octet-stream"
    ) {
        // Reject before reading the body.
        decode_frames(&ct, &q, &[], st.cfg.limits)?;
    }
    let body = body_bytes(body, st.cfg.max_upload_bytes)?;
    let nd = wants_ndjson(&headers);
    let permit = st
        .sem
        .clone()
        .acquire_owned()
        .await
        .map_err(ApiError::internal)?;
    let st2 = st.clone();
    let out = tokio::task::spawn_blocking(move || -> ApiResult<Vec<u8>> {
        let _permit = permit;
        let frames = decode_frames(&ct, &q, &body, st2.cfg.limits)?;
        drop(body);
        let mut s = session.lock().map_err(poison)?;
        let s = &mut *s;
        let (fw, fh) = s.loc.frame_size();
        if let Some(f) = frames.first() {
            if f.dim() != (fh, fw) {
                return Err(ApiError::Unprocessable(format!(
                    "frames are {}×{} px but the calibration is for {fw}×{fh} px",
                    f.ncols(),
                    f.nrows()
                )));
            }
        }
        if s.frames as usize + frames.len() > st2.cfg.limits.max_frames {
            return Err(ApiError::Unprocessable(
                "the session has reached the frame limit".into(),
            ));
        }
        let first = s.frames;
        // Frames of a batch in parallel on the rayon pool (like `ckm localize`), each thread with its
        // own scratch, kept in the session for the next batch; results in frame order.
        let want = rayon::current_num_threads().max(1).min(frames.len());
        while s.scratch.len() < want {
            s.scratch
                .push(Mutex::new(s.loc.scratch().map_err(ApiError::internal)?));
        }
        let (loc, pool) = (&s.loc, &s.scratch);
        let per_frame: Vec<ApiResult<Vec<crate::io::table::Localization>>> = frames
            .par_iter()
            .enumerate()
            .map(|(k, f)| {
                let slot = rayon::current_thread_index().unwrap_or(0) % pool.len();
                let mut sc = pool[slot].lock().map_err(poison)?;
                Ok(loc.frame(first + k as u32, f.view(), &mut sc)?.locs)
            })
            .collect();
        let mut batch = Vec::new();
        for r in per_frame {
            batch.extend(r?);
        }
        s.frames += frames.len() as u32;
        let first_id = s.rows.len() as u64 + 1;
        st2.metrics
            .frames
            .fetch_add(frames.len() as u64, Ordering::Relaxed);
        st2.metrics
            .localizations
            .fetch_add(batch.len() as u64, Ordering::Relaxed);
        let mut buf = Vec::new();
        if nd {
            let mut w = TableWriter::new(&mut buf, TableFormat::Ndjson)?;
            for (i, l) in batch.iter().enumerate() {
                w.write_row(l, first_id + i as u64)?;
            }
            w.finish(&serde_json::Value::Null)?;
        } else {
            let mut w = TableWriter::new(&mut buf, TableFormat::Json)?;
            for (i, l) in batch.iter().enumerate() {
                w.write_row(l, first_id + i as u64)?;
            }
            w.finish(
                &json!({"session_id": id.to_string(), "first_frame": first, "frames": frames.len(),
                              "frames_total": s.frames, "frame_numbering": "0-based"}),
            )?;
        }
        s.rows.extend(batch);
        st2.db.set_session(
            &id.to_string(),
            state::OPEN,
            s.frames as i64,
            s.rows.len() as i64,
            None,
        )?;
        Ok(buf)
    })
    .await??;
    let mut r = Response::new(Body::from(out));
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(if nd {
            "application/x-ndjson"
        } else {
            "application/json"
        }),
    );
    Ok(r)
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SinceQuery {
    since_frame: Option<String>,
    format: Option<String>,
}

async fn session_localizations(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
    q: Result<Query<SinceQuery>, axum::extract::rejection::QueryRejection>,
) -> ApiResult<Response> {
    let (id, session) = open_session(&st, &id)?;
    let q = query(q)?;
    let since = dim("since_frame", q.since_frame.as_deref())?.unwrap_or(0);
    let format = table_format(q.format.as_deref().or(Some("json")))?;
    let out = tokio::task::spawn_blocking(move || -> ApiResult<Vec<u8>> {
        let s = session.lock().map_err(poison)?;
        let mut buf = Vec::new();
        let rows = s.rows.iter().enumerate().filter(|(_, l)| l.frame as usize >= since);
        match format {
            TableFormat::Csv => {
                let mut w = TableWriter::new(&mut buf, TableFormat::Csv)?;
                for (i, l) in rows {
                    w.write_row(l, i as u64 + 1)?;
                }
                w.finish(&serde_json::Value::Null)?;
            }
            TableFormat::Json => {
                let mut w = TableWriter::new(&mut buf, TableFormat::Json)?;
                for (i, l) in rows {
                    w.write_row(l, i as u64 + 1)?;
                }
                w.finish(&json!({"session_id": id.to_string(), "since_frame": since, "frames_total": s.frames}))?;
            }
            _ => {
                let mut w = TableWriter::new(&mut buf, TableFormat::Ndjson)?;
                for (i, l) in rows {
                    w.write_row(l, i as u64 + 1)?;
                }
                w.finish(&serde_json::Value::Null)?;
            }
        }
        Ok(buf)
    })
    .await??;
    let mut r = Response::new(Body::from(out));
    r.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(format.mime_type()),
    );
    Ok(r)
}

async fn get_session(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
) -> ApiResult<Response> {
    let id = parse_id(&id)?;
    let row = st
        .db
        .session(&id.to_string())?
        .ok_or_else(|| ApiError::NotFound(format!("no session {id}")))?;
    Ok(json_response(
        StatusCode::OK,
        serde_json::to_value(row).map_err(ApiError::internal)?,
    ))
}

async fn delete_session(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
) -> ApiResult<Response> {
    let (id, _) = open_session(&st, &id)?;
    let ids = id.to_string();
    let Some(session) = st.sessions.lock().map_err(poison)?.remove(&ids) else {
        return Err(ApiError::Conflict(format!(
            "session {id} is already closing"
        )));
    };
    let job = Uuid::new_v4();
    let st2 = st.clone();
    let (frames, n, cal, pj) =
        tokio::task::spawn_blocking(move || -> ApiResult<(u32, usize, Uuid, String)> {
            let s = session.lock().map_err(poison)?;
            jobs::save_session_table(&st2, &job, &s)?;
            let pj = serde_json::to_string(&json!({"localize": s.params, "session_id": ids}))
                .map_err(ApiError::internal)?;
            Ok((s.frames, s.rows.len(), s.calibration_id, pj))
        })
        .await??;
    let jobs = job.to_string();
    st.db.insert_job(
        &jobs,
        "session",
        &cal.to_string(),
        state::DONE,
        frames as i64,
        n as i64,
        &pj,
    )?;
    st.db.set_session(
        &id.to_string(),
        state::CLOSED,
        frames as i64,
        n as i64,
        Some(&jobs),
    )?;
    Ok(json_response(
        StatusCode::OK,
        json!({"id": id.to_string(), "state": state::CLOSED, "job_id": jobs, "frames": frames, "localizations": n,
               "localizations_url": format!("/v1/jobs/{jobs}/localizations")}),
    ))
}
