//! `POST /v1/calibrations:import`: upload an existing profile directory (`calib/README.md`) as a tarball
//! (`application/x-tar`, optionally gzip-compressed) or as multipart file fields, validate it fully in a
//! temporary directory and move it into place as a `done` calibration.
//!
//! Safety rules for tarballs: only regular files whose name is one of [`PROFILE_FILES`] are accepted, either at
//! the top level or inside one common top-level directory (`demo/profile.json`); an absolute path, a `..`
//! component, deeper nesting, a symlink, hard link or device, an unknown or repeated file name, an entry
//! larger than the upload limit or a total unpacked size above it is refused (422, or 413 for sizes).
//! Nothing from the archive becomes a path: files are written under their names from [`PROFILE_FILES`].
//!
//! Validation: [`Profile::load`] (schema, PSF sizes, plane counts, channel maps), a [`Localizer`] built
//! from the profile with default options, and `fiducials.csv` parsed against the profile's planes.

use std::io::Read;
use std::path::{Component, Path, PathBuf};

use axum::body::Body;
use axum::extract::{FromRequest, Multipart, Query, Request, State};
use axum::http::StatusCode;
use axum::response::Response;
use futures_util::StreamExt;
use serde::Deserialize;
use serde_json::json;
use tokio::io::AsyncWriteExt;
use uuid::Uuid;

use super::db::state;
use super::{json_response, too_large, ApiError, ApiResult, AppState};
use crate::localize::{LocalizeParams, Localizer};
use crate::profile::{Profile, ProfileError};

/// The files of a profile directory; an import must contain each exactly once and nothing else.
pub const PROFILE_FILES: [&str; 7] = [
    "profile.json",
    "psf_focus_1.tif",
    "psf_focus_2.tif",
    "psf_stack_1.tif",
    "psf_stack_2.tif",
    "plane_maps.json",
    "fiducials.csv",
];

/// The entry of [`PROFILE_FILES`] equal to `name`.
fn known(name: &str) -> Option<&'static str> {
    PROFILE_FILES.iter().copied().find(|k| *k == name)
}

