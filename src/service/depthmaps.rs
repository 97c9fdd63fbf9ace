//! Depth maps of extended scenes (`POST /v1/depthmaps`, issue 8): one biplane frame + a calibration → the
//! outputs of `ckm depthmap`, computed as a background job.
//!
//! - `POST /v1/depthmaps` (multipart, like `POST /v1/jobs`): `calibration_id`, `frame` (TIFF; page `page`,
//!   1-based, default 1) and the options of `ckm depthmap` (`z_min_nm`, `z_max_nm`, `z_step_nm`, `sigma_px`,
//!   `nsr` = number | `auto` | `auto*C`, `guided_radius_px`, `guided_eps`, `response_correction` = true | false, `intensity` = fused | in-focus, `adaptive_smoothing` = true | false, default true, `aligned_sigma_px` = px, 0 = off, default 10). The frame is decoded with the
//!   server's read limits and checked against the calibration (frame size, sweep range, parameters) before
//!   anything is queued, so bad requests get 4xx at once; then `202` with the id.
//! - The sweep runs on a worker ([`crate::depthmap::output::run`], the same code as the CLI) behind the worker
//!   semaphore; the five outputs ([`crate::depthmap::output::OUTPUT_FILES`]) are written into `tmp/<id>.depthmap/`
//!   and the directory is renamed to `depthmaps/<id>/`; the row becomes `done` (with the summary) only after.
//! - `GET /v1/depthmaps/{id}`: the row (state, error, options, summary, file URLs when done).
//! - `GET /v1/depthmaps/{id}/{file}`: one output (`depth.tif`, `intensity.tif`, `confidence.tif`,
//!   `preview.png`, `summary.json`), byte-identical to what `ckm depthmap` writes (409 until done).
//! - `DELETE /v1/depthmaps/{id}`: removes a finished depth map and its files (409 while queued/running).
//!
//! A restart marks queued/running depth maps `failed` ("interrupted"), like jobs.

use std::sync::atomic::Ordering;
use std::sync::Arc;

use axum::body::Body;
use axum::extract::multipart::MultipartRejection;
use axum::extract::{Multipart, Path as UrlPath, State};
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use ndarray::Array2;
use serde_json::json;
use uuid::Uuid;

use super::db::state;
use super::routes::{
    check_queue, done_calibration, drain_field, field_text, mp_err, mp_rejection, number,
    save_field, TempFile,
};
use super::{json_response, parse_id, ApiError, ApiResult, AppState};
use crate::depthmap::output::{self, DepthIoError, DepthOptions, OUTPUT_FILES};
use crate::depthmap::{DepthCalibration, GuidedParams};
use crate::io::tiff::FrameReader;
use crate::profile::Profile;

const FIELDS: &str = "frame, calibration_id, page, z_min_nm, z_max_nm, z_step_nm, sigma_px, nsr, \
    guided_radius_px, guided_eps, response_correction, intensity, adaptive_smoothing, aligned_sigma_px";

fn integer(name: &str, text: &str) -> ApiResult<usize> {
    text.trim().parse::<usize>().map_err(|_| {
        ApiError::BadRequest(format!(
            "{name}: expected a non-negative integer, got {:?}",
            text.trim()
        ))
    })
}

/// 422 for input problems, 500 for server faults.
fn depth_error(e: DepthIoError) -> ApiError {
    if e.is_input_error() {
        ApiError::Unprocessable(e.to_string())
    } else {
        ApiError::internal(e)
    }
}

/// Decode page `page` (1-based) of the uploaded TIFF with the server's limits.
fn read_page(
    path: &std::path::Path,
    page: usize,
    limits: crate::io::tiff::ReadLimits,
) -> ApiResult<Array2<f32>> {
    let mut r = FrameReader::open_with_limits(path, limits)?;
    let mut f = Array2::<f32>::zeros((r.height(), r.width()));
    for k in 1..=page {
        if !r.next_frame_into(&mut f)? {
            return Err(ApiError::Unprocessable(format!(
                "page {page} out of range: the TIFF has {} page(s)",
                k - 1
            )));
        }
    }
    Ok(f)
}

