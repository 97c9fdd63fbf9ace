//! Live sessions: `POST /v1/sessions` keeps a localiser for a done calibration in memory; batches of frames
//! posted to it (TIFF or raw u16) are localised at once and answered with their rows, frame numbers
//! continuing across batches; `DELETE` closes it and stores its table as a job result.
//!
//! Bounds: at most `max_sessions` are open (429 beyond); one idle for `session_idle` is closed as if
//! deleted; at most `max_session_uploads` batches are received or localised at once (429 with
//! `Retry-After` beyond, before the body is read), each body at most the decoded-bytes budget.

use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex};

use std::time::Instant;

use axum::body::{Body, Bytes};
use axum::extract::rejection::{BytesRejection, QueryRejection};
use axum::extract::{Path as UrlPath, Query, State};
use axum::http::{header, HeaderMap, StatusCode};
use axum::response::Response;
use ndarray::Array2;
use rayon::prelude::*;
use serde::Deserialize;
use serde_json::json;
use uuid::Uuid;

use super::calibrations::done_calibration;
use crate::io::table::TableWriter;
use crate::io::table::{Localization, TableFormat};
use crate::localize::{LocalizeParams, Localizer};
use crate::service::db::{state, NewJob};
use crate::service::error::{poison, ApiError, ApiResult};
use crate::service::frames::{decode_frame_batch, BatchLimits};
use crate::service::reply::{json_response, typed};
use crate::service::request::{
    body_bytes, content_type, dim, drain_body, parse_id, query, read_body, table_format,
    SessionOptions,
};
use crate::service::state::{AppState, Session};
use crate::service::workers;

/// Body of `POST /v1/sessions`.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct SessionRequest {
    calibration_id: String,
    #[serde(default)]
    options: SessionOptions,
}

