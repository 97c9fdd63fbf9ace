//! Placeholder: module `table` (being written).
