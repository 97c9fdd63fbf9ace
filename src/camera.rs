//! Placeholder: module `camera` (being written).
