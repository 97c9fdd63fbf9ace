//! Placeholder: module `crlb` (being written).
