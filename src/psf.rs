//! Placeholder: module `psf` (being written).
