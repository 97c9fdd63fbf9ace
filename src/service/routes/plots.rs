//! `GET /v1/calibrations/{id}/plots/{name}.png`: the diagnostic figures of `ckm calibration plots`
//! ([`crate::analysis::calibration_plots`]), rendered on a worker the first time any of them is asked for and cached
//! as `calibrations/<id>/plots/<name>.png` (each written to a temporary file and renamed).

use axum::extract::{Path as UrlPath, State};
use axum::response::Response;

use crate::analysis::calibration_plots::{calibration_figures, read_fiducials, CALIBRATION_PLOTS};
use crate::io::plot::DEFAULT_SIZE_PX;
use crate::service::db::state;
use crate::service::error::{ApiError, ApiResult};
use crate::service::reply::typed;
use crate::service::request::parse_id;
use crate::service::state::AppState;

/// Handler of `GET /v1/calibrations/{id}/plots/{file}` (`file` = a name of [`CALIBRATION_PLOTS`] + `.png`).
pub(crate) async fn calibration_plot(
    State(st): State<AppState>,
    UrlPath((id, file)): UrlPath<(String, String)>,
) -> ApiResult<Response> {
    let id = parse_id(&id)?;
    let name = file
        .strip_suffix(".png")
        .and_then(|n| CALIBRATION_PLOTS.iter().copied().find(|k| *k == n))
        .ok_or_else(|| {
            ApiError::NotFound(format!(
                "no plot {file:?}; the plots are {}",
                CALIBRATION_PLOTS.map(|n| format!("{n}.png")).join(", ")
            ))
        })?;
    let row = st
        .db
        .calibration(&id.to_string())?
        .ok_or_else(|| ApiError::NotFound(format!("no calibration {id}")))?;
    if row.state != state::DONE {
        return Err(ApiError::Conflict(format!(
            "calibration {id} is {}; plots exist only when it is done",
            row.state
        )));
    }
    let dir = st.path("calibrations", &id, "");
    let cached = dir.join("plots").join(format!("{name}.png"));
    let png = match tokio::fs::read(&cached).await {
        Ok(b) => b,
        Err(e) => {
            // Not cached yet, or the cache is unreadable: draw the figure again.
            if e.kind() != std::io::ErrorKind::NotFound {
                tracing::warn!(calibration = %id, error = %e, "cannot read the plot cache");
            }
            let st2 = st.clone();
            st.on_worker(move || render_and_cache(&st2, &id, &dir, name))
                .await?
        }
    };
    Ok(typed("image/png", png))
}

/// Render every figure of the calibration, cache them all (atomically, one by one) and return `name`'s PNG.
fn render_and_cache(
    st: &AppState,
    id: &uuid::Uuid,
    dir: &std::path::Path,
    name: &str,
) -> ApiResult<Vec<u8>> {
    let profile = st.profile(id)?;
    let rows = read_fiducials(&dir.join("fiducials.csv")).map_err(ApiError::internal)?;
    let figs = calibration_figures(&profile, &rows, DEFAULT_SIZE_PX.0, DEFAULT_SIZE_PX.1)
        .map_err(ApiError::internal)?;
    let plots = dir.join("plots");
    // Not `create_dir_all`: a calibration deleted meanwhile must not be re-created. The cache is an
    // optimisation: when it cannot be written (read-only or full disk) the figure is still served.
    let mut cache = match std::fs::create_dir(&plots) {
        Ok(()) => true,
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => true,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(ApiError::NotFound(format!("calibration {id} was deleted")))
        }
        Err(e) => {
            tracing::warn!(calibration = %id, error = %e, "cannot cache plots");
            false
        }
    };
    let mut out = None;
    for (n, img) in &figs.images {
        let bytes = crate::io::plot::encode_png(img).map_err(ApiError::internal)?;
        if cache {
            if let Err(e) = crate::util::write_atomic(&plots.join(format!("{n}.png")), &bytes) {
                tracing::warn!(calibration = %id, error = %e, "cannot cache plots");
                cache = false;
            }
        }
        if *n == name {
            out = Some(bytes);
        }
    }
    out.ok_or_else(|| ApiError::Internal(format!("plot {name} was not drawn")))
}
