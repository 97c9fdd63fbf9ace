//! Decoding a live session's batch of frames: a (multi-page) TIFF, or raw little-endian u16 frames whose
//! size the query gives. The decoder is a plain function of the body so that it can be fuzzed
//! (`fuzz/fuzz_targets/`).
//!
//! Bombs: a small compressed TIFF may declare huge pages. Every page's declared size is checked against
//! the session's frame size before any pixel is decoded (the reader compares each page's header with the
//! first one's before decoding it), and the frames of one batch may not decode to more than
//! [`BatchLimits::max_decoded_bytes`]; each frame's buffer is reserved fallibly, so an allocation that
//! fails is a 413, not an abort.

use std::io::Cursor;

use ndarray::Array2;

use super::error::{ApiError, ApiResult};
use super::request::dim;
use crate::io::tiff::{FrameReader, ReadLimits};

/// What a batch may decode to: the read limits, the frame size it must have and a decoded-bytes budget.
#[derive(Debug, Clone, Copy)]
pub struct BatchLimits {
    /// Frame size and count limits of every upload.
    pub read: ReadLimits,
    /// The (width, height) in px every frame must have (the session's calibration), if known.
    pub frame_size: Option<(usize, usize)>,
    /// Most bytes the batch's frames may take once decoded (4 bytes per px).
    pub max_decoded_bytes: usize,
}

impl From<ReadLimits> for BatchLimits {
    /// `read` alone: any frame size within it, a budget of 1 GiB.
    fn from(read: ReadLimits) -> Self {
        BatchLimits {
            read,
            frame_size: None,
            max_decoded_bytes: 1024 * 1024 * 1024,
        }
    }
}

impl BatchLimits {
    /// 422 when a w × h px frame is not the expected size.
    fn check_size(&self, w: usize, h: usize) -> ApiResult<()> {
        match self.frame_size {
            Some((fw, fh)) if (fw, fh) != (w, h) => Err(ApiError::Unprocessable(format!(
                "frames are {w}×{h} px but the calibration is for {fw}×{fh} px"
            ))),
            _ => Ok(()),
        }
    }

    /// A zeroed h × w frame, the `k`-th (0-based) of the batch: 413 when `k + 1` such frames exceed the
    /// budget or the allocation fails.
    fn frame(&self, k: usize, w: usize, h: usize) -> ApiResult<Array2<f32>> {
        let px = w.saturating_mul(h);
        let over = || {
            ApiError::PayloadTooLarge(format!(
                "the batch decodes to more than the server's limit of {} MiB per request; send fewer \
                 frames per batch",
                self.max_decoded_bytes / (1024 * 1024)
            ))
        };
        if px.saturating_mul(4).saturating_mul(k + 1) > self.max_decoded_bytes {
            return Err(over());
        }
        let mut v: Vec<f32> = Vec::new();
        v.try_reserve_exact(px).map_err(|_| over())?;
        v.resize(px, 0.0);
        Array2::from_shape_vec((h, w), v).map_err(ApiError::internal)
    }
}

/// Decode a session batch body into frames (ADU): TIFF (`ct` = `image/tiff`) or raw little-endian u16
/// (`application/octet-stream`, with the `width`, `height` and optional `count` query values as given).
///
/// # Errors
/// 415 for another content type, 400 for unparsable query values, 422 for a body that does not decode,
/// breaks the read limits or has frames of another size than [`BatchLimits::frame_size`], 413 when the
/// frames would decode to more than [`BatchLimits::max_decoded_bytes`].
pub fn decode_frame_batch(
    ct: &str,
    width: Option<&str>,
    height: Option<&str>,
    count: Option<&str>,
    body: &[u8],
    limits: impl Into<BatchLimits>,
) -> ApiResult<Vec<Array2<f32>>> {
    let bl: BatchLimits = limits.into();
    let limits = bl.read;
    match ct {
        "image/tiff" | "image/tif" => {
            let mut r = FrameReader::with_limits(Cursor::new(body), limits)?;
            // Later pages of another size are refused from their header, before they are decoded.
            bl.check_size(r.width(), r.height())?;
            let mut out = Vec::new();
            loop {
                let mut f = match bl.frame(out.len(), r.width(), r.height()) {
                    Ok(f) => f,
                    Err(e) => {
                        // Over budget only if there is another frame (the reader looks at the next
                        // page's header first and leaves `probe` alone at the end of the stack).
                        let mut probe = Array2::<f32>::zeros((0, 0));
                        if r.next_frame_into(&mut probe)? {
                            return Err(e);
                        }
                        break;
                    }
                };
                if !r.next_frame_into(&mut f)? {
                    break;
                }
                out.push(f);
            }
            if out.is_empty() {
                return Err(ApiError::Unprocessable(
                    "the TIFF contains no frames".into(),
                ));
            }
            Ok(out)
        }
        "application/octet-stream" => {
            let (Some(w), Some(h)) = (dim("width", width)?, dim("height", height)?) else {
                return Err(ApiError::BadRequest(
                    "raw frames need ?width=&height= (px) and optionally &count=".into(),
                ));
            };
            if w == 0 || h == 0 || w > limits.max_width || h > limits.max_height {
                return Err(ApiError::Unprocessable(format!(
                    "frame size {w}×{h} px is outside 1…{}×{} px",
                    limits.max_width, limits.max_height
                )));
            }
            bl.check_size(w, h)?;
            let frame_bytes = w
                .checked_mul(h)
                .and_then(|n| n.checked_mul(2))
                .ok_or_else(|| ApiError::Unprocessable("frame size overflows".into()))?;
            if body.is_empty() || !body.len().is_multiple_of(frame_bytes) {
                return Err(ApiError::Unprocessable(format!(
                    "body is {} bytes, not a whole number (≥ 1) of {w}×{h} u16 frames ({frame_bytes} bytes each)",
                    body.len()
                )));
            }
            let n = body.len() / frame_bytes;
            if let Some(c) = dim("count", count)? {
                if c != n {
                    return Err(ApiError::Unprocessable(format!(
                        "count={c} but the body holds {n} frames of {w}×{h} px"
                    )));
                }
            }
            if n > limits.max_frames {
                return Err(ApiError::Unprocessable(format!(
                    "{n} frames exceed the limit of {}",
                    limits.max_frames
                )));
            }
            body.chunks_exact(frame_bytes)
                .enumerate()
                .map(|(k, c)| {
                    let mut f = bl.frame(k, w, h)?;
                    for (v, b) in f.iter_mut().zip(c.chunks_exact(2)) {
                        *v = f32::from(u16::from_le_bytes([b[0], b[1]]));
                    }
                    Ok(f)
                })
                .collect()
        }
        "" => Err(ApiError::UnsupportedMediaType(
            "missing Content-Type: use image/tiff or application/octet-stream".into(),
        )),
        other => Err(ApiError::UnsupportedMediaType(format!(
            "Content-Type {other} is not accepted: use image/tiff or application/octet-stream"
        ))),
    }
}
