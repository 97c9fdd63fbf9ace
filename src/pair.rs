//! Placeholder: module `pair` (being written).
