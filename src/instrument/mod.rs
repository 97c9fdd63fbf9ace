//! The instrument and its physics: the setup file, the camera's noise model, the cubic-phase-mask PSF,
//! the Cramér–Rao lower bound and the simulator that renders frames from them.

pub mod camera;
pub mod crlb;
pub mod design;
pub mod psf;
pub mod setup;
pub mod simulate;
