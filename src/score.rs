//! Placeholder: module `score` (being written).
