//! What happens after localisation: drift correction and blink merging, scores against ground truth,
//! super-resolution renders, and the calibration profile's plots and quality report.

pub mod calibration_plots;
pub mod calibration_report;
pub mod drift;
pub mod merge;
pub mod render;
pub mod score;
