//! Localisation jobs: `POST /v1/jobs` localises an uploaded movie with a done calibration in the background
//! (the options of a live session, the method's defaults for the rest); list, read (with live progress)
//! and cancel or delete them. A closed session's table is a job too (`kind: session`).

use std::sync::atomic::Ordering;
use std::sync::Arc;

use axum::extract::multipart::MultipartRejection;
use axum::extract::{Multipart, Path as UrlPath, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde_json::json;
use uuid::Uuid;

use super::calibrations::done_calibration;
use crate::localize::LocalizeParams;
use crate::service::db::{state, JobRow, NewJob};
use crate::service::error::{poison, ApiError, ApiResult};
use crate::service::reply::json_response;
use crate::service::request::{
    frame_range, lateral, method, parse_id, probe_tiff, Cleanup, FieldError, Form, SessionOptions,
};
use crate::service::state::{AppState, JobCtl};
use crate::service::workers;

/// `POST /v1/jobs` (multipart: `frames` TIFF, `calibration_id`, localisation options, `frame_range`):
/// checks the movie against the calibration, queues the job and answers 202 with its id.
pub(crate) async fn post_job(
    State(st): State<AppState>,
    mp: Result<Multipart, MultipartRejection>,
) -> ApiResult<Response> {
    let limit = st.cfg.max_upload_bytes;
    let id = Uuid::new_v4();
    let tmp_path = st.tmp_dir().join(format!("{id}.upload"));
    let mut tmp = Cleanup(None);
    let mut cal = None;
    // The same options as a live session's, with the method's defaults for those not given.
    let mut opts = SessionOptions::default();
    let mut range = None;
    let mut form = Form::new(mp, limit)?;
    while let Some(f) = form.next().await? {
        let r: Result<(), FieldError> = async {
                let name = f.name.clone();
                match name.as_str() {
                    "frames" => {
                        if tmp.0.is_some() {
                            return Err(ApiError::BadRequest("field frames given twice".into()).into());
                        }
                        tmp.0 = Some(tmp_path.clone());
                        f.save(&tmp_path).await?;
                    }
                    "calibration_id" => cal = Some(f.text().await?),
                    "z_relative_to_focus" => opts.z_relative_to_focus = Some(f.boolean().await?),
                    "threshold_sigma" => opts.threshold_sigma = Some(f.number().await?),
                    "joint_detection" => opts.joint_detection = Some(f.boolean().await?),
                    "residual_detection" => opts.residual_detection = Some(f.boolean().await?),
                    "pair_max_px" => opts.pair_max_px = Some(f.number().await?),
                    "lateral" => opts.lateral = Some(lateral(&f.text().await?)?),
                    "method" => opts.method = Some(method(&f.text().await?)?),
                    "frame_range" => range = Some(frame_range(&name, &f.text().await?)?),
                    other => {
                        return Err(ApiError::BadRequest(format!(
                            "unknown field {other:?} (expected frames, calibration_id, z_relative_to_focus, \
                             threshold_sigma, joint_detection, residual_detection, pair_max_px, lateral, method, \
                             frame_range)"
                        ))
                        .into())
                    }
                }
                Ok(())
        }
        .await;
        form.record(r)?;
    }
    form.finish()?;
    let cal = cal.ok_or_else(|| ApiError::BadRequest("missing field calibration_id".into()))?;
    if tmp.0.is_none() {
        return Err(ApiError::BadRequest(
            "missing field frames (the movie TIFF)".into(),
        ));
    }
    let params = LocalizeParams::try_from(opts)?;
    let cal = done_calibration(&st, &cal)?;
    let slot = st.reserve_queue()?;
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
    let ids = id.to_string();
    let pj = serde_json::to_string(
        &json!({"localize": params, "frame_range": range.map(|(a, b)| [a + 1, b.min(n)])}),
    )
    .map_err(ApiError::internal)?;
    let upload = st.path("uploads", &id, ".tif");
    crate::util::rename_synced(&tmp_path, &upload)?;
    tmp.0 = Some(upload);
    // Under the admission lock: the calibration may have been deleted since it was checked.
    slot.commit(|| {
        done_calibration(&st, &cal.to_string())?;
        st.db.insert_job(&NewJob {
            id: &ids,
            kind: "job",
            calibration_id: &cal.to_string(),
            state: state::QUEUED,
            frames_total: total as i64,
            localizations: 0,
            params_json: &pj,
        })
    })?;
    tmp.0 = None;
    let ctl = Arc::new(JobCtl::default());
    st.jobs
        .lock()
        .map_err(poison)?
        .insert(ids.clone(), ctl.clone());
    workers::spawn_job(st.clone(), id, cal, params, range, ctl);
    Ok(json_response(
        StatusCode::ACCEPTED,
        json!({"id": ids, "state": state::QUEUED, "frames_total": total, "status_url": format!("/v1/jobs/{ids}")}),
    ))
}

/// A job's JSON: its row, with the live progress while it runs and the table's URL when it is done.
fn job_json(st: &AppState, mut row: JobRow) -> ApiResult<serde_json::Value> {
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

/// `GET /v1/jobs`: every job, newest first.
pub(crate) async fn list_jobs(State(st): State<AppState>) -> ApiResult<Response> {
    let rows = st.db.jobs()?;
    let v: Vec<serde_json::Value> = rows
        .into_iter()
        .map(|r| job_json(&st, r))
        .collect::<ApiResult<_>>()?;
    Ok(json_response(StatusCode::OK, json!({ "jobs": v })))
}

/// The job with path id `id` (400 if malformed, 404 if unknown).
pub(crate) fn job_row(st: &AppState, id: &str) -> ApiResult<(Uuid, JobRow)> {
    let id = parse_id(id)?;
    let row = st
        .db
        .job(&id.to_string())?
        .ok_or_else(|| ApiError::NotFound(format!("no job {id}")))?;
    Ok((id, row))
}

/// `GET /v1/jobs/{id}`.
pub(crate) async fn get_job(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
) -> ApiResult<Response> {
    let (_, row) = job_row(&st, &id)?;
    Ok(json_response(StatusCode::OK, job_json(&st, row)?))
}

/// `DELETE /v1/jobs/{id}`: cancels a queued or running job (202), else removes it and its files (204).
pub(crate) async fn delete_job(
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
