//! Depth maps of extended scenes (`POST /v1/depthmaps`): one biplane frame + a calibration → the outputs of
//! `ckm depthmap`, computed as a background job.
//!
//! - `POST /v1/depthmaps` (multipart, like `POST /v1/jobs`): `calibration_id`, `frame` (TIFF; page `page`,
//!   1-based, default 1) and the options of `ckm depthmap` (`z_min_nm`, `z_max_nm`, `z_step_nm`, `sigma_px`,
//!   `nsr` = number | `auto` | `auto*C`, `guided_radius_px`, `guided_eps`, `response_correction` = true |
//!   false, `intensity` = fused | in-focus, `adaptive_smoothing` = true | false, default true,
//!   `aligned_sigma_px` = px, 0 = off, default 10). The frame is decoded with the server's read limits and
//!   checked against the calibration (frame size, sweep range, parameters) before anything is queued, so
//!   bad requests get 4xx at once; then `202` with the id.
//! - The sweep runs on a worker behind the worker semaphore ([`crate::depthmap::output::run`], the same
//!   code as the CLI); the five outputs ([`OUTPUT_FILES`]) are written into `tmp/<id>.depthmap/` and the
//!   directory is renamed to `depthmaps/<id>/`; the row becomes `done` (with the summary) only after.
//! - `GET /v1/depthmaps/{id}`: the row (state, error, options, summary, file URLs when done).
//! - `GET /v1/depthmaps/{id}/{file}`: one output (`depth.tif`, `intensity.tif`, `confidence.tif`,
//!   `preview.png`, `summary.json`), byte-identical to what `ckm depthmap` writes (409 until done).
//! - `DELETE /v1/depthmaps/{id}`: removes a finished depth map and its files (409 while queued/running).
//!
//! A restart marks queued/running depth maps `failed` ("interrupted"), like jobs.

use std::sync::Arc;

use axum::extract::multipart::MultipartRejection;
use axum::extract::{Multipart, Path as UrlPath, State};
use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use ndarray::Array2;
use serde_json::json;
use uuid::Uuid;

use super::calibrations::done_calibration;
use crate::depthmap::output::{self, DepthIoError, DepthOptions, OUTPUT_FILES};
use crate::depthmap::{DepthCalibration, GuidedParams};
use crate::io::tiff::FrameReader;
use crate::profile::Profile;
use crate::service::db::{state, DepthmapRow};
use crate::service::error::{ApiError, ApiResult};
use crate::service::reply::{json_response, typed};
use crate::service::request::{parse_id, Cleanup, FieldError, Form};
use crate::service::state::AppState;
use crate::service::workers;

const FIELDS: &str = "frame, calibration_id, page, z_min_nm, z_max_nm, z_step_nm, sigma_px, nsr, \
    guided_radius_px, guided_eps, response_correction, intensity, adaptive_smoothing, aligned_sigma_px";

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
    let limit = st.cfg.max_upload_bytes;
    let id = Uuid::new_v4();
    let tmp_path = st.tmp_dir().join(format!("{id}.upload"));
    let mut tmp = Cleanup(None);
    let mut cal = None;
    let mut page = 1usize;
    let mut opts = DepthOptions::default();
    let (mut radius, mut eps) = (0usize, 0.01f64);
    let mut form = Form::new(mp, limit)?;
    while let Some(f) = form.next().await? {
        let r: Result<(), FieldError> = async {
            match f.name.as_str() {
                "frame" => {
                    if tmp.0.is_some() {
                        return Err(ApiError::BadRequest("field frame given twice".into()).into());
                    }
                    tmp.0 = Some(tmp_path.clone());
                    f.save(&tmp_path).await?;
                }
                "calibration_id" => cal = Some(f.text().await?),
                "page" => page = f.integer().await?,
                "z_min_nm" => opts.z_min_nm = Some(f.number().await?),
                "z_max_nm" => opts.z_max_nm = Some(f.number().await?),
                "z_step_nm" => opts.z_step_nm = Some(f.number().await?),
                "sigma_px" => opts.sigma_px = f.number().await?,
                "nsr" => {
                    let t = f.text().await?;
                    opts.nsr = output::parse_nsr(&t).map_err(|e| {
                        // A number out of range is invalid content (422); text that is no number, 400.
                        let numeric = t.trim().trim_start_matches("auto*").trim().parse::<f64>();
                        if numeric.is_ok_and(f64::is_finite) {
                            ApiError::Unprocessable(format!("nsr: {e}"))
                        } else {
                            ApiError::BadRequest(format!("nsr: {e}"))
                        }
                    })?
                }
                "guided_radius_px" => radius = f.integer().await?,
                "guided_eps" => eps = f.number().await?,
                "response_correction" => opts.response_correction = f.boolean().await?,
                "adaptive_smoothing" => opts.adaptive_smoothing = f.boolean().await?,
                "aligned_sigma_px" => opts.aligned_sigma_px = f.number().await?,
                "intensity" => {
                    opts.intensity = output::parse_intensity(&f.text().await?)
                        .map_err(|e| ApiError::BadRequest(format!("intensity: {e}")))?
                }
                other => {
                    return Err(ApiError::BadRequest(format!(
                        "unknown field {other:?} (expected {FIELDS})"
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
    let slot = st.reserve_queue()?;
    let st2 = st.clone();
    let o2 = opts.clone();
    let (profile, dcal, frame) = tokio::task::spawn_blocking(
        move || -> ApiResult<(Arc<Profile>, DepthCalibration, Array2<f32>)> {
            let profile = st2.profile(&cal)?;
            // Pages larger than the calibration's frames are refused from their headers, undecoded.
            let (fw, fh) = profile.frame_size_px;
            let mut limits = st2.cfg.limits;
            limits.max_width = limits.max_width.min(fw);
            limits.max_height = limits.max_height.min(fh);
            let frame = read_page(&tmp_path, page, limits)?;
            output::check_frame(&profile, frame.view())?;
            let dcal = DepthCalibration::from_profile(&profile).map_err(|e| {
                ApiError::Unprocessable(format!(
                    "calibration {cal} cannot be used for depth maps: {e}"
                ))
            })?;
            output::precheck(&dcal, &o2.params(&profile)).map_err(DepthIoError::from)?;
            Ok((profile, dcal, frame))
        },
    )
    .await??;
    drop(tmp);
    let ids = id.to_string();
    let params = opts.params(&profile);
    let pj = serde_json::to_string(&json!({"depthmap": params, "page": page}))
        .map_err(ApiError::internal)?;
    slot.commit(|| {
        done_calibration(&st, &cal.to_string())?;
        st.db.insert_depthmap(&ids, &cal.to_string(), &pj)
    })?;
    workers::spawn_depthmap(st.clone(), id, profile, dcal, frame, opts);
    Ok(json_response(
        StatusCode::ACCEPTED,
        json!({"id": ids, "state": state::QUEUED, "status_url": format!("/v1/depthmaps/{ids}")}),
    ))
}

/// The depth map with path id `id` (400 if malformed, 404 if unknown).
fn row(st: &AppState, id: &str) -> ApiResult<(Uuid, DepthmapRow)> {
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
    if !st.inside_data(&p) {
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
    Ok(typed(ct, bytes))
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
