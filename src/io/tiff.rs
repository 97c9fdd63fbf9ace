//! TIFF input/output for camera frame stacks: streaming reader, multi-file chaining, atomic writers.
//!
//! Every CKM command and the HTTP service read camera frames through this module, and the simulator writes
//! its synthetic stacks through it. It wraps the pure-Rust `tiff` crate (0.9) and adds what a pipeline that
//! processes uploads and multi-gigabyte acquisitions needs on top of it:
//!
//! * **Streaming.** [`FrameReader`] decodes one page at a time into a caller-owned `Array2<f32>`
//!   (rows = y, cols = x) that is reused from frame to frame; the per-page sample buffer is also reused.
//!   Memory is bounded by about two frames whatever the number of pages, so a 10,000-page stack streams.
//!   The source is any `Read + Seek`: a file (`FrameReader::open`) or an upload held in memory
//!   (`std::io::Cursor<&[u8]>` / `Cursor<Vec<u8>>`, see [`FrameReader::from_bytes`]).
//! * **Formats.** Classic multi-page TIFF and BigTIFF, either byte order, strips or tiles, uncompressed or
//!   compressed with LZW, Deflate (Adobe and old-style) or PackBits, with or without a horizontal /
//!   floating-point predictor. Single-channel (grayscale) pages with samples of type u8, u16, i16, u32 or
//!   f32 ([`PixelType`]). Pixel values are converted to `f32` in their native units (camera ADU) without any
//!   scaling: a u16 value 1234 becomes 1234.0. u8, u16 and i16 convert exactly; u32 values above 2²⁴ are
//!   rounded to the nearest `f32`. Pages flagged as reduced-resolution previews or transparency masks
//!   (`NewSubfileType` bit 0 or 2) are skipped, so a thumbnail does not count as a frame. JPEG-compressed
//!   pages are refused (lossy, and the JPEG decoder would allocate outside our limits).
//!   `WhiteIsZero` pages are inverted by the `tiff` crate (value = type maximum − stored; 1.0 − stored for
//!   f32); cameras write `BlackIsZero`.
//! * **Several files, one stack.** [`MultiFileReader`] chains files (e.g. `acq_0.tif`, `acq_1.tif`, …, as
//!   Micro-Manager splits long acquisitions) behind the same [`FrameSource`] trait as [`FrameReader`];
//!   all files must have the same frame size.
//! * **Hostile input.** Uploads are untrusted. [`ReadLimits`] (frame width, height and count) are checked
//!   against the page header *before* any frame-sized buffer is allocated, and the `tiff` crate's own limits
//!   bound tag arrays. The decoder must never take the process down: the `tiff` crate 0.9 contains
//!   `assert!`, `unwrap`, `expect` and slice indexing on paths reachable from file contents (e.g. the LZW
//!   reader asserts on its internal state; chunk geometry uses `expect`), so every call into the decoder runs
//!   inside [`std::panic::catch_unwind`] and a panic becomes [`TiffError::Corrupt`]. (The default panic
//!   hook still prints the message to stderr; this requires the default `panic = "unwind"` strategy.)
//!   After any error a reader is fused and returns [`TiffError::Aborted`].
//! * **Atomic writers.** [`write_stack_u16`], [`write_stack_f32`] and the streaming [`StackWriterU16`] /
//!   [`StackWriterF32`] write to a temporary file in the destination directory, flush and `fsync` it, then
//!   rename it over the destination. On any error (or if a streaming writer is dropped without
//!   `finish`) the temporary file is removed and an existing destination is left untouched. Output is
//!   uncompressed, one page per frame, single-channel, native byte order. BigTIFF is used automatically when
//!   a stack would exceed [`BIGTIFF_THRESHOLD_BYTES`] (~3.5 GB) for the slice writers; streaming writers take
//!   an explicit `bigtiff` choice and refuse, with [`TiffError::TooLarge`], to grow a classic TIFF past 4 GB.
//!   [`to_bytes_u16`] / [`to_bytes_f32`] encode into memory (for tests and HTTP clients).
//!
//! Page numbers in errors are **0-based** indices of the page (image file directory) in the file, counting
//! skipped thumbnail pages; frame numbers elsewhere in CKM follow CONVENTIONS.md.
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

use std::collections::HashSet;
use std::fmt;
use std::fs::File;
use std::io::{self, BufReader, BufWriter, Cursor, Read, Seek, SeekFrom, Write};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use ndarray::{Array2, ArrayView2};
use tempfile::TempPath;
use tiff::decoder::{ChunkType, Decoder, DecodingBuffer, Limits};
use tiff::encoder::{colortype, TiffEncoder, TiffKind, TiffKindBig, TiffKindStandard};
use tiff::tags::Tag;

/// Estimated file size (bytes) above which the slice writers switch from classic TIFF to BigTIFF.
pub const BIGTIFF_THRESHOLD_BYTES: u64 = 3_500_000_000;

/// Largest estimated file size (bytes) a classic-TIFF streaming writer accepts (offsets are 32-bit).
const CLASSIC_MAX_BYTES: u64 = 4_000_000_000;

/// `NewSubfileType` bits that mark a page as not being a full-resolution frame (preview, mask).
const SUBFILE_SKIP_MASK: u64 = 0b101;

// ---------------------------------------------------------------------------------------------------------
// Public types
// ---------------------------------------------------------------------------------------------------------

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
    /// A size exceeds a [`ReadLimits`] bound or a format limit.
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
    /// An error in one file of a [`MultiFileReader`].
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

/// A sequence of equally sized frames (rows = y, cols = x, camera ADU) read one at a time.
pub trait FrameSource {
    /// Frame width in px (columns).
    fn width(&self) -> usize;
    /// Frame height in px (rows).
    fn height(&self) -> usize;
    /// Decode the next frame into `out` (resized to height × width if needed); Ok(false) at the end.
    fn next_frame_into(&mut self, out: &mut Array2<f32>) -> Result<bool, TiffError>;
}

impl<S: FrameSource + ?Sized> FrameSource for &mut S {
    fn width(&self) -> usize {
        (**self).width()
    }
    fn height(&self) -> usize {
        (**self).height()
    }
    fn next_frame_into(&mut self, out: &mut Array2<f32>) -> Result<bool, TiffError> {
        (**self).next_frame_into(out)
    }
}

impl<S: FrameSource + ?Sized> FrameSource for Box<S> {
    fn width(&self) -> usize {
        (**self).width()
    }
    fn height(&self) -> usize {
        (**self).height()
    }
    fn next_frame_into(&mut self, out: &mut Array2<f32>) -> Result<bool, TiffError> {
        (**self).next_frame_into(out)
    }
}

/// A [`FrameSource`] over frames already in memory (simulations, tests); all frames must share one shape.
#[derive(Debug, Clone)]
pub struct ArraySource<'a> {
    frames: &'a [Array2<f32>],
    next: usize,
}

impl<'a> ArraySource<'a> {
    /// Wrap `frames` (rows = y, cols = x); Err(Empty) if there are none, Err(InconsistentFrameSize) on a mismatch.
    pub fn new(frames: &'a [Array2<f32>]) -> Result<Self, TiffError> {
        let first = frames.first().ok_or(TiffError::Empty)?;
        let (h, w) = first.dim();
        for (page, f) in frames.iter().enumerate() {
            let (fh, fw) = f.dim();
            if (fh, fw) != (h, w) {
                return Err(TiffError::InconsistentFrameSize {
                    page,
                    expected: (w, h),
                    got: (fw, fh),
                });
            }
        }
        Ok(ArraySource { frames, next: 0 })
    }
}

impl FrameSource for ArraySource<'_> {
    fn width(&self) -> usize {
        self.frames.first().map_or(0, |f| f.ncols())
    }
    fn height(&self) -> usize {
        self.frames.first().map_or(0, |f| f.nrows())
    }
    fn next_frame_into(&mut self, out: &mut Array2<f32>) -> Result<bool, TiffError> {
        let Some(frame) = self.frames.get(self.next) else {
            return Ok(false);
        };
        if out.dim() != frame.dim() {
            *out = Array2::zeros(frame.dim());
        }
        out.assign(frame);
        self.next += 1;
        Ok(true)
    }
}

// ---------------------------------------------------------------------------------------------------------
// Header parsing and frame counting (our own code; no decoder involved)
// ---------------------------------------------------------------------------------------------------------

/// Byte order and container flavour from the file header.
#[derive(Debug, Clone, Copy)]
struct Header {
    big_endian: bool,
    bigtiff: bool,
    first_ifd: u64,
}

impl Header {
    fn u16(&self, b: &[u8]) -> u16 {
        let a = [b[0], b[1]];
        if self.big_endian {
            u16::from_be_bytes(a)
        } else {
            u16::from_le_bytes(a)
        }
    }
    fn u32(&self, b: &[u8]) -> u32 {
        let a = [b[0], b[1], b[2], b[3]];
        if self.big_endian {
            u32::from_be_bytes(a)
        } else {
            u32::from_le_bytes(a)
        }
    }
    fn u64(&self, b: &[u8]) -> u64 {
        let a = [b[0], b[1], b[2], b[3], b[4], b[5], b[6], b[7]];
        if self.big_endian {
            u64::from_be_bytes(a)
        } else {
            u64::from_le_bytes(a)
        }
    }
}

/// Read as many bytes as available into `buf` (stops at end of input); returns the count.
fn read_up_to<R: Read>(r: &mut R, buf: &mut [u8]) -> io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match r.read(&mut buf[n..]) {
            Ok(0) => break,
            Ok(k) => n += k,
            Err(e) if e.kind() == io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e),
        }
    }
    Ok(n)
}

fn read_io_err(source: io::Error, page: usize) -> TiffError {
    if source.kind() == io::ErrorKind::UnexpectedEof {
        TiffError::Truncated { page }
    } else {
        TiffError::Read { page, source }
    }
}

/// Parse the 8-byte (classic) or 16-byte (BigTIFF) header at the start of `r`, then rewind to 0.
fn read_header<R: Read + Seek>(r: &mut R) -> Result<Header, TiffError> {
    r.seek(SeekFrom::Start(0)).map_err(|e| read_io_err(e, 0))?;
    let mut b = [0u8; 16];
    let n = read_up_to(r, &mut b).map_err(|e| read_io_err(e, 0))?;
    r.seek(SeekFrom::Start(0)).map_err(|e| read_io_err(e, 0))?;
    if n == 0 {
        return Err(TiffError::NotTiff {
            reason: "the input is empty (0 bytes)".into(),
        });
    }
    let big_endian = match (b[0], b.get(1).copied().filter(|_| n >= 2)) {
        (b'I', Some(b'I')) => false,
        (b'M', Some(b'M')) => true,
        _ => {
            return Err(TiffError::NotTiff {
                reason: format!(
                    "no byte-order mark \"II\" or \"MM\" (first bytes {:02x?})",
                    &b[..n.min(4)]
                ),
            })
        }
    };
    if n < 8 {
        return Err(TiffError::NotTiff {
            reason: format!("only {n} bytes; a TIFF header needs 8"),
        });
    }
    let mut h = Header {
        big_endian,
        bigtiff: false,
        first_ifd: 0,
    };
    match h.u16(&b[2..4]) {
        42 => h.first_ifd = u64::from(h.u32(&b[4..8])),
        43 => {
            if n < 16 || h.u16(&b[4..6]) != 8 || h.u16(&b[6..8]) != 0 {
                return Err(TiffError::NotTiff {
                    reason: "malformed BigTIFF header".into(),
                });
            }
            h.bigtiff = true;
            h.first_ifd = h.u64(&b[8..16]);
        }
        m => {
            return Err(TiffError::NotTiff {
                reason: format!("magic number {m} (expected 42 for TIFF or 43 for BigTIFF)"),
            })
        }
    }
    if h.first_ifd == 0 {
        return Err(TiffError::Empty);
    }
    Ok(h)
}

