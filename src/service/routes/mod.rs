//! The HTTP routes: [`ROUTES`] lists every (method, path) and [`handler`] maps each to its handler, one
//! module per resource. Handlers validate their input at the edge (ids → UUIDs, numbers → finite values,
//! options → [`crate::localize::LocalizeParams`]) and hand CPU-heavy work to a worker.
//!
//! - [`health`]: `/healthz`, `/metrics`;
//! - [`calibrations`]: calibrating an uploaded bead stack, listing, reading and deleting calibrations;
//! - [`import`]: importing an existing profile directory;
//! - [`plots`]: a calibration's diagnostic figures;
//! - [`jobs`]: localising an uploaded movie in the background;
//! - [`results`]: a finished job's table (CSV/JSON/NDJSON, filtered by frame) and its rendering;
//! - [`postprocess`]: a finished job's table drift-corrected or blink-merged, as a new table;
//! - [`sessions`]: live sessions that localise batches of frames as they arrive;
//! - [`depthmaps`]: depth maps of extended scenes;
//! - [`design`]: the instrument-design sweep of the Cramér–Rao bound.

mod calibrations;
mod depthmaps;
mod design;
mod health;
mod import;
mod jobs;
mod plots;
mod postprocess;
mod results;
mod sessions;

use axum::routing::{delete, get, post, MethodRouter};

pub(crate) use sessions::close_session;

use super::error::ApiError;
use super::state::AppState;

/// Every route of the API as (HTTP method, axum path); the router is built from this list and the OpenAPI
/// document must list exactly these.
pub const ROUTES: &[(&str, &str)] = &[
    ("GET", "/healthz"),
    ("GET", "/metrics"),
    ("GET", "/v1/calibrations"),
    ("POST", "/v1/calibrations"),
    ("GET", "/v1/calibrations/{id}"),
    ("POST", "/v1/calibrations:import"),
    ("DELETE", "/v1/calibrations/{id}"),
    ("GET", "/v1/calibrations/{id}/plots/{file}"),
    ("GET", "/v1/jobs"),
    ("POST", "/v1/jobs"),
    ("GET", "/v1/jobs/{id}"),
    ("DELETE", "/v1/jobs/{id}"),
    ("GET", "/v1/jobs/{id}/localizations"),
    ("GET", "/v1/jobs/{id}/render.png"),
    ("POST", "/v1/jobs/{id}/drift"),
    ("POST", "/v1/jobs/{id}/merge"),
    ("POST", "/v1/sessions"),
    ("GET", "/v1/sessions/{id}"),
    ("DELETE", "/v1/sessions/{id}"),
    ("POST", "/v1/sessions/{id}/frames"),
    ("GET", "/v1/sessions/{id}/localizations"),
    ("POST", "/v1/depthmaps"),
    ("GET", "/v1/depthmaps/{id}"),
    ("DELETE", "/v1/depthmaps/{id}"),
    ("GET", "/v1/depthmaps/{id}/{file}"),
    ("POST", "/v1/design"),
];

/// The method router of one (method, path) of [`ROUTES`].
pub(crate) fn handler(method: &str, path: &str) -> Option<MethodRouter<AppState>> {
    Some(match (method, path) {
        ("GET", "/healthz") => get(health::healthz),
        ("GET", "/metrics") => get(health::metrics),
        ("GET", "/v1/calibrations") => get(calibrations::list_calibrations),
        ("POST", "/v1/calibrations") => post(calibrations::post_calibration),
        ("GET", "/v1/calibrations/{id}") => get(calibrations::get_calibration),
        ("POST", "/v1/calibrations:import") => post(import::import_calibration),
        ("DELETE", "/v1/calibrations/{id}") => delete(calibrations::delete_calibration),
        ("GET", "/v1/calibrations/{id}/plots/{file}") => get(plots::calibration_plot),
        ("GET", "/v1/jobs") => get(jobs::list_jobs),
        ("POST", "/v1/jobs") => post(jobs::post_job),
        ("GET", "/v1/jobs/{id}") => get(jobs::get_job),
        ("DELETE", "/v1/jobs/{id}") => delete(jobs::delete_job),
        ("GET", "/v1/jobs/{id}/localizations") => get(results::job_localizations),
        ("GET", "/v1/jobs/{id}/render.png") => get(results::job_render),
        ("POST", "/v1/jobs/{id}/drift") => post(postprocess::post_drift),
        ("POST", "/v1/jobs/{id}/merge") => post(postprocess::post_merge),
        ("POST", "/v1/sessions") => post(sessions::post_session),
        ("GET", "/v1/sessions/{id}") => get(sessions::get_session),
        ("DELETE", "/v1/sessions/{id}") => delete(sessions::delete_session),
        ("POST", "/v1/sessions/{id}/frames") => post(sessions::post_frames),
        ("GET", "/v1/sessions/{id}/localizations") => get(sessions::session_localizations),
        ("POST", "/v1/depthmaps") => post(depthmaps::post_depthmap),
        ("GET", "/v1/depthmaps/{id}") => get(depthmaps::get_depthmap),
        ("DELETE", "/v1/depthmaps/{id}") => delete(depthmaps::delete_depthmap),
        ("POST", "/v1/design") => post(design::post_design),
        ("GET", "/v1/depthmaps/{id}/{file}") => get(depthmaps::depthmap_file),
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
