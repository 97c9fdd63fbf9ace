//! # CKM — complementary kernel matching for biplane cubic-phase-mask microscopy
//!
//! A cubic phase mask (CPM) in the pupil makes the point-spread function (PSF) nearly invariant with defocus
//! but makes it translate laterally in proportion to defocus². Imaging the sample twice with a focus offset
//! between the two images (the biplane layout) turns depth into a lateral *disparity* between the two images,
//! approximately linear in z. This crate simulates the instrument, computes the Cramér–Rao lower bound,
//! calibrates from bead z-stacks and localises emitters in 3D.
//!
//! One module per pipeline stage (see `../shared/STYLE.md`). Units: nanometres on the object side unless a
//! name says `_px`; intensities in photoelectrons; angles in radians in code.
#![deny(missing_docs)]

pub mod api;
pub mod calibrate;
pub mod camera;
pub mod crlb;
pub mod deconvolve;
pub mod depthmap;
pub mod depthmap_io;
pub mod detect;
pub mod fit;
pub mod geometry;
pub mod localize;
pub mod mle;
pub mod pair;
pub mod plot;
pub mod profile;
pub mod psf;
pub mod register;
pub mod render;
pub mod score;
pub mod setup;
pub mod simulate;
pub mod spline;
pub mod table;
pub mod tiff_io;
pub mod util;
pub mod zcal;
