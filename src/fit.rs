//! Placeholder: module `fit` (being written).
