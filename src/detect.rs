//! Placeholder: module `detect` (being written).
