//! Instrument design (`POST /v1/design`): the sweep of `ckm design` ([`crate::instrument::design::sweep`])
//! for a JSON request, answered with the same document as `ckm design --json`
//! (`{"conditions", "grid", "optimum"}`).
//!
//! The request names the grid and conditions with the CLI's option names (`alpha_waves`, `separation_nm`
//! as arrays, `z_min_nm`, …) and optionally an inline `setup` object (default: the built-in thesis
//! instrument). The sweep runs on a worker thread behind the worker semaphore, like every CPU-heavy route;
//! grids are limited to [`MAX_POINTS`] designs and [`MAX_DEPTHS`] depths so that a request stays within the
//! request timeout.

use std::sync::atomic::Ordering;

use axum::body::Bytes;
use axum::extract::rejection::BytesRejection;
use axum::extract::State;
use axum::http::{HeaderMap, StatusCode};
use axum::response::Response;
use serde::Deserialize;

use crate::instrument::crlb::PixelNoise;
use crate::instrument::design::{sweep, Aperture, DesignParams};
use crate::instrument::setup::Setup;
use crate::instrument::simulate::pupil_from_setup;
use crate::service::error::{ApiError, ApiResult};
use crate::service::reply::json_response;
use crate::service::request::{body_bytes, content_type};
use crate::service::state::AppState;

/// Most (α, δ) designs one request may ask for.
pub const MAX_POINTS: usize = 400;
/// Most depths one request may ask for.
pub const MAX_DEPTHS: usize = 2001;

fn default_alphas() -> Vec<f64> {
    (1..=10).map(f64::from).collect()
}
fn default_separations() -> Vec<f64> {
    (0..20).map(|i| 1000.0 * i as f64).collect()
}
fn default_z_min() -> f64 {
    -10000.0
}
fn default_z_max() -> f64 {
    10000.0
}
fn default_z_step() -> f64 {
    500.0
}
fn default_photons() -> f64 {
    4000.0
}
fn default_background() -> f64 {
    5.0
}
fn default_aperture() -> String {
    "clear".into()
}
fn default_shift() -> f64 {
    0.52
}
fn default_angle() -> f64 {
    45.0
}
fn default_limit() -> f64 {
    150.0
}

/// Body of `POST /v1/design` (defaults as `ckm design`).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct DesignRequest {
    #[serde(default)]
    setup: Option<serde_json::Value>,
    #[serde(default = "default_alphas")]
    alpha_waves: Vec<f64>,
    #[serde(default = "default_separations")]
    separation_nm: Vec<f64>,
    #[serde(default = "default_z_min")]
    z_min_nm: f64,
    #[serde(default = "default_z_max")]
    z_max_nm: f64,
    #[serde(default = "default_z_step")]
    z_step_nm: f64,
    #[serde(default = "default_photons")]
    photons: f64,
    #[serde(default = "default_background")]
    background: f64,
    #[serde(default = "default_aperture")]
    aperture: String,
    #[serde(default = "default_shift")]
    aperture_shift: f64,
    #[serde(default = "default_angle")]
    aperture_shift_angle_deg: f64,
    #[serde(default = "default_limit")]
    sigma_z_limit_nm: f64,
    #[serde(default)]
    roi_px: Option<usize>,
    #[serde(default)]
    poisson_only: bool,
}

impl DesignRequest {
    /// The setup's pupil and the sweep's parameters; 422 for an invalid setup, aperture or grid size.
    fn into_params(self) -> ApiResult<(crate::instrument::psf::PupilParams, DesignParams)> {
        let bad = |m: String| Err(ApiError::Unprocessable(m));
        let setup = match self.setup {
            None => Setup::demo(),
            Some(v) => Setup::from_json_str(&v.to_string())
                .map_err(|e| ApiError::Unprocessable(format!("setup: {e}")))?,
        };
        let aperture = match self.aperture.as_str() {
            "clear" => Aperture::Clear,
            "shifted" => Aperture::Shifted {
                shift: self.aperture_shift,
                angle_rad: self.aperture_shift_angle_deg.to_radians(),
            },
            other => {
                return bad(format!(
                    "aperture: expected clear or shifted, got {other:?}"
                ))
            }
        };
        let n = self.alpha_waves.len() * self.separation_nm.len();
        if n > MAX_POINTS {
            return bad(format!(
                "{n} designs (alpha_waves × separation_nm) exceed the limit of {MAX_POINTS}"
            ));
        }
        let depths = (self.z_max_nm - self.z_min_nm) / self.z_step_nm;
        if depths.is_finite() && depths + 1.0 > MAX_DEPTHS as f64 + 1e-9 {
            return bad(format!(
                "{:.0} depths (z_min_nm … z_max_nm in steps of z_step_nm) exceed the limit of {MAX_DEPTHS}",
                depths.floor() + 1.0
            ));
        }
        let noise = if self.poisson_only {
            PixelNoise::POISSON
        } else {
            PixelNoise::from_camera(&setup.camera)
        };
        let params = DesignParams {
            alphas_waves: self.alpha_waves,
            separations_nm: self.separation_nm,
            aperture,
            pixel_nm: setup.pixel_size_nm,
            photons: self.photons,
            background: self.background,
            z_min_nm: self.z_min_nm,
            z_max_nm: self.z_max_nm,
            z_step_nm: self.z_step_nm,
            roi_px: self.roi_px,
            noise,
            sigma_z_limit_nm: self.sigma_z_limit_nm,
        };
        Ok((pupil_from_setup(&setup), params))
    }
}

/// Handler of `POST /v1/design`: 200 with the sweep's document; 400 for a malformed body, 415 without JSON,
/// 422 for invalid values (the library's message), 503 while shutting down.
pub(crate) async fn post_design(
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
    let req: DesignRequest = serde_json::from_slice(&body)
        .map_err(|e| ApiError::BadRequest(format!("request body: {e}")))?;
    let (pupil, params) = req.into_params()?;
    let permit = st
        .sem
        .clone()
        .acquire_owned()
        .await
        .map_err(|_| ApiError::Unavailable("the server is shutting down".into()))?;
    st.metrics.busy_workers.fetch_add(1, Ordering::Relaxed);
    let res = tokio::task::spawn_blocking(move || sweep(&pupil, &params)).await;
    st.metrics.busy_workers.fetch_sub(1, Ordering::Relaxed);
    drop(permit);
    let report = res?.map_err(|e| ApiError::Unprocessable(e.to_string()))?;
    let doc = serde_json::to_value(report.summary()).map_err(ApiError::internal)?;
    Ok(json_response(StatusCode::OK, doc))
}
