//! Placeholder: module `setup` (being written).
