//! Placeholder: module `tiff_io` (being written).
