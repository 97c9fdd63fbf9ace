//! `POST /v1/calibrations:import`: an existing profile directory uploaded as a tarball or as multipart file
//! fields, unpacked and validated in `tmp/` ([`crate::service::import`]) and moved into place as a `done`
//! calibration (201).

use std::sync::Arc;

use axum::extract::{FromRequest, Multipart, Query, Request, State};
use axum::http::StatusCode;
use axum::response::Response;
use serde::Deserialize;
use serde_json::json;
use uuid::Uuid;

use crate::service::db::state;
use crate::service::error::{poison, ApiError, ApiResult};
use crate::service::import::{known, unpack_profile, validate_profile_dir, PROFILE_FILES};
use crate::service::reply::json_response;
use crate::service::request::{content_type, query, save_body, Cleanup, FieldError, Form};
use crate::service::state::AppState;

/// Query of the import: the calibration's source name (default `import`).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct ImportQuery {
    name: Option<String>,
}

/// Handler of `POST /v1/calibrations:import`.
pub(crate) async fn import_calibration(
    State(st): State<AppState>,
    q: Result<Query<ImportQuery>, axum::extract::rejection::QueryRejection>,
    req: Request,
) -> ApiResult<Response> {
    let q = query(q)?;
    let name = q
        .name
        .map(|s| s.chars().take(200).collect::<String>())
        .or_else(|| Some("import".to_string()));
    let ct = content_type(req.headers());
    let limit = st.cfg.max_upload_bytes;
    let id = Uuid::new_v4();
    let dir = st.tmp_dir().join(format!("{id}.import"));
    std::fs::create_dir(&dir)?;
    let mut guard_dir = Cleanup(Some(dir.clone()));
    match ct.as_str() {
        "multipart/form-data" => {
            let mp = Multipart::from_request(req, &st).await;
            let mut seen: Vec<&'static str> = Vec::new();
            let mut form = Form::new(mp, limit)?;
            while let Some(f) = form.next().await? {
                let r: Result<(), FieldError> = async {
                    // The file name (without any directory a browser may send), else the field name.
                    let given = f
                        .file_name()
                        .map(|s| s.rsplit(['/', '\\']).next().unwrap_or("").to_string())
                        .filter(|s| !s.is_empty())
                        .unwrap_or_else(|| f.name.clone());
                    match known(&given) {
                        None => Err(ApiError::Unprocessable(format!(
                            "unexpected file {given:?}: a profile consists of {}",
                            PROFILE_FILES.join(", ")
                        ))
                        .into()),
                        Some(k) if seen.contains(&k) => {
                            Err(ApiError::Unprocessable(format!("file {k} given twice")).into())
                        }
                        Some(k) => {
                            seen.push(k);
                            f.save(&dir.join(k)).await.map_err(FieldError::Abort)?;
                            Ok(())
                        }
                    }
                }
                .await;
                form.record(r)?;
            }
            form.finish()?;
        }
        "application/x-tar"
        | "application/tar"
        | "application/gzip"
        | "application/x-gzip"
        | "application/x-compressed-tar"
        | "application/tar+gzip" => {
            let tar_path = st.tmp_dir().join(format!("{id}.import.tar"));
            let _guard_tar = Cleanup(Some(tar_path.clone()));
            save_body(req.into_body(), &tar_path, limit).await?;
            let d2 = dir.clone();
            // A compressed archive may declare far more than it holds: bound what it unpacks to.
            let unpacked = limit.min(st.cfg.max_decoded_bytes);
            st.on_worker(move || {
                let file = std::fs::File::open(&tar_path)?;
                unpack_profile(std::io::BufReader::new(file), &d2, unpacked as u64)
            })
            .await?;
        }
        "" => return Err(ApiError::UnsupportedMediaType(
            "missing Content-Type: use application/x-tar (optionally gzip) or multipart/form-data"
                .into(),
        )),
        other => {
            return Err(ApiError::UnsupportedMediaType(format!(
                "Content-Type {other} is not accepted: use application/x-tar (optionally gzip) or \
                 multipart/form-data"
            )))
        }
    }
    let d2 = dir.clone();
    let max_decoded = st.cfg.max_decoded_bytes;
    let profile = st
        .on_worker(move || validate_profile_dir(&d2, max_decoded))
        .await?;
    let summary = serde_json::to_string(&profile.summary).map_err(ApiError::internal)?;
    let dest = st.path("calibrations", &id, "");
    crate::util::rename_synced(&dir, &dest)?;
    guard_dir.0 = None;
    let ids = id.to_string();
    if let Err(e) = st
        .db
        .insert_done_calibration(&ids, name.as_deref(), &summary)
    {
        let _ = std::fs::remove_dir_all(&dest);
        return Err(e);
    }
    st.profiles
        .lock()
        .map_err(poison)?
        .insert(ids.clone(), Arc::new(profile));
    let summary_v: serde_json::Value =
        serde_json::from_str(&summary).map_err(ApiError::internal)?;
    Ok(json_response(
        StatusCode::CREATED,
        json!({"id": ids, "state": state::DONE, "status_url": format!("/v1/calibrations/{ids}"),
               "summary": summary_v}),
    ))
}