/// Removes a temporary file or directory when dropped unless disarmed.
struct Cleanup(Option<PathBuf>);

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
    let q = super::routes::query(q)?;
    let name = q
        .name
        .map(|s| s.chars().take(200).collect::<String>())
        .or_else(|| Some("import".to_string()));
    let ct = super::routes::content_type(req.headers());
    let limit = st.cfg.max_upload_bytes;
    let id = Uuid::new_v4();
    let dir = st.tmp_dir().join(format!("{id}.import"));
    std::fs::create_dir(&dir)?;
    let mut guard_dir = Cleanup(Some(dir.clone()));
    match ct.as_str() {
        "multipart/form-data" => {
            let mut mp = Multipart::from_request(req, &st)
                .await
                .map_err(super::routes::mp_rejection)?;
            let mut seen: Vec<&'static str> = Vec::new();
            // The first problem; the rest of the body is still read so that clients that send the whole
            // body before reading the response see it.
            let mut problem: Option<ApiError> = None;
            while let Some(f) = mp
                .next_field()
                .await
                .map_err(|e| super::routes::mp_err(e, limit))?
            {
                if problem.is_some() {
                    super::routes::drain_field(f, limit).await?;
                    continue;
                }
                // The file name (without any directory a browser may send), else the field name.
                let given = f
                    .file_name()
                    .map(|s| s.rsplit(['/', '\\']).next().unwrap_or("").to_string())
                    .filter(|s| !s.is_empty())
                    .or_else(|| f.name().map(str::to_string))
                    .unwrap_or_default();
                match known(&given) {
                    None => {
                        problem = Some(ApiError::Unprocessable(format!(
                            "unexpected file {given:?}: a profile consists of {}",
                            PROFILE_FILES.join(", ")
                        )))
                    }
                    Some(k) if seen.contains(&k) => {
                        problem = Some(ApiError::Unprocessable(format!("file {k} given twice")))
                    }
                    Some(k) => {
                        seen.push(k);
                        super::routes::save_field(f, &dir.join(k), limit).await?;
                        continue;
                    }
                }
                super::routes::drain_field(f, limit).await?;
            }
            if let Some(e) = problem {
                return Err(e);
            }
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
            let permit = st
                .sem
                .clone()
                .acquire_owned()
                .await
                .map_err(ApiError::internal)?;
            let d2 = dir.clone();
            tokio::task::spawn_blocking(move || -> ApiResult<()> {
                let _permit = permit;
                let file = std::fs::File::open(&tar_path)?;
                unpack_profile(std::io::BufReader::new(file), &d2, limit as u64)
            })
            .await??;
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
    let permit = st
        .sem
        .clone()
        .acquire_owned()
        .await
        .map_err(ApiError::internal)?;
    let d2 = dir.clone();
    let profile = tokio::task::spawn_blocking(move || -> ApiResult<Profile> {
        let _permit = permit;
        validate_profile_dir(&d2)
    })
    .await??;
    let summary = serde_json::to_string(&profile.summary).map_err(ApiError::internal)?;
    let dest = st.path("calibrations", &id, "");
    std::fs::rename(&dir, &dest)?;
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
        .map_err(super::poison)?
        .insert(ids.clone(), std::sync::Arc::new(profile));
    let summary_v: serde_json::Value =
        serde_json::from_str(&summary).map_err(ApiError::internal)?;
    Ok(json_response(
        StatusCode::CREATED,
        json!({"id": ids, "state": state::DONE, "status_url": format!("/v1/calibrations/{ids}"),
               "summary": summary_v}),
    ))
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

fn bad_tar(e: impl std::fmt::Display) -> ApiError {
    ApiError::Unprocessable(format!("malformed tar archive: {e}"))
}

/// Unpack a (possibly gzip-compressed) tar of a profile directory into `dir` with the rules of the module
/// documentation; `limit` bounds each entry and the total unpacked size (bytes).
///
/// # Errors
/// 422 for a malformed or unsafe archive, 413 for oversized content, 500 for local I/O failures.
pub fn unpack_profile<R: std::io::BufRead>(
    mut r: R,
    dir: &Path,
    limit: u64,
) -> Result<(), ApiError> {
    let gz = r.fill_buf()?.starts_with(&[0x1f, 0x8b]);
    let reader: Box<dyn Read> = if gz {
        Box::new(flate2::bufread::MultiGzDecoder::new(r))
    } else {
        Box::new(r)
    };
    let mut ar = tar::Archive::new(reader);
    let mut prefix: Option<Option<String>> = None;
    let mut seen: Vec<&'static str> = Vec::new();
    let mut total = 0u64;
    for e in ar.entries().map_err(bad_tar)? {
        let mut e = e.map_err(bad_tar)?;
        let et = e.header().entry_type();
        if et.is_pax_global_extensions() {
            continue;
        }
        let raw = e.path().map_err(bad_tar)?.into_owned();
        let shown = raw.display().to_string();
        let mut parts: Vec<String> = Vec::new();
        for c in raw.components() {
            match c {
                Component::Normal(s) => parts.push(s.to_string_lossy().into_owned()),
                Component::CurDir => {}
                Component::ParentDir | Component::RootDir | Component::Prefix(_) => {
                    return Err(ApiError::Unprocessable(format!(
                        "tar entry {shown:?}: absolute paths and '..' are not allowed"
                    )))
                }
            }
        }
        if et.is_dir() {
            if parts.len() > 1 {
                return Err(ApiError::Unprocessable(format!(
                    "tar entry {shown:?}: a profile has at most one directory level"
                )));
            }
            continue;
        }
        if !(et.is_file() || et.is_contiguous()) {
            return Err(ApiError::Unprocessable(format!(
                "tar entry {shown:?}: only regular files are allowed (no symlinks, links or devices)"
            )));
        }
        let (pre, name) = match parts.as_slice() {
            [n] => (None, n.clone()),
            [d, n] => (Some(d.clone()), n.clone()),
            _ => {
                return Err(ApiError::Unprocessable(format!(
                    "tar entry {shown:?}: expected the profile's files at the top level or in one directory"
                )))
            }
        };
        match &prefix {
            None => prefix = Some(pre),
            Some(p) if *p == pre => {}
            Some(_) => {
                return Err(ApiError::Unprocessable(format!(
                    "tar entry {shown:?}: all files must be in the same directory"
                )))
            }
        }
        let Some(k) = known(&name) else {
            return Err(ApiError::Unprocessable(format!(
                "tar entry {shown:?}: unexpected file; a profile consists of {}",
                PROFILE_FILES.join(", ")
            )));
        };
        if seen.contains(&k) {
            return Err(ApiError::Unprocessable(format!(
                "tar entry {shown:?}: {k} appears twice"
            )));
        }
        seen.push(k);
        let size = e.header().size().map_err(bad_tar)?;
        if size > limit || total + size > limit {
            return Err(ApiError::PayloadTooLarge(format!(
                "tar entry {shown:?} ({size} bytes) exceeds the unpacked size limit of {limit} bytes"
            )));
        }
        let out = dir.join(k);
        let mut f = std::fs::File::create(&out)?;
        let n = std::io::copy(&mut (&mut e).take(size), &mut f).map_err(bad_tar)?;
        if n != size {
            return Err(bad_tar(format!(
                "entry {shown:?} is truncated ({n} of {size} bytes)"
            )));
        }
        f.sync_all()?;
        total += size;
    }
    if seen.is_empty() {
        return Err(ApiError::Unprocessable(
            "the tar archive holds no profile files".into(),
        ));
    }
    Ok(())
}

/// Check that `dir` holds a complete, usable profile: every file of [`PROFILE_FILES`], loadable by
/// [`Profile::load`], a localiser can be built from it, and `fiducials.csv` parses and fits its planes.
///
/// # Errors
/// [`ApiError::Unprocessable`] naming the first problem (paths shown relative to the profile).
pub fn validate_profile_dir(dir: &Path) -> Result<Profile, ApiError> {
    let missing: Vec<&str> = PROFILE_FILES
        .iter()
        .copied()
        .filter(|f| !dir.join(f).is_file())
        .collect();
    if !missing.is_empty() {
        return Err(ApiError::Unprocessable(format!(
            "the profile is incomplete: missing {}",
            missing.join(", ")
        )));
    }
    let strip = |s: String| {
        s.replace(&format!("{}/", dir.display()), "")
            .replace(&dir.display().to_string(), "profile")
    };
    let profile = Profile::load(dir).map_err(|e| match e {
        ProfileError::Io { source, .. } if source.kind() != std::io::ErrorKind::InvalidData => {
            ApiError::internal(source)
        }
        e => ApiError::Unprocessable(format!("invalid profile: {}", strip(e.to_string()))),
    })?;
    Localizer::new(&profile, &LocalizeParams::default()).map_err(|e| {
        ApiError::Unprocessable(format!(
            "the profile cannot be used for localisation: {}",
            strip(e.to_string())
        ))
    })?;
    let rows = crate::analysis::calibration_plots::read_fiducials(&dir.join("fiducials.csv"))
        .map_err(|e| ApiError::Unprocessable(strip(e.to_string())))?;
    if let Some(r) = rows.iter().find(|r| r.plane >= profile.z_nm.len()) {
        return Err(ApiError::Unprocessable(format!(
            "fiducials.csv: plane {} out of range (the profile has {} planes)",
            r.plane,
            profile.z_nm.len()
        )));
    }
    Ok(profile)
}
