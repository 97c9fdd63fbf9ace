//! Placeholder: module `render` (being written).
