//! TIFF input/output for camera frame stacks: streaming reader, multi-file chaining, atomic writers.
//!
//! Every CKM command and the HTTP service read camera frames through this module, and the simulator writes
//! its synthetic stacks through it. It wraps the pure-Rust `tiff` crate (0.9) and adds what a pipeline that
//! processes uploads and multi-gigabyte acquisitions needs on top of it:
//!
//! * **Streaming** (`reader.rs`): [`FrameReader`] decodes one page at a time into a caller-owned
//!   `Array2<f32>` (rows = y, cols = x) that is reused from frame to frame, so memory is bounded by about two
//!   frames whatever the number of pages. The source is any `Read + Seek`: a file or an upload in memory.
//! * **Formats** (`decode.rs`): classic multi-page TIFF and BigTIFF, either byte order, strips or tiles,
//!   uncompressed or compressed with LZW, Deflate (Adobe and old-style) or PackBits, with or without a
//!   horizontal / floating-point predictor. Single-channel (grayscale) pages with samples of type u8, u16,
//!   i16, u32 or f32 ([`PixelType`]). Pixel values are converted to `f32` in their native units (camera ADU)
//!   without any scaling: a u16 value 1234 becomes 1234.0. u8, u16 and i16 convert exactly; u32 values above
//!   2²⁴ are rounded to the nearest `f32`. Pages flagged as reduced-resolution previews or transparency masks
//!   (`NewSubfileType` bit 0 or 2) are skipped, so a thumbnail does not count as a frame. JPEG-compressed
//!   pages are refused (lossy, and the JPEG decoder would allocate outside our limits).
//!   `WhiteIsZero` pages are inverted by the `tiff` crate (value = type maximum − stored; 1.0 − stored for
//!   f32); cameras write `BlackIsZero`.
//! * **Several files, one stack** (`multi.rs`): [`MultiFileReader`] chains files (e.g. `acq_0.tif`,
//!   `acq_1.tif`, …, as Micro-Manager splits long acquisitions) behind the same [`FrameSource`] trait
//!   (`source.rs`) as [`FrameReader`].
//! * **Hostile input** (`decode.rs`, `directory.rs`): uploads are untrusted. [`ReadLimits`] are checked
//!   against the page header before any frame-sized buffer is allocated, and a panic inside the decoder
//!   becomes [`TiffError::Corrupt`]. After any error a reader is fused and returns [`TiffError::Aborted`].
//! * **Atomic writers** (`write.rs`): whole-stack and streaming writers that publish the file by renaming a
//!   synced temporary file, so an existing destination is never left half-written.
//!
//! Page numbers in errors are **0-based** indices of the page (image file directory) in the file, counting
//! skipped thumbnail pages; frame numbers elsewhere in CKM follow `docs/conventions.md`.
//!
//! ```no_run
//! use ckm::io::tiff::{FrameReader, FrameSource};
//! use ndarray::Array2;
//! # fn main() -> Result<(), ckm::io::tiff::TiffError> {
//! let mut reader = FrameReader::open(std::path::Path::new("beads.tif"))?;
//! let mut frame = Array2::<f32>::zeros((reader.height(), reader.width()));
//! while reader.next_frame_into(&mut frame)? {
//!     // frame: rows = y, cols = x, camera ADU
//! }
//! # Ok(()) }
//! ```

use std::fmt;

mod decode;
mod directory;
mod error;
mod multi;
mod reader;
mod source;
mod write;

#[cfg(test)]
mod tests;

pub use directory::{count_frames, count_frames_bytes, count_frames_in};
pub use error::TiffError;
pub use multi::MultiFileReader;
pub use reader::{
    read_stack, read_stack_bytes, read_stack_bytes_with_limits, read_stack_with_limits, stack_info,
    stack_info_bytes, FrameReader,
};
pub use source::{ArraySource, FrameSource};
pub use write::{
    needs_bigtiff, to_bytes_f32, to_bytes_u16, write_stack_f32, write_stack_u16, StackWriterF32,
    StackWriterU16, BIGTIFF_THRESHOLD_BYTES,
};

/// `NewSubfileType` bits that mark a page as not being a full-resolution frame (preview, mask).
const SUBFILE_SKIP_MASK: u64 = 0b101;

/// Sample type of a grayscale TIFF page, as stored in the file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum PixelType {
    /// Unsigned 8-bit integer samples.
    U8,
    /// Unsigned 16-bit integer samples (the usual sCMOS / EMCCD format).
    U16,
    /// Unsigned 32-bit integer samples (values above 2²⁴ are rounded when converted to f32).
    U32,
    /// IEEE 754 32-bit float samples.
    F32,
    /// Signed 16-bit integer samples.
    I16,
}

impl PixelType {
    /// Bytes per sample in the file.
    pub fn bytes_per_sample(self) -> usize {
        match self {
            PixelType::U8 => 1,
            PixelType::U16 | PixelType::I16 => 2,
            PixelType::U32 | PixelType::F32 => 4,
        }
    }

    /// Short lowercase name: "u8", "u16", "u32", "f32", "i16".
    pub fn name(self) -> &'static str {
        match self {
            PixelType::U8 => "u8",
            PixelType::U16 => "u16",
            PixelType::U32 => "u32",
            PixelType::F32 => "f32",
            PixelType::I16 => "i16",
        }
    }
}

impl fmt::Display for PixelType {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// Summary of a frame stack: frame size in px, frame count when known, sample type, container flavour.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StackInfo {
    /// Frame width in px (number of columns).
    pub width: usize,
    /// Frame height in px (number of rows).
    pub height: usize,
    /// Number of frames, when known without decoding (None from a reader that has not counted them).
    pub frames: Option<usize>,
    /// Sample type of the first frame.
    pub pixel_type: PixelType,
    /// True when the file is a BigTIFF (64-bit offsets).
    pub bigtiff: bool,
}

/// Size limits checked against page headers before any frame buffer is allocated.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ReadLimits {
    /// Largest accepted frame width in px.
    pub max_width: usize,
    /// Largest accepted frame height in px.
    pub max_height: usize,
    /// Largest accepted number of frames in one stack (all files of a multi-file stack together).
    pub max_frames: usize,
}

impl Default for ReadLimits {
    /// 8192 × 8192 px frames, 1,000,000 frames.
    fn default() -> Self {
        ReadLimits {
            max_width: 8192,
            max_height: 8192,
            max_frames: 1_000_000,
        }
    }
}
