//! Placeholder: module `simulate` (being written).
