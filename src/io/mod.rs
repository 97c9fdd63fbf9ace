//! Reading and writing what CKM exchanges with other tools: TIFF stacks, localisation tables (CSV, JSON,
//! NDJSON) and raster plots / PNG. Imports only [`crate::util`].

pub mod colormap;
pub mod plot;
pub mod table;
pub mod tiff;