/// `POST /v1/sessions` (JSON `{calibration_id, options}`): builds the localiser and answers 201 with the
/// session's id and frame size.
pub(crate) async fn post_session(
    State(st): State<AppState>,
    headers: HeaderMap,
    body: Result<Bytes, BytesRejection>,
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
    tokio::task::spawn_blocking(move || st2.expire_sessions()).await??;
    let slot =
        st.session_slots
            .clone()
            .try_acquire_owned()
            .map_err(|_| ApiError::TooManyRequests {
                msg: format!(
                "{} live sessions are open; close one (DELETE /v1/sessions/{{id}}) or retry later",
                st.cfg.max_sessions
            ),
                retry_after_s: 5,
            })?;
    let st2 = st.clone();
    let p2 = params.clone();
    // Building the localiser is CPU work (the spline PSF's tables): it waits for a worker like a batch.
    let session = st
        .on_worker(move || -> ApiResult<Session> {
            let profile = st2.profile(&cal)?;
            let loc = Localizer::new(&profile, &p2)
                .map_err(|e| ApiError::Unprocessable(e.to_string()))?;
            let scratch = vec![Mutex::new(loc.scratch().map_err(ApiError::internal)?)];
            Ok(Session {
                loc,
                scratch,
                rows: Vec::new(),
                frames: 0,
                calibration_id: cal,
                params: p2,
                last_used: Instant::now(),
                _slot: slot,
            })
        })
        .await?;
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

/// The open session with path id `id`: 404 if unknown, 409 if it is closed or failed.
fn open_session(st: &AppState, id: &str) -> ApiResult<(Uuid, Arc<Mutex<Session>>)> {
    let id = parse_id(id)?;
    let ids = id.to_string();
    if let Some(s) = st.sessions.lock().map_err(poison)?.get(&ids) {
        if let Ok(mut g) = s.try_lock() {
            g.last_used = Instant::now();
        }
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

/// Query of a raw batch: frame width, height (px) and count.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct RawQuery {
    width: Option<String>,
    height: Option<String>,
    count: Option<String>,
}

fn decode_frames(
    ct: &str,
    q: &RawQuery,
    body: &[u8],
    limits: BatchLimits,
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

/// What a batch needs once admitted: the session, the query, the content type, the decoding limits and
/// its place among `max_session_uploads`.
type Admitted = (
    Uuid,
    Arc<Mutex<Session>>,
    RawQuery,
    String,
    BatchLimits,
    tokio::sync::OwnedSemaphorePermit,
);

/// Admit a batch before its body is read: an open session, a valid query and content type, and a free
/// place among `max_session_uploads` (429 with `Retry-After: 1` otherwise).
fn admit_batch(
    st: &AppState,
    id: &str,
    q: Result<Query<RawQuery>, QueryRejection>,
    headers: &HeaderMap,
) -> ApiResult<Admitted> {
    let (id, session) = open_session(st, id)?;
    let q = query(q)?;
    let ct = content_type(headers);
    // The frame size is the session's, checked on the worker with the session locked (a batch of the
    // same session may be running: no lock is taken on the async runtime).
    let limits = BatchLimits {
        read: st.cfg.limits,
        frame_size: None,
        max_decoded_bytes: st.cfg.max_decoded_bytes,
    };
    if !matches!(
        ct.as_str(),
        "image/tiff" | "image/tif" | "application/octet-stream"
    ) {
        decode_frames(&ct, &q, &[], limits)?;
    }
    let upload =
        st.upload_slots
            .clone()
            .try_acquire_owned()
            .map_err(|_| ApiError::TooManyRequests {
                msg: format!(
                    "{} session batches are already being received or localised; retry shortly",
                    st.cfg.max_session_uploads
                ),
                retry_after_s: 1,
            })?;
    Ok((id, session, q, ct, limits, upload))
}

/// `POST /v1/sessions/{id}/frames`: localise a batch (TIFF, or raw u16 with `?width=&height=&count=`) and
/// answer its rows as JSON, or NDJSON with `Accept: application/x-ndjson`.
pub(crate) async fn post_frames(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
    q: Result<Query<RawQuery>, QueryRejection>,
    headers: HeaderMap,
    body: Body,
) -> ApiResult<Response> {
    let (id, session, q, ct, mut limits, upload) = match admit_batch(&st, &id, q, &headers) {
        Ok(a) => a,
        Err(e) => {
            // Read and drop the body before answering (nothing is kept): clients that send the whole body
            // before reading the reply would otherwise see a reset connection.
            drain_body(body, st.cfg.max_upload_bytes).await;
            return Err(e);
        }
    };
    let limit = st.cfg.max_upload_bytes.min(st.cfg.max_decoded_bytes);
    let body = read_body(body, limit).await?;
    let nd = wants_ndjson(&headers);
    let st2 = st.clone();
    let out = st
        .on_worker(move || {
            let _upload = upload;
            let mut s = session.lock().map_err(poison)?;
            limits.frame_size = Some(s.loc.frame_size());
            let frames = decode_frames(&ct, &q, &body, limits)?;
            drop(body);
            let batch = localize_batch(&mut s, &frames, st2.cfg.limits.max_frames)?;
            let first = s.frames;
            s.frames += frames.len() as u32;
            let first_id = s.rows.len() as u64 + 1;
            st2.metrics
                .frames
                .fetch_add(frames.len() as u64, Ordering::Relaxed);
            st2.metrics
                .localizations
                .fetch_add(batch.len() as u64, Ordering::Relaxed);
            let format = if nd {
                TableFormat::Ndjson
            } else {
                TableFormat::Json
            };
            let mut buf = Vec::new();
            let mut w = TableWriter::new(&mut buf, format)?;
            for (i, l) in batch.iter().enumerate() {
                w.write_row(l, first_id + i as u64)?;
            }
            w.finish(
                &json!({"session_id": id.to_string(), "first_frame": first, "frames": frames.len(),
                              "frames_total": s.frames, "frame_numbering": "0-based"}),
            )?;
            s.rows.extend(batch);
            s.last_used = Instant::now();
            st2.db.set_session(
                &id.to_string(),
                state::OPEN,
                s.frames as i64,
                s.rows.len() as i64,
                None,
            )?;
            Ok(buf)
        })
        .await?;
    Ok(typed(
        if nd {
            "application/x-ndjson"
        } else {
            "application/json"
        },
        out,
    ))
}

/// Localise a batch of frames that continue the session's frames: checks their size and the frame limit,
/// then runs them in parallel on the rayon pool (like `ckm localize`), each thread with its own scratch
/// (kept in the session for the next batch); rows in frame order.
fn localize_batch(
    s: &mut Session,
    frames: &[Array2<f32>],
    max_frames: usize,
) -> ApiResult<Vec<Localization>> {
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
    if s.frames as usize + frames.len() > max_frames {
        return Err(ApiError::Unprocessable(
            "the session has reached the frame limit".into(),
        ));
    }
    let first = s.frames;
    let want = rayon::current_num_threads().max(1).min(frames.len());
    while s.scratch.len() < want {
        s.scratch
            .push(Mutex::new(s.loc.scratch().map_err(ApiError::internal)?));
    }
    let (loc, pool) = (&s.loc, &s.scratch);
    let per_frame: Vec<ApiResult<Vec<Localization>>> = frames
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
    Ok(batch)
}

/// Query of a session's table: rows from frame `since_frame` (0-based) on, in `format` (default JSON).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct SinceQuery {
    since_frame: Option<String>,
    format: Option<String>,
}

/// `GET /v1/sessions/{id}/localizations?since_frame=&format=`: the session's table so far.
pub(crate) async fn session_localizations(
    State(st): State<AppState>,
    UrlPath(id): UrlPath<String>,
    q: Result<Query<SinceQuery>, QueryRejection>,
) -> ApiResult<Response> {
    let (id, session) = open_session(&st, &id)?;
    let q = query(q)?;
    let since = dim("since_frame", q.since_frame.as_deref())?.unwrap_or(0);
    let format = table_format(q.format.as_deref().or(Some("json")))?;
    let out = tokio::task::spawn_blocking(move || -> ApiResult<Vec<u8>> {
        let s = session.lock().map_err(poison)?;
        let mut buf = Vec::new();
        let mut w = TableWriter::new(&mut buf, format)?;
        for (i, l) in s.rows.iter().enumerate() {
            if l.frame as usize >= since {
                w.write_row(l, i as u64 + 1)?;
            }
        }
        w.finish(
            &json!({"session_id": id.to_string(), "since_frame": since, "frames_total": s.frames}),
        )?;
        Ok(buf)
    })
    .await??;
    Ok(typed(format.mime_type(), out))
}

/// `GET /v1/sessions/{id}`: the session's row (state, frames, localisations, job once closed).
pub(crate) async fn get_session(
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

/// `DELETE /v1/sessions/{id}`: closes the session; its table becomes a `done` job of kind `session`.
pub(crate) async fn delete_session(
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
    let st2 = st.clone();
    let v = tokio::task::spawn_blocking(move || close_session(&st2, id, &session)).await??;
    Ok(json_response(StatusCode::OK, v))
}

/// Close a session already removed from the open ones: write its table as a `done` job of kind
/// `session` and mark the session closed; returns the reply of `DELETE /v1/sessions/{id}`. Blocking.
pub(crate) fn close_session(
    st: &AppState,
    id: Uuid,
    session: &Arc<Mutex<Session>>,
) -> ApiResult<serde_json::Value> {
    let ids = id.to_string();
    let job = Uuid::new_v4();
    let s = session.lock().map_err(poison)?;
    workers::save_session_table(st, &job, &s)?;
    let pj = serde_json::to_string(&json!({"localize": s.params, "session_id": ids}))
        .map_err(ApiError::internal)?;
    let (frames, n, cal) = (s.frames, s.rows.len(), s.calibration_id);
    drop(s);
    let jobs = job.to_string();
    st.db.insert_job(&NewJob {
        id: &jobs,
        kind: "session",
        calibration_id: &cal.to_string(),
        state: state::DONE,
        frames_total: frames as i64,
        localizations: n as i64,
        params_json: &pj,
    })?;
    st.db
        .set_session(&ids, state::CLOSED, frames as i64, n as i64, Some(&jobs))?;
    Ok(
        json!({"id": ids, "state": state::CLOSED, "job_id": jobs, "frames": frames, "localizations": n,
               "localizations_url": format!("/v1/jobs/{jobs}/localizations")}),
    )
}
