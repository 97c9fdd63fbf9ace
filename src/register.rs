//! Placeholder: module `register` (being written).