/// Count full-resolution pages by walking the IFD chain of `r` (reads only directory headers).
///
/// Skips preview/mask pages like [`FrameReader`] does. Errors: not a TIFF, truncated or cyclic chain,
/// more than `limits.max_frames` frames (TooLarge).
pub fn count_frames_in<R: Read + Seek>(r: &mut R, limits: &ReadLimits) -> Result<usize, TiffError> {
    let h = read_header(r)?;
    let (count_len, entry_len, ptr_len) = if h.bigtiff { (8, 20, 8) } else { (2, 12, 4) };
    let mut seen = HashSet::new();
    let mut offset = h.first_ifd;
    let mut page = 0usize;
    let mut frames = 0usize;
    let max_pages = limits.max_frames.saturating_mul(2).saturating_add(16);
    let mut buf = [0u8; 20];
    while offset != 0 {
        if !seen.insert(offset) {
            return Err(TiffError::Corrupt {
                page,
                reason: "the chain of page directories loops back on itself".into(),
            });
        }
        if page >= max_pages {
            return Err(TiffError::TooLarge {
                page,
                what: "number of pages",
                value: page as u64 + 1,
                limit: max_pages as u64,
            });
        }
        let io = |e| read_io_err(e, page);
        r.seek(SeekFrom::Start(offset)).map_err(io)?;
        r.read_exact(&mut buf[..count_len]).map_err(io)?;
        let n_entries = if h.bigtiff {
            h.u64(&buf[..8])
        } else {
            u64::from(h.u16(&buf[..2]))
        };
        // Entries are sorted by tag; NewSubfileType (254) is the smallest common tag, so stop early.
        let mut subfile = 0u64;
        for _ in 0..n_entries {
            r.read_exact(&mut buf[..entry_len]).map_err(io)?;
            let tag = h.u16(&buf[0..2]);
            if tag > 254 {
                break;
            }
            if tag == 254 {
                let ty = h.u16(&buf[2..4]);
                let v = if h.bigtiff { &buf[12..20] } else { &buf[8..12] };
                subfile = match ty {
                    1 => u64::from(v[0]),
                    3 => u64::from(h.u16(&v[..2])),
                    4 => u64::from(h.u32(&v[..4])),
                    16 if h.bigtiff => h.u64(&v[..8]),
                    _ => 0,
                };
                break;
            }
        }
        let next_pos = n_entries
            .checked_mul(entry_len as u64)
            .and_then(|x| x.checked_add(offset))
            .and_then(|x| x.checked_add(count_len as u64))
            .ok_or_else(|| TiffError::Corrupt {
                page,
                reason: "page directory entry count overflows".into(),
            })?;
        r.seek(SeekFrom::Start(next_pos)).map_err(io)?;
        r.read_exact(&mut buf[..ptr_len]).map_err(io)?;
        offset = if h.bigtiff {
            h.u64(&buf[..8])
        } else {
            u64::from(h.u32(&buf[..4]))
        };
        if subfile & SUBFILE_SKIP_MASK == 0 {
            frames += 1;
            if frames > limits.max_frames {
                return Err(TiffError::TooLarge {
                    page,
                    what: "number of frames",
                    value: frames as u64,
                    limit: limits.max_frames as u64,
                });
            }
        }
        page += 1;
    }
    if frames == 0 {
        return Err(TiffError::Empty);
    }
    Ok(frames)
}

/// Number of frames in the TIFF file at `path`, from its directory chain (no pixel data is read).
pub fn count_frames(path: &Path) -> Result<usize, TiffError> {
    let file = File::open(path).map_err(|source| TiffError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    // Directories are small and scattered: a small buffer avoids reading kilobytes per page.
    count_frames_in(
        &mut BufReader::with_capacity(512, file),
        &ReadLimits::default(),
    )
}

/// Number of frames in an in-memory TIFF, from its directory chain.
pub fn count_frames_bytes(bytes: &[u8]) -> Result<usize, TiffError> {
    count_frames_in(&mut Cursor::new(bytes), &ReadLimits::default())
}

/// Frame size, sample type, container flavour and frame count of the TIFF file at `path`.
pub fn stack_info(path: &Path) -> Result<StackInfo, TiffError> {
    let reader = FrameReader::open(path)?;
    let frames = count_frames(path)?;
    Ok(StackInfo {
        frames: Some(frames),
        ..reader.info()
    })
}

/// Frame size, sample type, container flavour and frame count of an in-memory TIFF.
pub fn stack_info_bytes(bytes: &[u8]) -> Result<StackInfo, TiffError> {
    let reader = FrameReader::from_bytes(bytes)?;
    let frames = count_frames_bytes(bytes)?;
    Ok(StackInfo {
        frames: Some(frames),
        ..reader.info()
    })
}

// ---------------------------------------------------------------------------------------------------------
// Decoder guard and error mapping
// ---------------------------------------------------------------------------------------------------------

/// Translate a `tiff` crate error at `page` into ours.
fn from_decoder(e: tiff::TiffError, page: usize) -> TiffError {
    use tiff::TiffError as E;
    match e {
        E::FormatError(f) => TiffError::Corrupt {
            page,
            reason: f.to_string(),
        },
        E::UnsupportedError(u) => TiffError::Unsupported {
            page,
            feature: u.to_string(),
        },
        E::IoError(io) => match io.kind() {
            io::ErrorKind::UnexpectedEof => TiffError::Truncated { page },
            io::ErrorKind::InvalidData | io::ErrorKind::InvalidInput => TiffError::Corrupt {
                page,
                reason: format!("bad compressed or raw data: {io}"),
            },
            _ => TiffError::Read { page, source: io },
        },
        E::LimitsExceeded => TiffError::Unsupported {
            page,
            feature: "a strip, tile or tag array larger than the decoder's safety limits".into(),
        },
        E::IntSizeError => TiffError::Corrupt {
            page,
            reason: "a size or offset does not fit the platform's integers".into(),
        },
        E::UsageError(u) => TiffError::Corrupt {
            page,
            reason: u.to_string(),
        },
    }
}

/// Run decoder code, turning a panic inside the `tiff` crate into `Corrupt { page }`.
///
/// Why: the `tiff` crate 0.9 has `assert!`/`unwrap`/`expect`/indexing on paths reachable from crafted files;
/// a corrupt upload must become an error, not a crashed worker.
fn guarded<T>(page: usize, f: impl FnOnce() -> Result<T, TiffError>) -> Result<T, TiffError> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(payload) => {
            let msg = payload
                .downcast_ref::<&str>()
                .map(|s| (*s).to_string())
                .or_else(|| payload.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Err(TiffError::Corrupt {
                page,
                reason: format!("the TIFF decoder failed on malformed data ({msg})"),
            })
        }
    }
}

fn photometric_name(p: u16) -> String {
    match p {
        0 => "WhiteIsZero".into(),
        1 => "BlackIsZero".into(),
        2 => "RGB".into(),
        3 => "palette colour".into(),
        4 => "transparency mask".into(),
        5 => "CMYK".into(),
        6 => "YCbCr".into(),
        8 => "CIELab".into(),
        other => format!("code {other}"),
    }
}

fn compression_name(c: u16) -> String {
    match c {
        2 => "CCITT Group 3 1-D".into(),
        3 => "CCITT Group 3 fax".into(),
        4 => "CCITT Group 4 fax".into(),
        6 | 7 => "JPEG (lossy)".into(),
        34712 => "JPEG 2000".into(),
        50000 => "Zstandard".into(),
        34925 => "LZMA".into(),
        other => format!("code {other}"),
    }
}

// ---------------------------------------------------------------------------------------------------------
// Streaming reader
// ---------------------------------------------------------------------------------------------------------

/// Reusable per-page sample buffer, typed like the page's samples.
enum Scratch {
    None,
    U8(Vec<u8>),
    U16(Vec<u16>),
    I16(Vec<i16>),
    U32(Vec<u32>),
    F32(Vec<f32>),
}

impl Scratch {
    /// Make the buffer hold `len` samples of `ty`, reallocating only if the type or length changed.
    fn ensure(&mut self, ty: PixelType, len: usize) {
        let ok = match (&*self, ty) {
            (Scratch::U8(v), PixelType::U8) => v.len() == len,
            (Scratch::U16(v), PixelType::U16) => v.len() == len,
            (Scratch::I16(v), PixelType::I16) => v.len() == len,
            (Scratch::U32(v), PixelType::U32) => v.len() == len,
            (Scratch::F32(v), PixelType::F32) => v.len() == len,
            _ => false,
        };
        if !ok {
            *self = match ty {
                PixelType::U8 => Scratch::U8(vec![0; len]),
                PixelType::U16 => Scratch::U16(vec![0; len]),
                PixelType::I16 => Scratch::I16(vec![0; len]),
                PixelType::U32 => Scratch::U32(vec![0; len]),
                PixelType::F32 => Scratch::F32(vec![0.0; len]),
            };
        }
    }

