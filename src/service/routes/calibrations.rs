//! Calibrations: `POST /v1/calibrations` calibrates an uploaded bead z-stack in the background; list, read
//! and delete them. A calibration is usable by jobs, sessions and depth maps once it is `done`.

use axum::extract::multipart::MultipartRejection;
use axum::extract::{Multipart, Path as UrlPath, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use serde_json::json;
use uuid::Uuid;

use crate::calibrate::ZAxis;
use crate::instrument::setup::Setup;
use crate::service::db::state;
use crate::service::error::{poison, ApiError, ApiResult};
use crate::service::reply::json_response;
use crate::service::request::{parse_id, probe_tiff, Cleanup, FieldError, Form};
use crate::service::state::AppState;
use crate::service::workers;

/// `POST /v1/calibrations` (multipart: `stack` TIFF, `setup` JSON, `z_start_nm`, `z_step_nm`): checks the
/// stack against the setup, queues the calibration and answers 202 with its id.
pub(crate) async fn post_calibration(
    State(st): State<AppState>,
    mp: Result<Multipart, MultipartRejection>,
) -> ApiResult<Response> {
    let limit = st.cfg.max_upload_bytes;
    let id = Uuid::new_v4();
    let tmp_path = st.tmp_dir().join(format!("{id}.upload"));
    let mut tmp = Cleanup(None);
    let (mut name, mut setup_text, mut z_start, mut z_step) = (None, None, None, None);
    let mut form = Form::new(mp, limit)?;
    while let Some(f) = form.next().await? {
        let r: Result<(), FieldError> = async {
            match f.name.as_str() {
                "stack" => {
                    if tmp.0.is_some() {
                        return Err(ApiError::BadRequest("field stack given twice".into()).into());
                    }
                    name = f
                        .file_name()
                        .map(|s| s.chars().take(200).collect::<String>());
                    tmp.0 = Some(tmp_path.clone());
                    f.save(&tmp_path).await?;
                }
                "setup" => setup_text = Some(f.text().await?),
                "z_start_nm" => z_start = Some(f.number().await?),
                "z_step_nm" => z_step = Some(f.number().await?),
                other => {
                    return Err(ApiError::BadRequest(format!(
                        "unknown field {other:?} (expected stack, setup, z_start_nm, z_step_nm)"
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
    let slot = st.reserve_queue()?;
    let setup = match setup_text {
        Some(t) => {
            Setup::from_json_str(&t).map_err(|e| ApiError::Unprocessable(format!("setup: {e}")))?
        }
        None => Setup::demo(),
    };
    let (w, h, n) = probe_tiff(tmp_path.clone(), st.cfg.limits).await?;
    // The calibration reads the whole stack into memory (f32).
    let decoded = (w as u128) * (h as u128) * (n as u128) * 4;
    if decoded > st.cfg.max_decoded_bytes as u128 {
        return Err(ApiError::PayloadTooLarge(format!(
            "the stack ({n} planes of {w}×{h} px) decodes to {} MiB, more than the server's limit of {} MiB \
             per request",
            decoded / (1024 * 1024),
            st.cfg.max_decoded_bytes / (1024 * 1024)
        )));
    }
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
    crate::util::rename_synced(&tmp_path, &upload)?;
    tmp.0 = Some(upload.clone());
    let ids = id.to_string();
    slot.commit(|| st.db.insert_calibration(&ids, name.as_deref()))?;
    tmp.0 = None;
    workers::spawn_calibration(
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

/// `GET /v1/calibrations`: every calibration, newest first.
pub(crate) async fn list_calibrations(State(st): State<AppState>) -> ApiResult<Response> {
    let rows = st.db.calibrations()?;
    Ok(json_response(
        StatusCode::OK,
        json!({ "calibrations": rows }),
    ))
}

/// `GET /v1/calibrations/{id}`: one calibration (state, error, summary when done).
pub(crate) async fn get_calibration(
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

/// `DELETE /v1/calibrations/{id}`: removes a finished calibration and its profile (409 while it runs).
pub(crate) async fn delete_calibration(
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
    {
        // Under the admission lock, so no job or depth map can be queued for it meanwhile.
        let _admission = st.admission.lock().map_err(poison)?;
        let users = st.db.calibration_users(&ids)?;
        if users > 0 {
            return Err(ApiError::Conflict(format!(
                "calibration {id} is used by {users} queued or running job(s)/depth map(s); cancel them \
                 or wait until they have finished"
            )));
        }
        st.db.delete_calibration(&ids)?;
    }
    st.profiles.lock().map_err(poison)?.remove(&ids);
    let dir = st.path("calibrations", &id, "");
    if dir.exists() {
        std::fs::remove_dir_all(&dir)?;
    }
    Ok(StatusCode::NO_CONTENT.into_response())
}

/// The calibration named by a request's `calibration_id` if it is done: 400 for a malformed id, 404 if
/// unknown, 409 if not done.
pub(crate) fn done_calibration(st: &AppState, text: &str) -> ApiResult<Uuid> {
    let id = crate::service::request::parse_id(text.trim()).map_err(|_| {
        ApiError::BadRequest("calibration_id: malformed id (ids are canonical UUIDs)".into())
    })?;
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
