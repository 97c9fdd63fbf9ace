//! # CKM — complementary kernel matching for biplane cubic-phase-mask microscopy
//!
//! A cubic phase mask (CPM) in the pupil makes the point-spread function (PSF) nearly invariant with defocus
//! but makes it translate laterally in proportion to defocus². Imaging the sample twice with a focus offset
//! between the two images (the biplane layout) turns depth into a lateral *disparity* between the two images,
//! approximately linear in z. This crate simulates the instrument, computes the Cramér–Rao lower bound,
//! calibrates from bead z-stacks and localises emitters in 3D.
//!
//! The modules are the program's layers, each importing only those above it in this list
//! (`docs/architecture.md`; checked by `tests/architecture.rs`):
//!
//! - [`util`]: FFT plans, small linear algebra, SIMD switch, geometry, hashing and atomic writes;
//! - [`io`]: TIFF stacks, localisation tables, raster plots and PNG;
//! - [`instrument`]: setup file, camera, PSF model, Cramér–Rao bound, simulator;
//! - [`profile`]: the calibration profile and its parts (channel map, z tables, spline PSF);
//! - [`localize`]: the per-frame stages (deconvolve, detect, pair, fit) and the streaming pipeline;
//! - [`calibrate`]: the calibration procedure that builds a profile from a bead z-stack;
//! - [`depthmap`]: dense depth maps of extended scenes;
//! - [`analysis`]: scoring against ground truth, rendering, calibration plots;
//! - [`service`]: the HTTP service (the only module that knows HTTP).
//!
//! Units: nanometres on the object side unless a name says `_px`; intensities in photoelectrons; angles in
//! radians in code (`docs/conventions.md`).
#![deny(missing_docs)]

pub mod analysis;
pub mod calibrate;
pub mod depthmap;
pub mod instrument;
pub mod io;
pub mod localize;
pub mod profile;
pub mod service;
pub mod util;