    /// The buffer from sample `start` on, as the decoder's buffer type (None if `start` is out of range).
    fn tail(&mut self, start: usize) -> Option<DecodingBuffer<'_>> {
        Some(match self {
            Scratch::None => return None,
            Scratch::U8(v) => DecodingBuffer::U8(v.get_mut(start..)?),
            Scratch::U16(v) => DecodingBuffer::U16(v.get_mut(start..)?),
            Scratch::I16(v) => DecodingBuffer::I16(v.get_mut(start..)?),
            Scratch::U32(v) => DecodingBuffer::U32(v.get_mut(start..)?),
            Scratch::F32(v) => DecodingBuffer::F32(v.get_mut(start..)?),
        })
    }

    /// Convert the samples to f32 ADU into `out` (same number of elements, logical row-major order).
    fn convert_into(&self, out: &mut Array2<f32>) {
        fn conv<T: Copy>(src: &[T], out: &mut Array2<f32>, f: impl Fn(T) -> f32) {
            match out.as_slice_mut() {
                Some(dst) => dst.iter_mut().zip(src).for_each(|(d, &s)| *d = f(s)),
                None => out.iter_mut().zip(src).for_each(|(d, &s)| *d = f(s)),
            }
        }
        match self {
            Scratch::None => {}
            Scratch::U8(v) => conv(v, out, f32::from),
            Scratch::U16(v) => conv(v, out, f32::from),
            Scratch::I16(v) => conv(v, out, f32::from),
            // Rounds to nearest above 2^24 (documented); there is no lossless u32 -> f32.
            Scratch::U32(v) => conv(v, out, |x| x as f32),
            Scratch::F32(v) => conv(v, out, |x| x),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum ReaderState {
    /// A validated page is loaded in the decoder and not yet decoded.
    Loaded,
    /// The last loaded page has been decoded; the next call must advance.
    Consumed,
    /// No more pages.
    Done,
    /// An error occurred; the reader is fused.
    Failed,
}

/// Streaming reader of one multi-page TIFF / BigTIFF: one frame per call, buffers reused, never panics.
pub struct FrameReader<R: Read + Seek> {
    decoder: Decoder<R>,
    limits: ReadLimits,
    width: usize,
    height: usize,
    pixel_type: PixelType,
    bigtiff: bool,
    /// 0-based index of the page currently loaded in the decoder.
    page: usize,
    /// Frames decoded so far.
    frames_read: usize,
    state: ReaderState,
    scratch: Scratch,
}

/// What the header of one page says, validated.
struct PageInfo {
    width: usize,
    height: usize,
    pixel_type: PixelType,
}

impl FrameReader<BufReader<File>> {
    /// Open the TIFF file at `path` with default [`ReadLimits`]; reads the first page's header only.
    pub fn open(path: &Path) -> Result<FrameReader<BufReader<File>>, TiffError> {
        Self::open_with_limits(path, ReadLimits::default())
    }

    /// Open the TIFF file at `path`, refusing frames or stacks beyond `limits`.
    pub fn open_with_limits(
        path: &Path,
        limits: ReadLimits,
    ) -> Result<FrameReader<BufReader<File>>, TiffError> {
        let file = File::open(path).map_err(|source| TiffError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        FrameReader::with_limits(BufReader::new(file), limits)
    }
}

impl<'a> FrameReader<Cursor<&'a [u8]>> {
    /// Read an in-memory TIFF (e.g. an upload) with default [`ReadLimits`].
    pub fn from_bytes(bytes: &'a [u8]) -> Result<Self, TiffError> {
        FrameReader::with_limits(Cursor::new(bytes), ReadLimits::default())
    }
}

impl<R: Read + Seek> FrameReader<R> {
    /// Start reading the TIFF in `reader` (positioned anywhere; the TIFF must start at byte 0).
    ///
    /// Parses the header and the first frame's directory and checks them; decodes no pixels.
    pub fn new(reader: R) -> Result<Self, TiffError> {
        Self::with_limits(reader, ReadLimits::default())
    }

    /// Like [`FrameReader::new`] with explicit size limits (checked before allocating frame buffers).
    pub fn with_limits(mut reader: R, limits: ReadLimits) -> Result<Self, TiffError> {
        let header = read_header(&mut reader)?;
        let mut decoder = guarded(0, || Decoder::new(reader).map_err(|e| from_decoder(e, 0)))?;
        // The tiff crate checks each strip's byte count against this before reading; a single-strip
        // frame at our maximum size must pass (default 128 MiB would refuse an 8192² u32 frame).
        let mut tl = Limits::default();
        let max_frame_bytes = limits
            .max_width
            .saturating_mul(limits.max_height)
            .saturating_mul(4)
            .saturating_add(1 << 20);
        tl.intermediate_buffer_size = tl.intermediate_buffer_size.max(max_frame_bytes);
        tl.decoding_buffer_size = tl.decoding_buffer_size.max(max_frame_bytes);
        decoder = decoder.with_limits(tl);
        let mut fr = FrameReader {
            decoder,
            limits,
            width: 0,
            height: 0,
            pixel_type: PixelType::U16,
            bigtiff: header.bigtiff,
            page: 0,
            frames_read: 0,
            state: ReaderState::Loaded,
            scratch: Scratch::None,
        };
        // Page 0 is already loaded by Decoder::new; skip previews until the first real frame.
        let info = match fr.settle_on_frame_page(false)? {
            Some(info) => info,
            None => return Err(TiffError::Empty),
        };
        fr.width = info.width;
        fr.height = info.height;
        fr.pixel_type = info.pixel_type;
        fr.state = ReaderState::Loaded;
        Ok(fr)
    }

    /// Frame width in px (columns), from the first frame.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Frame height in px (rows), from the first frame.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Sample type of the first frame (later pages may differ; all are converted to f32 ADU).
    pub fn pixel_type(&self) -> PixelType {
        self.pixel_type
    }

    /// True when the source is a BigTIFF.
    pub fn is_bigtiff(&self) -> bool {
        self.bigtiff
    }

    /// Number of frames decoded so far.
    pub fn frames_read(&self) -> usize {
        self.frames_read
    }

    /// Frame size, sample type and container flavour (frames: None; use [`count_frames`] for the count).
    pub fn info(&self) -> StackInfo {
        StackInfo {
            width: self.width,
            height: self.height,
            frames: None,
            pixel_type: self.pixel_type,
            bigtiff: self.bigtiff,
        }
    }

    /// Decode the next frame into `out` as f32 ADU (rows = y, cols = x); Ok(false) at the end of the stack.
    ///
    /// `out` is reallocated only if its shape is not (height, width); otherwise it is overwritten in place.
    /// Errors: truncated or corrupt page, a page of another size (InconsistentFrameSize), more frames than
    /// `max_frames`, unsupported samples. After an error every further call returns [`TiffError::Aborted`].
    pub fn next_frame_into(&mut self, out: &mut Array2<f32>) -> Result<bool, TiffError> {
        match self.state {
            ReaderState::Done => return Ok(false),
            ReaderState::Failed => return Err(TiffError::Aborted),
            ReaderState::Loaded | ReaderState::Consumed => {}
        }
        match self.next_frame_inner(out) {
            Ok(more) => Ok(more),
            Err(e) => {
                self.state = ReaderState::Failed;
                Err(e)
            }
        }
    }

    fn next_frame_inner(&mut self, out: &mut Array2<f32>) -> Result<bool, TiffError> {
        if self.state == ReaderState::Consumed {
            match self.settle_on_frame_page(true)? {
                None => {
                    self.state = ReaderState::Done;
                    return Ok(false);
                }
                Some(info) => {
                    if (info.width, info.height) != (self.width, self.height) {
                        return Err(TiffError::InconsistentFrameSize {
                            page: self.page,
                            expected: (self.width, self.height),
                            got: (info.width, info.height),
                        });
                    }
                    self.scratch
                        .ensure(info.pixel_type, info.width * info.height);
                }
            }
        } else {
            self.scratch
                .ensure(self.pixel_type, self.width * self.height);
        }
        if self.frames_read >= self.limits.max_frames {
            return Err(TiffError::TooLarge {
                page: self.page,
                what: "number of frames",
                value: self.frames_read as u64 + 1,
                limit: self.limits.max_frames as u64,
            });
        }
        let (w, h, page) = (self.width, self.height, self.page);
        let decoder = &mut self.decoder;
        let scratch = &mut self.scratch;
        guarded(page, || decode_page(decoder, scratch, w, h, page))?;
        if out.dim() != (h, w) {
            *out = Array2::zeros((h, w));
        }
        self.scratch.convert_into(out);
        self.frames_read += 1;
        self.state = ReaderState::Consumed;
        Ok(true)
    }

    /// Move to (when `advance`) the next page, skipping previews/masks, and validate it. None at the end.
    fn settle_on_frame_page(&mut self, mut advance: bool) -> Result<Option<PageInfo>, TiffError> {
        loop {
            if advance {
                if !self.decoder.more_images() {
                    return Ok(None);
                }
                let next = self.page + 1;
                let decoder = &mut self.decoder;
                guarded(next, || {
                    decoder.next_image().map_err(|e| from_decoder(e, next))
                })?;
                self.page = next;
            }
            advance = true;
            let page = self.page;
            let decoder = &mut self.decoder;
            let limits = self.limits;
            if let Some(info) = guarded(page, || inspect_page(decoder, page, &limits))? {
                return Ok(Some(info));
            }
        }
    }
}

impl<R: Read + Seek> FrameSource for FrameReader<R> {
    fn width(&self) -> usize {
        self.width
    }
    fn height(&self) -> usize {
        self.height
    }
    fn next_frame_into(&mut self, out: &mut Array2<f32>) -> Result<bool, TiffError> {
        FrameReader::next_frame_into(self, out)
    }
}

/// Check the loaded page's header: None for a preview/mask page, else its size and sample type.
fn inspect_page<R: Read + Seek>(
    d: &mut Decoder<R>,
    page: usize,
    limits: &ReadLimits,
) -> Result<Option<PageInfo>, TiffError> {
    let err = |e| from_decoder(e, page);
    let subfile = d
        .find_tag_unsigned::<u64>(Tag::NewSubfileType)
        .map_err(err)?;
    if subfile.unwrap_or(0) & SUBFILE_SKIP_MASK != 0 {
        return Ok(None);
    }
    let (w, h) = d.dimensions().map_err(err)?;
    let (width, height) = (w as usize, h as usize);
    // Limits first: nothing frame-sized is allocated before this point.
    if width > limits.max_width {
        return Err(TiffError::TooLarge {
            page,
            what: "frame width (px)",
            value: u64::from(w),
            limit: limits.max_width as u64,
        });
    }
    if height > limits.max_height {
        return Err(TiffError::TooLarge {
            page,
            what: "frame height (px)",
            value: u64::from(h),
            limit: limits.max_height as u64,
        });
    }
    let samples = d
        .find_tag_unsigned::<u16>(Tag::SamplesPerPixel)
        .map_err(err)?
        .unwrap_or(1);
    let photometric = d
        .find_tag_unsigned::<u16>(Tag::PhotometricInterpretation)
        .map_err(err)?
        .unwrap_or(1);
    if samples != 1 || photometric > 1 {
        return Err(TiffError::NotGrayscale {
            page,
            samples_per_pixel: samples,
            photometric: photometric_name(photometric),
        });
    }
    let compression = d
        .find_tag_unsigned::<u16>(Tag::Compression)
        .map_err(err)?
        .unwrap_or(1);
    // 1 none, 5 LZW, 8 Deflate, 32946 old Deflate, 32773 PackBits.
    if !matches!(compression, 1 | 5 | 8 | 32946 | 32773) {
        return Err(TiffError::Unsupported {
            page,
            feature: format!("compression {}", compression_name(compression)),
        });
    }
    let bits = d
        .find_tag_unsigned_vec::<u16>(Tag::BitsPerSample)
        .map_err(err)?
        .and_then(|v| v.first().copied())
        .unwrap_or(1);
    let format = d
        .find_tag_unsigned_vec::<u16>(Tag::SampleFormat)
        .map_err(err)?
        .and_then(|v| v.first().copied())
        .unwrap_or(1);
    let pixel_type = match (format, bits) {
        (1, 8) => PixelType::U8,
        (1, 16) => PixelType::U16,
        (1, 32) => PixelType::U32,
        (2, 16) => PixelType::I16,
        (3, 32) => PixelType::F32,
        (f, b) => {
            let kind = match f {
                1 => "unsigned integer".to_string(),
                2 => "signed integer".to_string(),
                3 => "floating point".to_string(),
                4 => "undefined format".to_string(),
                other => format!("sample format {other}"),
            };
            return Err(TiffError::UnsupportedPixelType {
                page,
                description: format!("{b}-bit {kind}"),
            });
        }
    };
    Ok(Some(PageInfo {
        width,
        height,
        pixel_type,
    }))
}

/// Decode every strip or tile of the loaded page into `scratch` (w × h samples, row-major).
fn decode_page<R: Read + Seek>(
    d: &mut Decoder<R>,
    scratch: &mut Scratch,
    w: usize,
    h: usize,
    page: usize,
) -> Result<(), TiffError> {
    let err = |e| from_decoder(e, page);
    let corrupt = |reason: String| TiffError::Corrupt { page, reason };
    let chunk_type = d.get_chunk_type();
    let n_chunks = match chunk_type {
        ChunkType::Strip => d.strip_count().map_err(err)?,
        ChunkType::Tile => d.tile_count().map_err(err)?,
    };
    let (cw, ch) = d.chunk_dimensions();
    let (cw, ch) = (cw as usize, ch as usize);
    if cw == 0 || ch == 0 {
        return Err(corrupt("zero-sized strip or tile".into()));
    }
    let across = match chunk_type {
        ChunkType::Strip => 1,
        ChunkType::Tile => w.div_ceil(cw),
    };
    for i in 0..n_chunks {
        let (dw, dh) = d.chunk_data_dimensions(i);
        let (dw, dh) = (dw as usize, dh as usize);
        let idx = i as usize;
        let (row0, col0) = match chunk_type {
            ChunkType::Strip => (idx.checked_mul(ch), Some(0)),
            ChunkType::Tile => (
                (idx / across).checked_mul(ch),
                (idx % across).checked_mul(cw),
            ),
        };
        let inside = match (row0, col0) {
            (Some(r0), Some(c0)) if dw > 0 && dh > 0 => {
                r0.checked_add(dh).is_some_and(|e| e <= h)
                    && c0.checked_add(dw).is_some_and(|e| e <= w)
            }
            _ => false,
        };
        let (Some(r0), Some(c0), true) = (row0, col0, inside) else {
            return Err(corrupt(format!(
                "strip/tile {i} lies outside the {w}×{h} px image"
            )));
        };
        let start = r0 * w + c0;
        let buf = scratch
            .tail(start)
            .ok_or_else(|| corrupt(format!("strip/tile {i} starts outside the image buffer")))?;
        d.read_chunk_to_buffer(buf, i, w).map_err(err)?;
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------------------
// Multi-file stacks
// ---------------------------------------------------------------------------------------------------------

/// Several TIFF files read back to back as one stack (same frame size required), via [`FrameSource`].
pub struct MultiFileReader {
    paths: Vec<PathBuf>,
    /// Index of the file `current` reads.
    index: usize,
    current: Option<FrameReader<BufReader<File>>>,
    limits: ReadLimits,
    width: usize,
    height: usize,
    pixel_type: PixelType,
    frames_read: usize,
    failed: bool,
}

/// Attach file context to an error (I/O errors already name their file).
fn in_file(index: usize, path: &Path, e: TiffError) -> TiffError {
    match e {
        e @ TiffError::Io { .. } => e,
        e => TiffError::InFile {
            index,
            path: path.to_path_buf(),
            source: Box::new(e),
        },
    }
}

impl MultiFileReader {
    /// Chain `paths` in the given order with default [`ReadLimits`].
    ///
    /// Opens every file's first directory now, so a missing file or a frame-size mismatch is reported
    /// before any frame is processed. Errors: Empty (no paths), InFile{InconsistentFrameSize}, …
    pub fn open<P: AsRef<Path>>(paths: &[P]) -> Result<Self, TiffError> {
        Self::open_with_limits(paths, ReadLimits::default())
    }

    /// Like [`MultiFileReader::open`]; `limits.max_frames` bounds the total over all files.
    pub fn open_with_limits<P: AsRef<Path>>(
        paths: &[P],
        limits: ReadLimits,
    ) -> Result<Self, TiffError> {
        let paths: Vec<PathBuf> = paths.iter().map(|p| p.as_ref().to_path_buf()).collect();
        let first_path = paths.first().ok_or(TiffError::Empty)?;
        let first = FrameReader::open_with_limits(first_path, limits)
            .map_err(|e| in_file(0, first_path, e))?;
        let (width, height) = (first.width(), first.height());
        for (index, p) in paths.iter().enumerate().skip(1) {
            let r = FrameReader::open_with_limits(p, limits).map_err(|e| in_file(index, p, e))?;
            if (r.width(), r.height()) != (width, height) {
                return Err(in_file(
                    index,
                    p,
                    TiffError::InconsistentFrameSize {
                        page: 0,
                        expected: (width, height),
                        got: (r.width(), r.height()),
                    },
                ));
            }
        }
        Ok(MultiFileReader {
            pixel_type: first.pixel_type(),
            current: Some(first),
            paths,
            index: 0,
            limits,
            width,
            height,
            frames_read: 0,
            failed: false,
        })
    }

    /// Sample type of the first file's first frame.
    pub fn pixel_type(&self) -> PixelType {
        self.pixel_type
    }

    /// Number of files in the chain.
    pub fn file_count(&self) -> usize {
        self.paths.len()
    }

    /// 0-based index of the file the next frame comes from (== file_count() at the end).
    pub fn current_file(&self) -> usize {
        self.index
    }

    /// Total frames decoded so far over all files.
    pub fn frames_read(&self) -> usize {
        self.frames_read
    }

    fn next_inner(&mut self, out: &mut Array2<f32>) -> Result<bool, TiffError> {
        loop {
            let Some(reader) = self.current.as_mut() else {
                return Ok(false);
            };
            let index = self.index;
            if self.frames_read >= self.limits.max_frames {
                return Err(in_file(
                    index,
                    &self.paths[index],
                    TiffError::TooLarge {
                        page: reader.frames_read(),
                        what: "number of frames (all files)",
                        value: self.frames_read as u64 + 1,
                        limit: self.limits.max_frames as u64,
                    },
                ));
            }
            if reader
                .next_frame_into(out)
                .map_err(|e| in_file(index, &self.paths[index], e))?
            {
                self.frames_read += 1;
                return Ok(true);
            }
            self.current = None;
            self.index += 1;
            if let Some(p) = self.paths.get(self.index) {
                let r = FrameReader::open_with_limits(p, self.limits)
                    .map_err(|e| in_file(self.index, p, e))?;
                if (r.width(), r.height()) != (self.width, self.height) {
                    return Err(in_file(
                        self.index,
                        p,
                        TiffError::InconsistentFrameSize {
                            page: 0,
                            expected: (self.width, self.height),
                            got: (r.width(), r.height()),
                        },
                    ));
                }
                self.current = Some(r);
            }
        }
    }
}

impl FrameSource for MultiFileReader {
    fn width(&self) -> usize {
        self.width
    }
    fn height(&self) -> usize {
        self.height
    }
    fn next_frame_into(&mut self, out: &mut Array2<f32>) -> Result<bool, TiffError> {
        if self.failed {
            return Err(TiffError::Aborted);
        }
        let r = self.next_inner(out);
        if r.is_err() {
            self.failed = true;
            self.current = None;
        }
        r
    }
}

// ---------------------------------------------------------------------------------------------------------
// Whole-stack convenience readers
// ---------------------------------------------------------------------------------------------------------

fn collect_frames<R: Read + Seek>(
    mut reader: FrameReader<R>,
) -> Result<Vec<Array2<f32>>, TiffError> {
    let mut frames = Vec::new();
    loop {
        let mut f = Array2::zeros((reader.height(), reader.width()));
        if !reader.next_frame_into(&mut f)? {
            break;
        }
        frames.push(f);
    }
    if frames.is_empty() {
        return Err(TiffError::Empty);
    }
    Ok(frames)
}

/// Read every frame of the TIFF at `path` as f32 ADU (rows = y, cols = x), default limits.
///
/// Memory: frames × width × height × 4 bytes; use [`FrameReader`] to stream large stacks.
pub fn read_stack(path: &Path) -> Result<Vec<Array2<f32>>, TiffError> {
    read_stack_with_limits(path, &ReadLimits::default())
}

/// Read every frame of the TIFF at `path`, refusing frames or stacks beyond `limits`.
pub fn read_stack_with_limits(
    path: &Path,
    limits: &ReadLimits,
) -> Result<Vec<Array2<f32>>, TiffError> {
    collect_frames(FrameReader::open_with_limits(path, *limits)?)
}

/// Read every frame of an in-memory TIFF (e.g. an upload), default limits.
pub fn read_stack_bytes(bytes: &[u8]) -> Result<Vec<Array2<f32>>, TiffError> {
    read_stack_bytes_with_limits(bytes, &ReadLimits::default())
}

/// Read every frame of an in-memory TIFF, refusing frames or stacks beyond `limits`.
pub fn read_stack_bytes_with_limits(
    bytes: &[u8],
    limits: &ReadLimits,
) -> Result<Vec<Array2<f32>>, TiffError> {
    collect_frames(FrameReader::with_limits(Cursor::new(bytes), *limits)?)
}

// ---------------------------------------------------------------------------------------------------------
// Writers
// ---------------------------------------------------------------------------------------------------------

/// Sample types the writers can store, with their encoder colour type.
trait Sample: Copy + Default + Send + 'static {
    const BYTES: u64;
    fn encode<W: Write + Seek, K: TiffKind>(
        enc: &mut TiffEncoder<W, K>,
        w: u32,
        h: u32,
        data: &[Self],
    ) -> tiff::TiffResult<()>;
}

impl Sample for u16 {
    const BYTES: u64 = 2;
    fn encode<W: Write + Seek, K: TiffKind>(
        enc: &mut TiffEncoder<W, K>,
        w: u32,
        h: u32,
        data: &[u16],
    ) -> tiff::TiffResult<()> {
        enc.write_image::<colortype::Gray16>(w, h, data)
    }
}

impl Sample for f32 {
    const BYTES: u64 = 4;
    fn encode<W: Write + Seek, K: TiffKind>(
        enc: &mut TiffEncoder<W, K>,
        w: u32,
        h: u32,
        data: &[f32],
    ) -> tiff::TiffResult<()> {
        enc.write_image::<colortype::Gray32Float>(w, h, data)
    }
}

/// Upper estimate of the bytes one uncompressed page adds: pixels, directory, strip tables, padding.
fn estimated_page_bytes(width: usize, height: usize, bytes_per_sample: u64) -> u64 {
    let (w, h) = (width as u64, height as u64);
    let row_bytes = (w * bytes_per_sample).max(1);
    // The tiff crate uses strips of about 1 MB.
    let rows_per_strip = 1_000_000u64.div_ceil(row_bytes).max(1);
    let strips = h.div_ceil(rows_per_strip);
    w * h * bytes_per_sample + 512 + 16 * strips
}

/// True when `frames` frames of width × height px and `bytes_per_sample` would exceed
/// [`BIGTIFF_THRESHOLD_BYTES`] as one uncompressed file (the slice writers then use BigTIFF).
pub fn needs_bigtiff(width: usize, height: usize, frames: usize, bytes_per_sample: usize) -> bool {
    let per = estimated_page_bytes(width, height, bytes_per_sample as u64);
    (frames as u64).saturating_mul(per).saturating_add(16) > BIGTIFF_THRESHOLD_BYTES
}

enum AnyEncoder<W: Write + Seek> {
    Classic(TiffEncoder<W, TiffKindStandard>),
    Big(TiffEncoder<W, TiffKindBig>),
}

/// Encoder plus frame-size bookkeeping, generic over the byte sink.
struct CoreWriter<W: Write + Seek, T: Sample> {
    encoder: AnyEncoder<W>,
    /// (width, height) px of the first frame.
    shape: Option<(usize, usize)>,
    frames: usize,
    estimated_bytes: u64,
    /// Copy of a non-contiguous frame (reused).
    scratch: Vec<T>,
    failed: bool,
    /// Name of the sink for I/O errors.
    sink: PathBuf,
}

fn from_encoder(e: tiff::TiffError, sink: &Path) -> TiffError {
    match e {
        tiff::TiffError::IoError(source) => TiffError::Io {
            path: sink.to_path_buf(),
            source,
        },
        other => TiffError::Encode {
            reason: other.to_string(),
        },
    }
}

impl<W: Write + Seek, T: Sample> CoreWriter<W, T> {
    fn new(w: W, bigtiff: bool, sink: PathBuf) -> Result<Self, TiffError> {
        let encoder = if bigtiff {
            AnyEncoder::Big(TiffEncoder::new_big(w).map_err(|e| from_encoder(e, &sink))?)
        } else {
            AnyEncoder::Classic(TiffEncoder::new(w).map_err(|e| from_encoder(e, &sink))?)
        };
        Ok(CoreWriter {
            encoder,
            shape: None,
            frames: 0,
            estimated_bytes: 16,
            scratch: Vec::new(),
            failed: false,
            sink,
        })
    }

    /// Append one frame (rows = y, cols = x) as a new page.
    fn push(&mut self, frame: ArrayView2<T>) -> Result<(), TiffError> {
        if self.failed {
            return Err(TiffError::Aborted);
        }
        let page = self.frames;
        let (h, w) = frame.dim();
        if w == 0 || h == 0 {
            return Err(TiffError::InvalidFrame {
                page,
                reason: format!("it is {w}×{h} px; TIFF pages need width and height ≥ 1"),
            });
        }
        let (Ok(w32), Ok(h32)) = (u32::try_from(w), u32::try_from(h)) else {
            return Err(TiffError::InvalidFrame {
                page,
                reason: format!("{w}×{h} px exceeds TIFF's 32-bit dimensions"),
            });
        };
        if let Some(expected) = self.shape {
            if expected != (w, h) {
                return Err(TiffError::InconsistentFrameSize {
                    page,
                    expected,
                    got: (w, h),
                });
            }
        }
        let est = estimated_page_bytes(w, h, T::BYTES);
        let total = self.estimated_bytes.saturating_add(est);
        if matches!(self.encoder, AnyEncoder::Classic(_)) && total > CLASSIC_MAX_BYTES {
            return Err(TiffError::TooLarge {
                page,
                what: "classic-TIFF file size in bytes (write a BigTIFF instead)",
                value: total,
                limit: CLASSIC_MAX_BYTES,
            });
        }
        let data: &[T] = match frame.as_slice() {
            Some(s) => s,
            None => {
                self.scratch.clear();
                self.scratch.extend(frame.iter().copied());
                &self.scratch
            }
        };
        let result = match &mut self.encoder {
            AnyEncoder::Classic(e) => T::encode(e, w32, h32, data),
            AnyEncoder::Big(e) => T::encode(e, w32, h32, data),
        };
        if let Err(e) = result {
            self.failed = true;
            return Err(from_encoder(e, &self.sink));
        }
        self.shape = Some((w, h));
        self.frames += 1;
        self.estimated_bytes = total;
        Ok(())
    }
}

/// `Write + Seek` handle shared between the encoder and the writer that must flush and sync it at the end
/// (the tiff encoder offers no way to take its sink back).
struct SharedFile(Arc<Mutex<BufWriter<File>>>);

fn poisoned() -> io::Error {
    io::Error::other("file handle poisoned by an earlier panic")
}

impl Write for SharedFile {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.0.lock().map_err(|_| poisoned())?.write(buf)
    }
    fn write_all(&mut self, buf: &[u8]) -> io::Result<()> {
        self.0.lock().map_err(|_| poisoned())?.write_all(buf)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.0.lock().map_err(|_| poisoned())?.flush()
    }
}

impl Seek for SharedFile {
    fn seek(&mut self, pos: SeekFrom) -> io::Result<u64> {
        self.0.lock().map_err(|_| poisoned())?.seek(pos)
    }
}

/// Atomic file writer core: encoder on a temp file that `finish` syncs and renames onto `target`.
struct FileStackWriter<T: Sample> {
    // Field order = drop order: the encoder goes first, the temp path (which deletes the file) last.
    core: CoreWriter<SharedFile, T>,
    file: Arc<Mutex<BufWriter<File>>>,
    temp: TempPath,
    target: PathBuf,
}

impl<T: Sample> FileStackWriter<T> {
    fn create(target: &Path, bigtiff: bool) -> Result<Self, TiffError> {
        let io_err = |path: &Path, source| TiffError::Io {
            path: path.to_path_buf(),
            source,
        };
        let name = target.file_name().ok_or_else(|| {
            io_err(
                target,
                io::Error::new(
                    io::ErrorKind::InvalidInput,
                    "the output path has no file name",
                ),
            )
        })?;
        let dir = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p,
            _ => Path::new("."),
        };
        let prefix = format!(".{}.", name.to_string_lossy());
        let mut builder = tempfile::Builder::new();
        builder.prefix(&prefix).suffix(".tmp");
        #[cfg(unix)]
        {
            // Like File::create: 0o666 minus the umask (tempfile's default is 0o600).
            use std::os::unix::fs::PermissionsExt;
            builder.permissions(std::fs::Permissions::from_mode(0o666));
        }
        let named = builder.tempfile_in(dir).map_err(|e| io_err(dir, e))?;
        let (file, temp) = named.into_parts();
        let file = Arc::new(Mutex::new(BufWriter::with_capacity(1 << 20, file)));
        let core = CoreWriter::new(SharedFile(Arc::clone(&file)), bigtiff, target.to_path_buf())?;
        Ok(FileStackWriter {
            core,
            file,
            temp,
            target: target.to_path_buf(),
        })
    }

    fn push(&mut self, frame: ArrayView2<T>) -> Result<(), TiffError> {
        self.core.push(frame)
    }

    fn finish(self) -> Result<(), TiffError> {
        let FileStackWriter {
            core,
            file,
            temp,
            target,
        } = self;
        if core.failed {
            return Err(TiffError::Aborted);
        }
        if core.frames == 0 {
            return Err(TiffError::Empty);
        }
        drop(core);
        let io_err = |source| TiffError::Io {
            path: target.clone(),
            source,
        };
        let mutex = Arc::try_unwrap(file)
            .map_err(|_| io_err(io::Error::other("output file still shared by the encoder")))?;
        let buffered = mutex.into_inner().map_err(|_| io_err(poisoned()))?;
        let file = buffered.into_inner().map_err(|e| io_err(e.into_error()))?;
        file.sync_all().map_err(io_err)?;
        drop(file);
        temp.persist(&target).map_err(|e| io_err(e.error))?;
        // Make the rename durable; best effort (some filesystems refuse fsync on directories).
        #[cfg(unix)]
        if let Some(dir) = target.parent() {
            let dir = if dir.as_os_str().is_empty() {
                Path::new(".")
            } else {
                dir
            };
            if let Ok(d) = File::open(dir) {
                let _ = d.sync_all();
            }
        }
        Ok(())
    }
}

/// Streaming atomic writer of a u16 stack: `create`, `push` frames one by one, `finish` to publish.
///
/// Dropping it without `finish` (or after an error) deletes the temporary file; the destination is only
/// created or replaced by a successful `finish`.
pub struct StackWriterU16 {
    inner: FileStackWriter<u16>,
}

impl StackWriterU16 {
    /// Start a classic-TIFF stack at `path` (refuses to grow past 4 GB; see [`StackWriterU16::create_with`]).
    pub fn create(path: &Path) -> Result<Self, TiffError> {
        Self::create_with(path, false)
    }

    /// Start a stack at `path`, as BigTIFF when `bigtiff` is true.
    pub fn create_with(path: &Path, bigtiff: bool) -> Result<Self, TiffError> {
        Ok(StackWriterU16 {
            inner: FileStackWriter::create(path, bigtiff)?,
        })
    }

    /// Append one frame (rows = y, cols = x, ADU); all frames must have the first frame's size.
    pub fn push(&mut self, frame: ArrayView2<u16>) -> Result<(), TiffError> {
        self.inner.push(frame)
    }

    /// Number of frames written so far.
    pub fn frames(&self) -> usize {
        self.inner.core.frames
    }

    /// Flush, fsync and rename the stack into place. Err(Empty) if no frame was pushed.
    pub fn finish(self) -> Result<(), TiffError> {
        self.inner.finish()
    }
}

/// Streaming atomic writer of an f32 stack (same contract as [`StackWriterU16`]).
pub struct StackWriterF32 {
    inner: FileStackWriter<f32>,
}

impl StackWriterF32 {
    /// Start a classic-TIFF f32 stack at `path` (refuses to grow past 4 GB).
    pub fn create(path: &Path) -> Result<Self, TiffError> {
        Self::create_with(path, false)
    }

    /// Start an f32 stack at `path`, as BigTIFF when `bigtiff` is true.
    pub fn create_with(path: &Path, bigtiff: bool) -> Result<Self, TiffError> {
        Ok(StackWriterF32 {
            inner: FileStackWriter::create(path, bigtiff)?,
        })
    }

    /// Append one frame (rows = y, cols = x); all frames must have the first frame's size.
    pub fn push(&mut self, frame: ArrayView2<f32>) -> Result<(), TiffError> {
        self.inner.push(frame)
    }

    /// Number of frames written so far.
    pub fn frames(&self) -> usize {
        self.inner.core.frames
    }

    /// Flush, fsync and rename the stack into place. Err(Empty) if no frame was pushed.
    pub fn finish(self) -> Result<(), TiffError> {
        self.inner.finish()
    }
}

/// Check a frame list before touching the filesystem: non-empty, same sizes. Returns (width, height).
fn check_frames<T>(frames: &[Array2<T>]) -> Result<(usize, usize), TiffError> {
    let first = frames.first().ok_or(TiffError::Empty)?;
    let expected = (first.ncols(), first.nrows());
    for (page, f) in frames.iter().enumerate() {
        let got = (f.ncols(), f.nrows());
        if got != expected {
            return Err(TiffError::InconsistentFrameSize {
                page,
                expected,
                got,
            });
        }
    }
    Ok(expected)
}

fn write_stack_impl<T: Sample>(path: &Path, frames: &[Array2<T>]) -> Result<(), TiffError> {
    let (w, h) = check_frames(frames)?;
    let big = needs_bigtiff(w, h, frames.len(), T::BYTES as usize);
    let mut writer = FileStackWriter::<T>::create(path, big)?;
    for f in frames {
        writer.push(f.view())?;
    }
    writer.finish()
}

fn to_bytes_impl<T: Sample>(frames: &[Array2<T>]) -> Result<Vec<u8>, TiffError> {
    let (w, h) = check_frames(frames)?;
    let big = needs_bigtiff(w, h, frames.len(), T::BYTES as usize);
    let mut cursor = Cursor::new(Vec::new());
    {
        let mut core = CoreWriter::<_, T>::new(&mut cursor, big, PathBuf::from("<memory buffer>"))?;
        for f in frames {
            core.push(f.view())?;
        }
    }
    Ok(cursor.into_inner())
}

/// Atomically write `frames` (rows = y, cols = x, ADU) as an uncompressed multi-page u16 TIFF at `path`.
///
/// BigTIFF when the file would exceed [`BIGTIFF_THRESHOLD_BYTES`]. Errors: Empty, InconsistentFrameSize,
/// InvalidFrame (zero-sized), Io (directory missing, disk full, …); on error no file is created or changed.
pub fn write_stack_u16(path: &Path, frames: &[Array2<u16>]) -> Result<(), TiffError> {
    write_stack_impl(path, frames)
}

/// Atomically write `frames` as an uncompressed multi-page 32-bit float TIFF at `path` (see [`write_stack_u16`]).
pub fn write_stack_f32(path: &Path, frames: &[Array2<f32>]) -> Result<(), TiffError> {
    write_stack_impl(path, frames)
}

/// Encode `frames` as an uncompressed multi-page u16 TIFF in memory (for uploads and tests).
pub fn to_bytes_u16(frames: &[Array2<u16>]) -> Result<Vec<u8>, TiffError> {
    to_bytes_impl(frames)
}

/// Encode `frames` as an uncompressed multi-page 32-bit float TIFF in memory.
pub fn to_bytes_f32(frames: &[Array2<f32>]) -> Result<Vec<u8>, TiffError> {
    to_bytes_impl(frames)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::ShapeBuilder;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use tiff::encoder::compression::{Deflate, Lzw, Packbits};

    fn rng(seed: u64) -> ChaCha8Rng {
        ChaCha8Rng::seed_from_u64(seed)
    }

    /// `n` random u16 frames of h rows × w cols, including the extreme values 0 and 65535.
    fn random_u16_frames(n: usize, h: usize, w: usize, seed: u64) -> Vec<Array2<u16>> {
        let mut r = rng(seed);
        (0..n)
            .map(|_| {
                let mut f = Array2::from_shape_fn((h, w), |_| r.gen::<u16>());
                f[[0, 0]] = 0;
                f[[h - 1, w - 1]] = u16::MAX;
                f
            })
            .collect()
    }

    /// (width, height, row-major samples) per frame, for the tiff crate's encoder.
    fn pages<T: Copy>(frames: &[Array2<T>]) -> Vec<(u32, u32, Vec<T>)> {
        frames
            .iter()
            .map(|f| {
                (
                    f.ncols() as u32,
                    f.nrows() as u32,
                    f.iter().copied().collect(),
                )
            })
            .collect()
    }

    /// Encode pages with the tiff crate directly: an independent writer for reader tests.
    macro_rules! encode_with {
        ($color:ty, $pages:expr) => {{
            let mut c = Cursor::new(Vec::new());
            {
                let mut enc = TiffEncoder::new(&mut c).unwrap();
                for (w, h, data) in $pages.iter() {
                    enc.write_image::<$color>(*w, *h, &data[..]).unwrap();
                }
            }
            c.into_inner()
        }};
        ($color:ty, $pages:expr, big) => {{
            let mut c = Cursor::new(Vec::new());
            {
                let mut enc = TiffEncoder::new_big(&mut c).unwrap();
                for (w, h, data) in $pages.iter() {
                    enc.write_image::<$color>(*w, *h, &data[..]).unwrap();
                }
            }
            c.into_inner()
        }};
        ($color:ty, $pages:expr, compress $comp:expr) => {{
            let mut c = Cursor::new(Vec::new());
            {
                let mut enc = TiffEncoder::new(&mut c).unwrap();
                for (w, h, data) in $pages.iter() {
                    enc.write_image_with_compression::<$color, _>(*w, *h, $comp, &data[..])
                        .unwrap();
                }
            }
            c.into_inner()
        }};
    }

    /// A one-strip classic TIFF assembled byte by byte (independent of the tiff crate's encoder).
    /// Tags: width, height, bits, compression, photometric, strip offset, spp, rows/strip, byte count, format.
    #[allow(clippy::too_many_arguments)]
    fn handmade(
        big_endian: bool,
        width: u32,
        height: u32,
        bits: u16,
        format: u16,
        spp: u16,
        compression: u16,
        data: &[u8],
    ) -> Vec<u8> {
        let u16b = |v: u16| {
            if big_endian {
                v.to_be_bytes()
            } else {
                v.to_le_bytes()
            }
        };
        let u32b = |v: u32| {
            if big_endian {
                v.to_be_bytes()
            } else {
                v.to_le_bytes()
            }
        };
        let n_entries = 10u16;
        let data_offset = 8 + 2 + 12 * u32::from(n_entries) + 4;
        let photometric = if spp == 3 { 2 } else { 1 };
        let mut out = Vec::new();
        out.extend_from_slice(if big_endian { b"MM" } else { b"II" });
        out.extend_from_slice(&u16b(42));
        out.extend_from_slice(&u32b(8));
        out.extend_from_slice(&u16b(n_entries));
        let short = |out: &mut Vec<u8>, tag: u16, v: u16| {
            out.extend_from_slice(&u16b(tag));
            out.extend_from_slice(&u16b(3));
            out.extend_from_slice(&u32b(1));
            out.extend_from_slice(&u16b(v));
            out.extend_from_slice(&[0, 0]);
        };
        let long = |out: &mut Vec<u8>, tag: u16, v: u32| {
            out.extend_from_slice(&u16b(tag));
            out.extend_from_slice(&u16b(4));
            out.extend_from_slice(&u32b(1));
            out.extend_from_slice(&u32b(v));
        };
        long(&mut out, 256, width);
        long(&mut out, 257, height);
        short(&mut out, 258, bits);
        short(&mut out, 259, compression);
        short(&mut out, 262, photometric);
        long(&mut out, 273, data_offset);
        short(&mut out, 277, spp);
        long(&mut out, 278, height);
        long(&mut out, 279, data.len() as u32);
        short(&mut out, 339, format);
        out.extend_from_slice(&u32b(0));
        assert_eq!(out.len() as u32, data_offset);
        out.extend_from_slice(data);
        out
    }

    /// A classic TIFF with one page assembled byte by byte from `(tag, type, values, relative)` entries
    /// (sorted by tag; type 3 = SHORT, 4 = LONG). Values with `relative` set are offsets into `data` and get
    /// the data's file position added. Arrays that do not fit 4 bytes are stored after the directory.
    fn build_tiff(
        big_endian: bool,
        entries: &[(u16, u16, Vec<u32>, bool)],
        data: &[u8],
    ) -> Vec<u8> {
        let u16b = |v: u16| {
            if big_endian {
                v.to_be_bytes()
            } else {
                v.to_le_bytes()
            }
        };
        let u32b = |v: u32| {
            if big_endian {
                v.to_be_bytes()
            } else {
                v.to_le_bytes()
            }
        };
        let size = |ty: u16| if ty == 3 { 2 } else { 4 };
        let ifd_len = 2 + 12 * entries.len() + 4;
        let extra_len: usize = entries
            .iter()
            .map(|(_, ty, v, _)| {
                if v.len() * size(*ty) > 4 {
                    v.len() * size(*ty)
                } else {
                    0
                }
            })
            .sum();
        let data_start = (8 + ifd_len + extra_len) as u32;
        let mut out = Vec::new();
        out.extend_from_slice(if big_endian { b"MM" } else { b"II" });
        out.extend_from_slice(&u16b(42));
        out.extend_from_slice(&u32b(8));
        out.extend_from_slice(&u16b(entries.len() as u16));
        let mut extra = Vec::new();
        for (tag, ty, vals, rel) in entries {
            let vals: Vec<u32> = vals
                .iter()
                .map(|v| if *rel { v + data_start } else { *v })
                .collect();
            let mut bytes = Vec::new();
            for v in &vals {
                if *ty == 3 {
                    bytes.extend_from_slice(&u16b(*v as u16));
                } else {
                    bytes.extend_from_slice(&u32b(*v));
                }
            }
            out.extend_from_slice(&u16b(*tag));
            out.extend_from_slice(&u16b(*ty));
            out.extend_from_slice(&u32b(vals.len() as u32));
            if bytes.len() <= 4 {
                bytes.resize(4, 0);
                out.extend_from_slice(&bytes);
            } else {
                out.extend_from_slice(&u32b((8 + ifd_len + extra.len()) as u32));
                extra.extend_from_slice(&bytes);
            }
        }
        out.extend_from_slice(&u32b(0));
        out.extend_from_slice(&extra);
        assert_eq!(out.len() as u32, data_start);
        out.extend_from_slice(data);
        out
    }

    fn assert_frames_eq_u16(got: &[Array2<f32>], want: &[Array2<u16>]) {
        assert_eq!(got.len(), want.len(), "frame count");
        for (i, (g, w)) in got.iter().zip(want).enumerate() {
            assert_eq!(g.dim(), w.dim(), "frame {i} shape");
            for (a, b) in g.iter().zip(w.iter()) {
                assert_eq!(*a, f32::from(*b), "frame {i}");
            }
        }
    }

    fn dir_listing(dir: &Path) -> Vec<String> {
        let mut v: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .collect();
        v.sort();
        v
    }

    #[test]
    fn u16_round_trip_is_exact_multi_page_odd_size() {
        let frames = random_u16_frames(5, 23, 37, 1);
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("stack.tif");
        write_stack_u16(&path, &frames).unwrap();
        assert_frames_eq_u16(&read_stack(&path).unwrap(), &frames);
        let info = stack_info(&path).unwrap();
        assert_eq!(
            info,
            StackInfo {
                width: 37,
                height: 23,
                frames: Some(5),
                pixel_type: PixelType::U16,
                bigtiff: false
            }
        );
        // Same bytes through the in-memory path.
        let bytes = to_bytes_u16(&frames).unwrap();
        assert_eq!(bytes, std::fs::read(&path).unwrap());
        assert_frames_eq_u16(&read_stack_bytes(&bytes).unwrap(), &frames);
    }

    #[test]
    fn f32_round_trip_is_bit_exact_including_negatives_and_specials() {
        let mut r = rng(2);
        let specials = [
            -0.0f32,
            -1.5,
            -3.0e38,
            1.0e-42, // subnormal
            f32::MIN_POSITIVE,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
        ];
        let frames: Vec<Array2<f32>> = (0..3)
            .map(|k| {
                let mut f = Array2::from_shape_fn((23, 37), |_| r.gen_range(-1.0e4f32..1.0e4));
                for (i, s) in specials.iter().enumerate() {
                    f[[k, i]] = *s;
                }
                f
            })
            .collect();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.tif");
        write_stack_f32(&path, &frames).unwrap();
        let got = read_stack(&path).unwrap();
        assert_eq!(got.len(), 3);
        assert_eq!(
            FrameReader::open(&path).unwrap().pixel_type(),
            PixelType::F32
        );
        for (g, w) in got.iter().zip(&frames) {
            assert_eq!(g.dim(), w.dim());
            for (a, b) in g.iter().zip(w.iter()) {
                assert_eq!(a.to_bits(), b.to_bits());
            }
        }
        let bytes = to_bytes_f32(&frames).unwrap();
        let got2 = read_stack_bytes(&bytes).unwrap();
        assert!(got2[1]
            .iter()
            .zip(frames[1].iter())
            .all(|(a, b)| a.to_bits() == b.to_bits()));
    }

    #[test]
    fn u8_u32_i16_stacks_from_the_tiff_crate_read_correctly() {
        let mut r = rng(3);
        let u8f: Vec<Array2<u8>> = (0..3)
            .map(|_| Array2::from_shape_fn((7, 11), |_| r.gen::<u8>()))
            .collect();
        let bytes = encode_with!(colortype::Gray8, pages(&u8f));
        let got = read_stack_bytes(&bytes).unwrap();
        assert_eq!(
            FrameReader::from_bytes(&bytes).unwrap().pixel_type(),
            PixelType::U8
        );
        assert_eq!(got.len(), 3);
        for (g, w) in got.iter().zip(&u8f) {
            assert!(g.iter().zip(w.iter()).all(|(a, b)| *a == f32::from(*b)));
        }

        let mut u32f: Vec<Array2<u32>> = (0..2)
            .map(|_| Array2::from_shape_fn((5, 9), |_| r.gen::<u32>()))
            .collect();
        u32f[0][[0, 0]] = u32::MAX;
        u32f[0][[0, 1]] = 16_777_217; // 2^24 + 1: rounds to 2^24 in f32
        let bytes = encode_with!(colortype::Gray32, pages(&u32f));
        let got = read_stack_bytes(&bytes).unwrap();
        assert_eq!(
            FrameReader::from_bytes(&bytes).unwrap().pixel_type(),
            PixelType::U32
        );
        for (g, w) in got.iter().zip(&u32f) {
            assert!(g.iter().zip(w.iter()).all(|(a, b)| *a == *b as f32));
        }
        assert_eq!(got[0][[0, 1]], 16_777_216.0);
        assert_eq!(got[0][[0, 0]], 4_294_967_296.0);

        let i16f: Vec<Array2<i16>> = (0..2)
            .map(|_| Array2::from_shape_fn((4, 6), |_| r.gen::<i16>()))
            .collect();
        let bytes = encode_with!(colortype::GrayI16, pages(&i16f));
        let got = read_stack_bytes(&bytes).unwrap();
        assert_eq!(
            FrameReader::from_bytes(&bytes).unwrap().pixel_type(),
            PixelType::I16
        );
        for (g, w) in got.iter().zip(&i16f) {
            assert!(g.iter().zip(w.iter()).all(|(a, b)| *a == f32::from(*b)));
        }
        assert!(got.iter().flatten().any(|v| *v < 0.0));
    }

    #[test]
    fn lzw_deflate_packbits_stacks_decode_exactly() {
        // Smooth-ish data so the compressors actually compress; plus noise.
        let mut r = rng(4);
        let frames: Vec<Array2<u16>> = (0..3)
            .map(|k| {
                Array2::from_shape_fn((23, 37), |(y, x)| {
                    (100 * k + 3 * y + x) as u16 + r.gen_range(0..4u16)
                })
            })
            .collect();
        let p = pages(&frames);
        let lzw = encode_with!(colortype::Gray16, p, compress Lzw);
        let deflate = encode_with!(colortype::Gray16, p, compress Deflate::default());
        let packbits = encode_with!(colortype::Gray16, p, compress Packbits);
        for bytes in [&lzw, &deflate, &packbits] {
            assert_frames_eq_u16(&read_stack_bytes(bytes).unwrap(), &frames);
        }
        let raw = to_bytes_u16(&frames).unwrap();
        assert!(lzw.len() < raw.len() && deflate.len() < raw.len());
    }

    #[test]
    fn bigtiff_reads_and_writes() {
        let frames = random_u16_frames(3, 23, 37, 5);
        let bytes = encode_with!(colortype::Gray16, pages(&frames), big);
        assert_eq!(&bytes[..4], b"II\x2b\x00");
        assert_frames_eq_u16(&read_stack_bytes(&bytes).unwrap(), &frames);
        let info = stack_info_bytes(&bytes).unwrap();
        assert!(info.bigtiff);
        assert_eq!(info.frames, Some(3));

        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("big.tif");
        let mut w = StackWriterU16::create_with(&path, true).unwrap();
        for f in &frames {
            w.push(f.view()).unwrap();
        }
        assert_eq!(w.frames(), 3);
        w.finish().unwrap();
        assert!(FrameReader::open(&path).unwrap().is_bigtiff());
        assert_eq!(count_frames(&path).unwrap(), 3);
        assert_frames_eq_u16(&read_stack(&path).unwrap(), &frames);
    }

    #[test]
    fn big_endian_files_read_correctly() {
        // 3 × 2 px u16, stored big-endian.
        let vals: [u16; 6] = [1, 258, 65535, 0, 4660, 43981];
        let data: Vec<u8> = vals.iter().flat_map(|v| v.to_be_bytes()).collect();
        let bytes = handmade(true, 3, 2, 16, 1, 1, 1, &data);
        let got = read_stack_bytes(&bytes).unwrap();
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].dim(), (2, 3));
        let want: Vec<f32> = vals.iter().map(|&v| f32::from(v)).collect();
        assert_eq!(got[0].iter().copied().collect::<Vec<_>>(), want);
        // And f32 big-endian.
        let fv: [f32; 2] = [-2.5, 1.0e6];
        let data: Vec<u8> = fv.iter().flat_map(|v| v.to_be_bytes()).collect();
        let got = read_stack_bytes(&handmade(true, 2, 1, 32, 3, 1, 1, &data)).unwrap();
        assert_eq!(got[0].iter().copied().collect::<Vec<_>>(), fv.to_vec());
    }

    #[test]
    fn streaming_reuses_the_callers_buffer() {
        let frames = random_u16_frames(4, 23, 37, 6);
        let bytes = to_bytes_u16(&frames).unwrap();
        let mut reader = FrameReader::new(Cursor::new(bytes.clone())).unwrap();
        assert_eq!((reader.width(), reader.height()), (37, 23));
        let mut out = Array2::<f32>::zeros((23, 37));
        let ptr = out.as_ptr();
        for want in &frames {
            assert!(reader.next_frame_into(&mut out).unwrap());
            assert_eq!(out.as_ptr(), ptr, "buffer was reallocated");
            assert!(out
                .iter()
                .zip(want.iter())
                .all(|(a, b)| *a == f32::from(*b)));
        }
        assert!(!reader.next_frame_into(&mut out).unwrap());
        assert!(!reader.next_frame_into(&mut out).unwrap(), "end is sticky");
        assert_eq!(reader.frames_read(), 4);

        // A wrongly shaped buffer is resized; a column-major one is filled in logical order.
        let mut reader = FrameReader::from_bytes(&bytes).unwrap();
        let mut wrong = Array2::<f32>::zeros((2, 2));
        assert!(reader.next_frame_into(&mut wrong).unwrap());
        assert_eq!(wrong.dim(), (23, 37));
        let mut fortran = Array2::<f32>::zeros((23, 37).f());
        assert!(reader.next_frame_into(&mut fortran).unwrap());
        assert!(fortran
            .iter()
            .zip(frames[1].iter())
            .all(|(a, b)| *a == f32::from(*b)));
        assert_eq!(fortran[[5, 30]], f32::from(frames[1][[5, 30]]));
    }

    #[test]
    fn inconsistent_page_sizes_are_an_error() {
        let a = Array2::<u16>::from_elem((10, 10), 7);
        let b = Array2::<u16>::from_elem((10, 11), 9); // 11 wide, 10 high
        let bytes = encode_with!(colortype::Gray16, pages(&[a.clone(), b]));
        let mut reader = FrameReader::from_bytes(&bytes).unwrap();
        let mut out = Array2::zeros((10, 10));
        assert!(reader.next_frame_into(&mut out).unwrap());
        match reader.next_frame_into(&mut out) {
            Err(TiffError::InconsistentFrameSize {
                page: 1,
                expected: (10, 10),
                got: (11, 10),
            }) => {}
            other => panic!("expected InconsistentFrameSize, got {other:?}"),
        }
        assert!(matches!(
            reader.next_frame_into(&mut out),
            Err(TiffError::Aborted)
        ));
        assert!(matches!(
            read_stack_bytes(&bytes),
            Err(TiffError::InconsistentFrameSize { page: 1, .. })
        ));
        // The writers refuse the same thing before creating anything.
        let dir = tempfile::tempdir().unwrap();
        let err = write_stack_u16(&dir.path().join("x.tif"), &[a, Array2::zeros((11, 10))]);
        assert!(matches!(
            err,
            Err(TiffError::InconsistentFrameSize { page: 1, .. })
        ));
        assert!(dir_listing(dir.path()).is_empty());
    }

    /// Decode `bytes` fully; Ok(frame count) or Err. A panic escaping here fails the test.
    fn try_read(bytes: &[u8]) -> Result<usize, TiffError> {
        let frames = read_stack_bytes(bytes)?;
        let shape = frames[0].dim();
        assert!(frames.iter().all(|f| f.dim() == shape));
        let _ = count_frames_bytes(bytes);
        let _ = stack_info_bytes(bytes);
        Ok(frames.len())
    }

    #[test]
    fn empty_and_random_inputs_are_errors() {
        assert!(matches!(
            read_stack_bytes(&[]),
            Err(TiffError::NotTiff { .. })
        ));
        assert!(matches!(
            count_frames_bytes(&[]),
            Err(TiffError::NotTiff { .. })
        ));
        let dir = tempfile::tempdir().unwrap();
        let empty = dir.path().join("empty.tif");
        std::fs::write(&empty, b"").unwrap();
        assert!(matches!(read_stack(&empty), Err(TiffError::NotTiff { .. })));
        assert!(matches!(
            read_stack(&dir.path().join("missing.tif")),
            Err(TiffError::Io { .. })
        ));
        assert!(matches!(
            read_stack_bytes(b"II*\0"),
            Err(TiffError::NotTiff { .. })
        ));
        assert!(matches!(
            read_stack_bytes(b"II*\0\0\0\0\0"),
            Err(TiffError::Empty)
        ));

        let mut r = rng(7);
        for len in [1usize, 2, 3, 7, 8, 9, 16, 100, 1000, 10_000] {
            for _ in 0..20 {
                let mut b: Vec<u8> = (0..len).map(|_| r.gen()).collect();
                assert!(try_read(&b).is_err(), "random {len} bytes accepted");
                // With a valid header the parser goes further; must still fail cleanly.
                if len >= 8 {
                    b[..4].copy_from_slice(if r.gen() { b"II*\0" } else { b"MM\0*" });
                    let _ = try_read(&b);
                }
                if len >= 16 {
                    b[..8].copy_from_slice(b"II+\0\x08\0\0\0");
                    let _ = try_read(&b);
                }
            }
        }
    }

    #[test]
    fn truncated_files_are_errors_at_every_length() {
        let frames = random_u16_frames(3, 23, 37, 8);
        for bytes in [
            to_bytes_u16(&frames).unwrap(),
            encode_with!(colortype::Gray16, pages(&frames), big),
            encode_with!(colortype::Gray16, pages(&frames), compress Lzw),
            encode_with!(colortype::Gray16, pages(&frames), compress Deflate::default()),
            encode_with!(colortype::Gray16, pages(&frames), compress Packbits),
        ] {
            assert_eq!(try_read(&bytes).unwrap(), 3);
            let mut tested = 0;
            for len in (0..bytes.len())
                .step_by(37)
                .chain(bytes.len() - 8..bytes.len())
            {
                // Every prefix misses at least the last directory's next-page pointer.
                assert!(
                    try_read(&bytes[..len]).is_err(),
                    "prefix of {len} bytes accepted"
                );
                tested += 1;
            }
            assert!(tested > 20);
        }
    }

    #[test]
    fn single_byte_corruptions_never_panic() {
        let frames = random_u16_frames(3, 23, 37, 9);
        let smooth: Vec<Array2<u16>> = (0..3)
            .map(|k| Array2::from_shape_fn((23, 37), |(y, x)| (k * 50 + y * 3 + x) as u16))
            .collect();
        let files = [
            to_bytes_u16(&frames).unwrap(),
            encode_with!(colortype::Gray16, pages(&frames), big),
            encode_with!(colortype::Gray16, pages(&smooth), compress Lzw),
            encode_with!(colortype::Gray16, pages(&smooth), compress Deflate::default()),
            encode_with!(colortype::Gray16, pages(&smooth), compress Packbits),
        ];
        let mut r = rng(10);
        let (mut ok, mut err) = (0, 0);
        for bytes in &files {
            for _ in 0..300 {
                let mut b = bytes.clone();
                let pos = r.gen_range(0..b.len());
                let new = r.gen::<u8>();
                b[pos] = new;
                match try_read(&b) {
                    Ok(n) => {
                        assert!((1..=3).contains(&n));
                        ok += 1;
                    }
                    Err(_) => err += 1,
                }
            }
            // Also corrupt the directories specifically (they sit after each page's data).
            for _ in 0..100 {
                let mut b = bytes.clone();
                let pos = b.len() - 1 - r.gen_range(0..200.min(b.len()));
                b[pos] ^= 1 << r.gen_range(0..8);
                let _ = try_read(&b);
            }
        }
        eprintln!("single-byte corruptions: {ok} read, {err} rejected");
        assert!(ok > 0 && err > 0, "ok {ok}, err {err}");
    }

    #[test]
    fn limits_refuse_huge_headers_before_allocating() {
        // Claims 100000 × 100000 u16 (20 GB) with 4 bytes of data.
        let bytes = handmade(false, 100_000, 100_000, 16, 1, 1, 1, &[0; 4]);
        match FrameReader::from_bytes(&bytes) {
            Err(TiffError::TooLarge {
                page: 0,
                what,
                value: 100_000,
                limit: 8192,
            }) => assert!(what.contains("width")),
            other => panic!("expected TooLarge, got {:?}", other.err()),
        }
        let tall = handmade(false, 10, 100_000, 16, 1, 1, 1, &[0; 4]);
        assert!(matches!(
            read_stack_bytes(&tall),
            Err(TiffError::TooLarge { what, .. }) if what.contains("height")
        ));
        // Custom limits on a valid file.
        let frames = random_u16_frames(5, 23, 37, 11);
        let bytes = to_bytes_u16(&frames).unwrap();
        let narrow = ReadLimits {
            max_width: 36,
            ..ReadLimits::default()
        };
        assert!(matches!(
            read_stack_bytes_with_limits(&bytes, &narrow),
            Err(TiffError::TooLarge {
                value: 37,
                limit: 36,
                ..
            })
        ));
        let two = ReadLimits {
            max_frames: 2,
            ..ReadLimits::default()
        };
        assert!(matches!(
            read_stack_bytes_with_limits(&bytes, &two),
            Err(TiffError::TooLarge {
                page: 2,
                value: 3,
                limit: 2,
                ..
            })
        ));
        assert!(matches!(
            count_frames_in(&mut Cursor::new(&bytes), &two),
            Err(TiffError::TooLarge { value: 3, .. })
        ));
        let mut reader = FrameReader::with_limits(Cursor::new(&bytes[..]), two).unwrap();
        let mut out = Array2::zeros((23, 37));
        assert!(reader.next_frame_into(&mut out).unwrap());
        assert!(reader.next_frame_into(&mut out).unwrap());
        assert!(reader.next_frame_into(&mut out).is_err());
    }

    #[test]
    fn atomic_writer_leaves_no_temp_file() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.tif");
        let a = random_u16_frames(2, 23, 37, 12);
        write_stack_u16(&path, &a).unwrap();
        assert_eq!(dir_listing(dir.path()), vec!["out.tif".to_string()]);
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let mode = std::fs::metadata(&path).unwrap().permissions().mode();
            assert_eq!(mode & 0o600, 0o600, "owner read/write");
        }

        // Directory does not exist: error, nothing created anywhere.
        let missing = dir.path().join("no_such_dir").join("out.tif");
        assert!(matches!(
            write_stack_u16(&missing, &a),
            Err(TiffError::Io { .. })
        ));
        assert!(matches!(
            StackWriterF32::create(&missing),
            Err(TiffError::Io { .. })
        ));
        assert_eq!(dir_listing(dir.path()), vec!["out.tif".to_string()]);

        // A failed overwrite leaves the old file intact.
        let bad = vec![Array2::<u16>::zeros((23, 37)), Array2::zeros((0, 37))];
        assert!(matches!(
            write_stack_u16(&path, &bad),
            Err(TiffError::InconsistentFrameSize { .. })
        ));
        let zero = vec![Array2::<u16>::zeros((0, 37))];
        assert!(matches!(
            write_stack_u16(&path, &zero),
            Err(TiffError::InvalidFrame { page: 0, .. })
        ));
        assert!(matches!(write_stack_u16(&path, &[]), Err(TiffError::Empty)));
        assert_frames_eq_u16(&read_stack(&path).unwrap(), &a);
        assert_eq!(dir_listing(dir.path()), vec!["out.tif".to_string()]);

        // Streaming writer: an error mid-stream, then drop without finish -> temp removed, old file kept.
        let mut w = StackWriterU16::create(&path).unwrap();
        w.push(a[0].view()).unwrap();
        assert_eq!(
            dir_listing(dir.path()).len(),
            2,
            "temp file exists while writing"
        );
        assert!(matches!(
            w.push(Array2::<u16>::zeros((5, 5)).view()),
            Err(TiffError::InconsistentFrameSize { page: 1, .. })
        ));
        w.push(a[1].view()).unwrap(); // validation errors do not poison the writer
        drop(w);
        assert_eq!(dir_listing(dir.path()), vec!["out.tif".to_string()]);
        assert_frames_eq_u16(&read_stack(&path).unwrap(), &a);

        // Finish with no frames -> Empty, nothing left.
        let other = dir.path().join("other.tif");
        let w = StackWriterU16::create(&other).unwrap();
        assert!(matches!(w.finish(), Err(TiffError::Empty)));
        assert_eq!(dir_listing(dir.path()), vec!["out.tif".to_string()]);

        // A successful streaming overwrite replaces the content.
        let b = random_u16_frames(3, 23, 37, 13);
        let mut w = StackWriterU16::create(&path).unwrap();
        for f in &b {
            w.push(f.view()).unwrap();
        }
        w.finish().unwrap();
        assert_frames_eq_u16(&read_stack(&path).unwrap(), &b);
        assert_eq!(dir_listing(dir.path()), vec!["out.tif".to_string()]);
    }

    #[test]
    fn streaming_writer_accepts_non_contiguous_views() {
        let base = random_u16_frames(2, 37, 23, 14); // 37 rows × 23 cols
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.tif");
        let mut w = StackWriterU16::create(&path).unwrap();
        for f in &base {
            w.push(f.t()).unwrap(); // 23 rows × 37 cols, column-major view
        }
        w.finish().unwrap();
        let got = read_stack(&path).unwrap();
        let want: Vec<Array2<u16>> = base.iter().map(|f| f.t().to_owned()).collect();
        assert_frames_eq_u16(&got, &want);

        let fl: Vec<Array2<f32>> = vec![Array2::from_shape_fn((4, 3), |(y, x)| {
            y as f32 - x as f32 * 0.5
        })];
        let fpath = dir.path().join("f.tif");
        let mut w = StackWriterF32::create(&fpath).unwrap();
        w.push(fl[0].slice_axis(ndarray::Axis(1), ndarray::Slice::new(0, None, 2)))
            .unwrap();
        w.finish().unwrap();
        let got = read_stack(&fpath).unwrap();
        assert_eq!(
            got[0],
            fl[0].slice_axis(ndarray::Axis(1), ndarray::Slice::new(0, None, 2))
        );
    }

    #[test]
    fn multi_file_reader_chains_and_rejects_mismatches() {
        let dir = tempfile::tempdir().unwrap();
        let parts = [
            random_u16_frames(2, 23, 37, 20),
            random_u16_frames(3, 23, 37, 21),
            random_u16_frames(1, 23, 37, 22),
        ];
        let paths: Vec<PathBuf> = (0..3)
            .map(|i| dir.path().join(format!("p{i}.tif")))
            .collect();
        for (p, f) in paths.iter().zip(&parts) {
            write_stack_u16(p, f).unwrap();
        }
        let mut m = MultiFileReader::open(&paths).unwrap();
        assert_eq!((m.width(), m.height(), m.file_count()), (37, 23, 3));
        let all: Vec<&Array2<u16>> = parts.iter().flatten().collect();
        let mut out = Array2::zeros((23, 37));
        for (i, want) in all.iter().enumerate() {
            assert!(m.next_frame_into(&mut out).unwrap(), "frame {i}");
            assert!(
                out.iter()
                    .zip(want.iter())
                    .all(|(a, b)| *a == f32::from(*b)),
                "frame {i}"
            );
        }
        assert!(!m.next_frame_into(&mut out).unwrap());
        assert_eq!((m.frames_read(), m.current_file()), (6, 3));

        // A file of another frame size is refused at open.
        let odd = dir.path().join("odd.tif");
        write_stack_u16(&odd, &random_u16_frames(1, 24, 37, 23)).unwrap();
        let mixed = [paths[0].clone(), odd.clone()];
        match MultiFileReader::open(&mixed) {
            Err(TiffError::InFile {
                index: 1, source, ..
            }) => assert!(matches!(
                *source,
                TiffError::InconsistentFrameSize {
                    expected: (37, 23),
                    got: (37, 24),
                    ..
                }
            )),
            other => panic!("expected InFile mismatch, got {:?}", other.err()),
        }
        assert!(matches!(
            MultiFileReader::open::<PathBuf>(&[]),
            Err(TiffError::Empty)
        ));
        let with_missing = [paths[0].clone(), dir.path().join("nope.tif")];
        assert!(matches!(
            MultiFileReader::open(&with_missing),
            Err(TiffError::Io { .. })
        ));
        // Frame limit counts across files.
        let lim = ReadLimits {
            max_frames: 4,
            ..ReadLimits::default()
        };
        let mut m = MultiFileReader::open_with_limits(&paths, lim).unwrap();
        let mut n = 0;
        let res = loop {
            match m.next_frame_into(&mut out) {
                Ok(true) => n += 1,
                other => break other,
            }
        };
        assert_eq!(n, 4);
        assert!(matches!(res, Err(TiffError::InFile { index: 1, .. })));
        assert!(matches!(
            m.next_frame_into(&mut out),
            Err(TiffError::Aborted)
        ));
    }

    #[test]
    fn tiled_pages_decode_with_edge_padding_discarded() {
        // 37 × 23 px u16 in 16 × 16 tiles: 3 across, 2 down, right and bottom tiles padded with 0xABCD.
        let (w, h, t) = (37usize, 23usize, 16usize);
        let value = |y: usize, x: usize| (y * 1000 + x) as u16;
        let mut data = Vec::new();
        let mut offsets = Vec::new();
        for ty in 0..2 {
            for tx in 0..3 {
                offsets.push(data.len() as u32);
                for r in 0..t {
                    for c in 0..t {
                        let (y, x) = (ty * t + r, tx * t + c);
                        let v = if y < h && x < w { value(y, x) } else { 0xABCD };
                        data.extend_from_slice(&v.to_le_bytes());
                    }
                }
            }
        }
        let entries = vec![
            (256, 4, vec![w as u32], false),
            (257, 4, vec![h as u32], false),
            (258, 3, vec![16], false),
            (259, 3, vec![1], false),
            (262, 3, vec![1], false),
            (277, 3, vec![1], false),
            (322, 4, vec![t as u32], false),
            (323, 4, vec![t as u32], false),
            (324, 4, offsets, true),
            (325, 4, vec![(t * t * 2) as u32; 6], false),
        ];
        let bytes = build_tiff(false, &entries, &data);
        let got = read_stack_bytes(&bytes).unwrap();
        assert_eq!(got.len(), 1);
        assert_eq!(got[0].dim(), (h, w));
        for ((y, x), v) in got[0].indexed_iter() {
            assert_eq!(*v, f32::from(value(y, x)), "pixel ({y}, {x})");
        }
        // Fuzz the tiled file too: 1-4 random byte changes, 400 times.
        let mut r = rng(30);
        for _ in 0..400 {
            let mut b = bytes.clone();
            for _ in 0..r.gen_range(1..=4) {
                let pos = r.gen_range(0..b.len().min(400));
                b[pos] = r.gen();
            }
            let _ = try_read(&b);
        }
    }

    #[test]
    fn multi_strip_big_endian_pages_with_horizontal_predictor() {
        // 37 × 23 px u16, big-endian, 5 rows per strip (last strip 3 rows), horizontal differencing.
        let (w, h, rps) = (37usize, 23usize, 5usize);
        let mut r = rng(31);
        let img = Array2::from_shape_fn((h, w), |_| r.gen::<u16>());
        let mut data = Vec::new();
        let (mut offsets, mut counts) = (Vec::new(), Vec::new());
        for s in 0..h.div_ceil(rps) {
            offsets.push(data.len() as u32);
            let start = data.len();
            for y in s * rps..((s + 1) * rps).min(h) {
                for x in 0..w {
                    let d = if x == 0 {
                        img[[y, 0]]
                    } else {
                        img[[y, x]].wrapping_sub(img[[y, x - 1]])
                    };
                    data.extend_from_slice(&d.to_be_bytes());
                }
            }
            counts.push((data.len() - start) as u32);
        }
        assert_eq!(offsets.len(), 5);
        let entries = vec![
            (256, 4, vec![w as u32], false),
            (257, 4, vec![h as u32], false),
            (258, 3, vec![16], false),
            (259, 3, vec![1], false),
            (262, 3, vec![1], false),
            (273, 4, offsets, true),
            (277, 3, vec![1], false),
            (278, 4, vec![rps as u32], false),
            (279, 4, counts, false),
            (317, 3, vec![2], false),
        ];
        let bytes = build_tiff(true, &entries, &data);
        assert_frames_eq_u16(&read_stack_bytes(&bytes).unwrap(), &[img]);
        // And a two-strip frame from the tiff crate's own encoder (strips of ~1 MB).
        let big = random_u16_frames(1, 700, 800, 32);
        let bytes = encode_with!(colortype::Gray16, pages(&big));
        assert_frames_eq_u16(&read_stack_bytes(&bytes).unwrap(), &big);
    }

    #[test]
    fn decoder_panics_become_corrupt_errors() {
        let r: Result<(), TiffError> = guarded(4, || panic!("simulated decoder bug"));
        match r {
            Err(TiffError::Corrupt { page: 4, reason }) => {
                assert!(reason.contains("simulated decoder bug"))
            }
            other => panic!("expected Corrupt, got {other:?}"),
        }
        let r: Result<u8, TiffError> = guarded(0, || Ok(3));
        assert_eq!(r.unwrap(), 3);
    }

    #[test]
    fn ten_thousand_pages_stream() {
        let n = 10_000usize;
        let frames: Vec<Array2<u16>> = (0..n)
            .map(|i| Array2::from_shape_fn((3, 4), |(y, x)| (i + y * 4 + x) as u16))
            .collect();
        let bytes = to_bytes_u16(&frames).unwrap();
        assert_eq!(count_frames_bytes(&bytes).unwrap(), n);
        let mut reader = FrameReader::from_bytes(&bytes).unwrap();
        let mut out = Array2::zeros((3, 4));
        let mut k = 0usize;
        while reader.next_frame_into(&mut out).unwrap() {
            assert_eq!(out[[0, 0]], k as f32);
            assert_eq!(out[[2, 3]], (k + 11) as f32);
            k += 1;
        }
        assert_eq!(k, n);
    }

    #[test]
    fn preview_pages_are_skipped() {
        let full = Array2::from_shape_fn((6, 8), |(y, x)| (y * 8 + x) as u16);
        let thumb: Vec<u16> = vec![9; 12];
        let mut c = Cursor::new(Vec::new());
        {
            let mut enc = TiffEncoder::new(&mut c).unwrap();
            let data: Vec<u16> = full.iter().copied().collect();
            enc.write_image::<colortype::Gray16>(8, 6, &data).unwrap();
            let mut img = enc.new_image::<colortype::Gray16>(4, 3).unwrap();
            img.encoder().write_tag(Tag::NewSubfileType, 1u32).unwrap();
            img.write_data(&thumb).unwrap();
            enc.write_image::<colortype::Gray16>(8, 6, &data).unwrap();
        }
        let bytes = c.into_inner();
        let got = read_stack_bytes(&bytes).unwrap();
        assert_eq!(got.len(), 2);
        assert_frames_eq_u16(&got, &[full.clone(), full]);
        assert_eq!(count_frames_bytes(&bytes).unwrap(), 2);
    }

    #[test]
    fn colour_and_unsupported_formats_are_refused_clearly() {
        let rgb: Vec<u8> = vec![1; 4 * 3 * 3];
        let bytes = {
            let mut c = Cursor::new(Vec::new());
            TiffEncoder::new(&mut c)
                .unwrap()
                .write_image::<colortype::RGB8>(4, 3, &rgb)
                .unwrap();
            c.into_inner()
        };
        assert!(matches!(
            read_stack_bytes(&bytes),
            Err(TiffError::NotGrayscale {
                samples_per_pixel: 3,
                page: 0,
                ..
            })
        ));
        let f64s: Vec<f64> = vec![1.0; 6];
        let bytes = {
            let mut c = Cursor::new(Vec::new());
            TiffEncoder::new(&mut c)
                .unwrap()
                .write_image::<colortype::Gray64Float>(3, 2, &f64s)
                .unwrap();
            c.into_inner()
        };
        match read_stack_bytes(&bytes) {
            Err(TiffError::UnsupportedPixelType { description, .. }) => {
                assert_eq!(description, "64-bit floating point")
            }
            other => panic!("{other:?}"),
        }
        let twelve = handmade(false, 2, 2, 12, 1, 1, 1, &[0; 6]);
        match read_stack_bytes(&twelve) {
            Err(TiffError::UnsupportedPixelType { description, .. }) => {
                assert_eq!(description, "12-bit unsigned integer")
            }
            other => panic!("{other:?}"),
        }
        let jpeg = handmade(false, 2, 2, 8, 1, 1, 7, &[0; 4]);
        assert!(matches!(
            read_stack_bytes(&jpeg),
            Err(TiffError::Unsupported { .. })
        ));
        assert!(TiffError::Empty.is_data_error());
        assert!(!TiffError::Aborted.is_data_error());
    }

    #[test]
    fn bigtiff_threshold_and_size_estimate() {
        // 1024² u16: 2 MiB pixels + ≤ 512 B directory + 3 strips (489 rows each) × 16 B.
        let per = 1024 * 1024 * 2 + 512 + 3 * 16;
        assert_eq!(estimated_page_bytes(1024, 1024, 2), per);
        let n_max = (BIGTIFF_THRESHOLD_BYTES - 16) / per;
        assert!(!needs_bigtiff(1024, 1024, n_max as usize, 2));
        assert!(needs_bigtiff(1024, 1024, n_max as usize + 1, 2));
        assert_eq!(n_max, 1668);
        // The estimate bounds the real file size from above, and not by much.
        for (h, w, n) in [(23usize, 37usize, 3usize), (700, 800, 2), (1, 1, 50)] {
            let frames: Vec<Array2<u16>> = (0..n).map(|_| Array2::zeros((h, w))).collect();
            let real = to_bytes_u16(&frames).unwrap().len() as u64;
            let est = 16 + n as u64 * estimated_page_bytes(w, h, 2);
            let pixels = (n * w * h * 2) as u64;
            assert!(
                real <= est && real > pixels,
                "{h}×{w}×{n}: real {real}, est {est}"
            );
        }
    }

    #[test]
    fn array_source_streams_frames() {
        let frames = vec![Array2::<f32>::ones((2, 3)), Array2::zeros((2, 3))];
        let mut s = ArraySource::new(&frames).unwrap();
        let mut out = Array2::zeros((1, 1));
        assert!(s.next_frame_into(&mut out).unwrap());
        assert_eq!(out, frames[0]);
        assert!(s.next_frame_into(&mut out).unwrap());
        assert_eq!(out, frames[1]);
        assert!(!s.next_frame_into(&mut out).unwrap());
        assert!(ArraySource::new(&[]).is_err());
        let bad = vec![Array2::<f32>::ones((2, 3)), Array2::zeros((3, 2))];
        assert!(matches!(
            ArraySource::new(&bad),
            Err(TiffError::InconsistentFrameSize { page: 1, .. })
        ));
    }
}
