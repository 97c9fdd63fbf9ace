//! Placeholder: module `deconvolve` (being written).
