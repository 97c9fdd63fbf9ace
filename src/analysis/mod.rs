//! What happens after localisation: scores against ground truth, super-resolution renders and the
//! calibration profile's plots.

pub mod calibration_plots;
pub mod calibration_report;
pub mod render;
pub mod score;
