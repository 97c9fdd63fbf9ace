//! The metadata of a localisation run: which calibration, instrument, inputs and parameters produced a table,
//! what the run counted and how long it took, what the status codes mean, the dataset-level model check and
//! the warnings it gives (`warnings`, one sentence each with what to do; empty when there is nothing to say).
//!
//! `ckm localize` writes it as the `<out>.json` sidecar of a CSV/NDJSON table (or as the `metadata` object of
//! a JSON table) and the HTTP service as a job's `metadata`; both call [`run_metadata`], so the two describe
//! a run with the same keys and values.

use serde_json::{json, Value};

use super::{status_codes_json, LocalizeParams, RunStats};
use crate::profile::Profile;

/// The metadata object of a finished run of `params` with `profile` over `inputs` (file paths, or a
/// description such as `"upload"`), as a JSON object with sorted keys; `server_calibration_id` is the
/// service's id of the calibration, when there is one.
pub fn run_metadata(
    profile: &Profile,
    params: &LocalizeParams,
    stats: &RunStats,
    inputs: &[String],
    server_calibration_id: Option<&str>,
) -> Value {
    let mut meta = json!({
        "ckm_version": env!("CARGO_PKG_VERSION"),
        "calibration_id": profile.summary.id,
        "calibration_source_sha256": profile.source_sha256,
        "setup": serde_json::to_value(&profile.setup).unwrap_or_default(),
        "inputs": inputs,
        "params": params,
        "counts": stats.totals,
        "unpaired_per_frame": stats.unpaired_per_frame,
        "seconds": stats.seconds,
        "frames_per_second": if stats.seconds > 0.0 { stats.totals.frames as f64 / stats.seconds } else { 0.0 },
        "status_codes": status_codes_json(),
        "model_check": stats.totals.model_check(),
        "warnings": stats.totals.model_check().map(|m| m.warnings()).unwrap_or_default(),
        "frame_numbering": "1-based in CSV, 0-based in JSON/NDJSON",
        "z_reference": if params.z_relative_to_focus { "relative to the calibrated nominal focus" } else { "calibration stack axial coordinates" },
    });
    if let (Some(id), Some(o)) = (server_calibration_id, meta.as_object_mut()) {
        o.insert("server_calibration_id".into(), json!(id));
    }
    meta
}
