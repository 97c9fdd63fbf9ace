//! Decoding one page through the `tiff` crate, safely: the page header is validated (grayscale, a
//! supported sample type and compression) and checked against [`ReadLimits`] before any frame-sized buffer
//! is allocated, strips and tiles are decoded into a reused typed buffer and converted to `f32` ADU.
//!
//! The `tiff` crate's own limits bound tag arrays, but the crate (0.9) contains `assert!`, `unwrap`,
//! `expect` and slice indexing on paths reachable from file contents (e.g. the LZW reader asserts on its
//! internal state; chunk geometry uses `expect`), so every call into the decoder runs inside
//! [`std::panic::catch_unwind`] ([`guarded`]) and a panic becomes [`TiffError::Corrupt`]. (The default panic
//! hook still prints the message to stderr; this requires the default `panic = "unwind"` strategy.)

use std::io::{self, Read, Seek};
use std::panic::{catch_unwind, AssertUnwindSafe};

use ndarray::Array2;
use tiff::decoder::{ChunkType, Decoder, DecodingBuffer};
use tiff::tags::Tag;

use super::{PixelType, ReadLimits, TiffError, SUBFILE_SKIP_MASK};

/// Translate a `tiff` crate error at `page` into ours.
pub(super) fn from_decoder(e: tiff::TiffError, page: usize) -> TiffError {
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
pub(super) fn guarded<T>(
    page: usize,
    f: impl FnOnce() -> Result<T, TiffError>,
) -> Result<T, TiffError> {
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

/// Reusable per-page sample buffer, typed like the page's samples.
pub(super) enum Scratch {
    None,
    U8(Vec<u8>),
    U16(Vec<u16>),
    I16(Vec<i16>),
    U32(Vec<u32>),
    F32(Vec<f32>),
}

impl Scratch {
    /// Make the buffer hold `len` samples of `ty`, reallocating only if the type or length changed.
    pub(super) fn ensure(&mut self, ty: PixelType, len: usize) {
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
    pub(super) fn tail(&mut self, start: usize) -> Option<DecodingBuffer<'_>> {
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
    pub(super) fn convert_into(&self, out: &mut Array2<f32>) {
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

/// What the header of one page says, validated.
pub(super) struct PageInfo {
    /// Frame width in px.
    pub(super) width: usize,
    /// Frame height in px.
    pub(super) height: usize,
    /// Sample type of the page.
    pub(super) pixel_type: PixelType,
}

/// Check the loaded page's header: None for a preview/mask page, else its size and sample type.
pub(super) fn inspect_page<R: Read + Seek>(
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
pub(super) fn decode_page<R: Read + Seek>(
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
