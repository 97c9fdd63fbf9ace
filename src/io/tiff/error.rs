//! [`TiffError`], the one error type of the TIFF layer, and its split into data errors (the file is at
//! fault: HTTP 4xx) and system errors (I/O, encoder, misuse: 5xx).

use std::io;
use std::path::PathBuf;

/// Errors of the TIFF layer; page numbers are 0-based page indices within the file.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TiffError {
    /// Opening, creating, writing, syncing or renaming a file failed.
    #[error("I/O error on {}: {source}", path.display())]
    Io {
        /// The file or directory concerned.
        path: PathBuf,
        /// The operating-system error.
        source: io::Error,
    },
    /// Reading the source failed for a reason other than its end (e.g. a disk error).
    #[error("I/O error while reading page {page}: {source}")]
    Read {
        /// 0-based page index.
        page: usize,
        /// The underlying error.
        source: io::Error,
    },
    /// The input does not start with a TIFF or BigTIFF header.
    #[error("not a TIFF file: {reason}")]
    NotTiff {
        /// What was found instead.
        reason: String,
    },
    /// The input ends before the data of a page (or its directory) does.
    #[error("the TIFF is truncated: page {page} points past the end of the data")]
    Truncated {
        /// 0-based page index.
        page: usize,
    },
    /// A page's structure is invalid (bad tags, bad offsets, bad compressed data, decoder panic).
    #[error("the TIFF is corrupt at page {page}: {reason}")]
    Corrupt {
        /// 0-based page index.
        page: usize,
        /// What is wrong.
        reason: String,
    },
    /// A page has more than one sample per pixel or a colour interpretation (RGB, palette, …).
    #[error(
        "page {page} is not a grayscale image ({samples_per_pixel} samples per pixel, photometric \
         interpretation {photometric}); CKM needs single-channel camera frames"
    )]
    NotGrayscale {
        /// 0-based page index.
        page: usize,
        /// SamplesPerPixel of the page.
        samples_per_pixel: u16,
        /// PhotometricInterpretation of the page, by name.
        photometric: String,
    },
    /// The sample type is not one of u8, u16, i16, u32, f32.
    #[error(
        "page {page} has unsupported samples ({description}); supported: u8, u16, i16, u32, f32"
    )]
    UnsupportedPixelType {
        /// 0-based page index.
        page: usize,
        /// The sample type found, e.g. "12-bit unsigned integer".
        description: String,
    },
    /// A TIFF feature the reader does not implement (compression scheme, predictor, …).
    #[error("page {page} uses an unsupported TIFF feature: {feature}")]
    Unsupported {
        /// 0-based page index.
        page: usize,
        /// The feature.
        feature: String,
    },
    /// A page (or frame given to a writer) differs in size from the first one.
    #[error(
        "page {page} is {}×{} px (width×height) but the stack's frames are {}×{} px",
        got.0, got.1, expected.0, expected.1
    )]
    InconsistentFrameSize {
        /// 0-based page (or frame) index.
        page: usize,
        /// (width, height) of the first frame, px.
        expected: (usize, usize),
        /// (width, height) of this page, px.
        got: (usize, usize),
    },
    /// The stack (or the list of frames / files) contains no frames.
    #[error("the stack contains no frames")]
    Empty,
    /// A size exceeds a [`ReadLimits`](super::ReadLimits) bound or a format limit.
    #[error("page {page}: {what} is {value}, above the limit of {limit}")]
    TooLarge {
        /// 0-based page (or frame) index.
        page: usize,
        /// The quantity, with its unit.
        what: &'static str,
        /// Its value.
        value: u64,
        /// The limit.
        limit: u64,
    },
    /// A frame handed to a writer cannot be stored (e.g. zero width).
    #[error("frame {page} cannot be written: {reason}")]
    InvalidFrame {
        /// 0-based frame index.
        page: usize,
        /// Why.
        reason: String,
    },
    /// The TIFF encoder reported a non-I/O failure.
    #[error("TIFF encoding failed: {reason}")]
    Encode {
        /// The encoder's message.
        reason: String,
    },
    /// An error in one file of a [`MultiFileReader`](super::MultiFileReader).
    #[error("file {index} of the stack ({}): {source}", path.display())]
    InFile {
        /// 0-based index of the file in the list.
        index: usize,
        /// The file.
        path: PathBuf,
        /// The error inside that file.
        source: Box<TiffError>,
    },
    /// A previous error stopped this reader or writer; it cannot continue.
    #[error("a previous error aborted this stack reader/writer")]
    Aborted,
}

impl TiffError {
    /// True when the input data is at fault (bad, unsupported or oversized file), false for system failures
    /// (I/O errors, encoder failures, misuse after an error). Lets the HTTP layer choose 4xx vs 5xx.
    pub fn is_data_error(&self) -> bool {
        match self {
            TiffError::Io { .. } | TiffError::Read { .. } | TiffError::Encode { .. } => false,
            TiffError::Aborted => false,
            TiffError::InFile { source, .. } => source.is_data_error(),
            TiffError::NotTiff { .. }
            | TiffError::Truncated { .. }
            | TiffError::Corrupt { .. }
            | TiffError::NotGrayscale { .. }
            | TiffError::UnsupportedPixelType { .. }
            | TiffError::Unsupported { .. }
            | TiffError::InconsistentFrameSize { .. }
            | TiffError::Empty
            | TiffError::TooLarge { .. }
            | TiffError::InvalidFrame { .. } => true,
        }
    }
}