/// Handler of `POST /v1/depthmaps`.
pub(crate) async fn post_depthmap(
    State(st): State<AppState>,
    mp: Result<Multipart, MultipartRejection>,
) -> ApiResult<Response> {
    let mut mp = mp.map_err(mp_rejection)?;
    let limit = st.cfg.max_upload_bytes;
    let id = Uuid::new_v4();
    let tmp_path = st.tmp_dir().join(format!("{id}.upload"));
    let mut tmp = TempFile(None);
    let mut cal = None;
    let mut page = 1usize;
    let mut opts = DepthOptions::default();
    let (mut radius, mut eps) = (0usize, 0.01f64);
    let mut problem: Option<ApiError> = None;
    while let Some(f) = mp.next_field().await.map_err(|e| mp_err(e, limit))? {
        if problem.is_some() {
            drain_field(f, limit).await?;
            continue;
        }
        let r: ApiResult<()> = async {
            let name = f.name().unwrap_or("").to_string();
            match name.as_str() {
                "frame" => {
                    if tmp.0.is_some() {
                        return Err(ApiError::BadRequest("field frame given twice".into()));
                    }
                    tmp.0 = Some(tmp_path.clone());
                    save_field(f, &tmp_path, limit).await?;
                }
                "calibration_id" => cal = Some(field_text(f, limit).await?),
                "page" => page = integer(&name, &field_text(f, limit).await?)?,
                "z_min_nm" => opts.z_min_nm = Some(number(&name, &field_text(f, limit).await?)?),
                "z_max_nm" => opts.z_max_nm = Some(number(&name, &field_text(f, limit).await?)?),
                "z_step_nm" => opts.z_step_nm = Some(number(&name, &field_text(f, limit).await?)?),
                "sigma_px" => opts.sigma_px = number(&name, &field_text(f, limit).await?)?,
                "nsr" => {
                    opts.nsr = output::parse_nsr(&field_text(f, limit).await?)
                        .map_err(|e| ApiError::BadRequest(format!("nsr: {e}")))?
                }
                "guided_radius_px" => radius = integer(&name, &field_text(f, limit).await?)?,
                "guided_eps" => eps = number(&name, &field_text(f, limit).await?)?,
                "response_correction" => {
                    opts.response_correction =
                        super::routes::boolean(&name, &field_text(f, limit).await?)?
                }
                "adaptive_smoothing" => {
                    opts.adaptive_smoothing =
                        super::routes::boolean(&name, &field_text(f, limit).await?)?
                }
                "aligned_sigma_px" => {
                    opts.aligned_sigma_px = number(&name, &field_text(f, limit).await?)?
                }
                "intensity" => {
                    opts.intensity = output::parse_intensity(&field_text(f, limit).await?)
                        .map_err(|e| ApiError::BadRequest(format!("intensity: {e}")))?
                }
                other => {
                    return Err(ApiError::BadRequest(format!(
                        "unknown field {other:?} (expected {FIELDS})"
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
            "missing field frame (one biplane camera frame, TIFF)".into(),
        ));
    }
    if page == 0 {
        return Err(ApiError::BadRequest("page: pages are 1-based".into()));
    }
    // As `ckm depthmap`: radius 0 = no smoothing (ε is then unused).
    opts.guided = (radius > 0).then_some(GuidedParams {
        radius_px: radius,
        eps,
    });
    let cal = done_calibration(&st, &cal)?;
    check_queue(&st)?;
    let st2 = st.clone();
    let o2 = opts.clone();
    let (profile, dcal, frame) = tokio::task::spawn_blocking(
        move || -> ApiResult<(Arc<Profile>, DepthCalibration, Array2<f32>)> {
            let frame = read_page(&tmp_path, page, st2.cfg.limits)?;
            let profile = st2.profile(&cal)?;
            output::check_frame(&profile, frame.view()).map_err(depth_error)?;
            let dcal = DepthCalibration::from_profile(&profile).map_err(|e| {
                ApiError::Unprocessable(format!(
                    "calibration {cal} cannot be used for depth maps: {e}"
                ))
            })?;
            output::precheck(&dcal, &o2.params(&profile)).map_err(|e| depth_error(e.into()))?;
            Ok((profile, dcal, frame))
        },
    )
    .await??;
    drop(tmp);
    let ids = id.to_string();
    let params = opts.params(&profile);
    let pj = serde_json::to_string(&json!({"depthmap": params, "page": page}))
        .map_err(ApiError::internal)?;
    st.db.insert_depthmap(&ids, &cal.to_string(), &pj)?;
    spawn_depthmap(st.clone(), id, profile, dcal, frame, opts);
    Ok(json_response(
        StatusCode::ACCEPTED,
        json!({"id": ids, "state": state::QUEUED, "status_url": format!("/v1/depthmaps/{ids}")}),
    ))
}

/// Run a queued depth map on a worker and record the outcome.
fn spawn_depthmap(
    st: AppState,
    id: Uuid,
    profile: Arc<Profile>,
    cal: DepthCalibration,
    frame: Array2<f32>,
    opts: DepthOptions,
) {
    tokio::spawn(async move {
        let ids = id.to_string();
        let permit = match st.sem.clone().acquire_owned().await {
            Ok(p) => p,
            Err(_) => return,
        };
        if let Err(e) = st.db.set_depthmap(&ids, state::RUNNING, None, None) {
            tracing::error!(error = %e, "db");
        }
        st.metrics.busy_workers.fetch_add(1, Ordering::Relaxed);
        let st2 = st.clone();
        let res = tokio::task::spawn_blocking(move || -> Result<String, ApiError> {
            let run = output::run(&profile, &cal, frame.view(), &opts).map_err(depth_error)?;
            let summary = output::summary_json(&run.result, &run.params, run.seconds);
            let part = st2.tmp_dir().join(format!("{id}.depthmap"));
            output::write_outputs(&part, &run.result, &summary).map_err(depth_error)?;
            std::fs::rename(&part, st2.path("depthmaps", &id, ""))?;
            serde_json::to_string(&summary).map_err(ApiError::internal)
        })
        .await;
        st.metrics.busy_workers.fetch_sub(1, Ordering::Relaxed);
        drop(permit);
        let r = match res {
            Ok(Ok(summary)) => st.db.set_depthmap(&ids, state::DONE, None, Some(&summary)),
            Ok(Err(e)) => {
                let msg = if e.status().is_server_error() {
                    tracing::error!(depthmap = %ids, error = %e, "depth map failed");
                    "internal error (see the server log)".to_string()
                } else {
                    e.to_string()
                };
                st.db.set_depthmap(&ids, state::FAILED, Some(&msg), None)
            }
            Err(e) => {
                tracing::error!(depthmap = %ids, error = %e, "depth-map task panicked");
                st.db
                    .set_depthmap(&ids, state::FAILED, Some("internal error"), None)
            }
        };
        if let Err(e) = r {
            tracing::error!(error = %e, "db");
        }
    });
}

fn row(st: &AppState, id: &str) -> ApiResult<(Uuid, super::db::DepthmapRow)> {
    let id = parse_id(id)?;
    let row = st
        .db
        .depthmap(&id.to_string())?
        .ok_or_else(|| ApiError::NotFound(format!("no depth map {id}")))?;
    Ok((id, row))
}

/// Handler of `GET /v1/depthmaps/{id}`.
pub(crate) async fn get_depthmap(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
) -> ApiResult<Response> {
    let (id, row) = row(&st, &id)?;
    let done = row.state == state::DONE;
    let mut v = serde_json::to_value(row).map_err(ApiError::internal)?;
    if done {
        if let Some(o) = v.as_object_mut() {
            let files: serde_json::Map<String, serde_json::Value> = OUTPUT_FILES
                .iter()
                .map(|f| (f.to_string(), json!(format!("/v1/depthmaps/{id}/{f}"))))
                .collect();
            o.insert("files".into(), files.into());
        }
    }
    Ok(json_response(StatusCode::OK, v))
}

/// Handler of `GET /v1/depthmaps/{id}/{file}`.
pub(crate) async fn depthmap_file(
    State(st): State<AppState>,
    UrlPath((id, file)): UrlPath<(String, String)>,
) -> ApiResult<Response> {
    let (id, row) = row(&st, &id)?;
    let name = OUTPUT_FILES
        .iter()
        .copied()
        .find(|f| *f == file)
        .ok_or_else(|| {
            ApiError::NotFound(format!(
                "no file {file:?}; the outputs are {}",
                OUTPUT_FILES.join(", ")
            ))
        })?;
    if row.state != state::DONE {
        return Err(ApiError::Conflict(format!(
            "depth map {id} is {}; its files exist only when it is done",
            row.state
        )));
    }
    let p = st.path("depthmaps", &id, "").join(name);
    if !super::inside(&st.cfg.data_dir, &p) {
        return Err(ApiError::Internal(format!("bad output path for {id}")));
    }
    let bytes = match tokio::fs::read(&p).await {
        Ok(b) => b,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(ApiError::Internal(format!(
                "output {name} of depth map {id} is missing"
            )))
        }
        Err(e) => return Err(e.into()),
    };
    let ct = match name.rsplit('.').next() {
        Some("tif") => "image/tiff",
        Some("png") => "image/png",
        _ => "application/json",
    };
    let mut r = Response::new(Body::from(bytes));
    r.headers_mut()
        .insert(header::CONTENT_TYPE, HeaderValue::from_static(ct));
    Ok(r)
}

/// Handler of `DELETE /v1/depthmaps/{id}`.
pub(crate) async fn delete_depthmap(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
) -> ApiResult<Response> {
    let (id, row) = row(&st, &id)?;
    if row.state == state::QUEUED || row.state == state::RUNNING {
        return Err(ApiError::Conflict(format!(
            "depth map {id} is {}; delete it when it has finished",
            row.state
        )));
    }
    st.db.delete_depthmap(&id.to_string())?;
    let dir = st.path("depthmaps", &id, "");
    if dir.exists() {
        tokio::fs::remove_dir_all(&dir).await?;
    }
    Ok(StatusCode::NO_CONTENT.into_response())
}
