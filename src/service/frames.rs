//! Decoding a live session's batch of frames: a (multi-page) TIFF, or raw little-endian u16 frames whose
//! size the query gives. The decoder is a plain function of the body so that it can be fuzzed
//! (`fuzz/fuzz_targets/`).

use std::io::Cursor;

use ndarray::Array2;

use super::error::{ApiError, ApiResult};
use super::request::dim;
use crate::io::tiff::{FrameReader, ReadLimits};

/// Decode a session batch body into frames (ADU): TIFF (`ct` = `image/tiff`) or raw little-endian u16
/// (`application/octet-stream`, with the `width`, `height` and optional `count` query values as given).
///
/// # Errors
/// 415 for another content type, 400 for unparsable query values, 422 for a body that does not decode or
/// breaks `limits`.
pub fn decode_frame_batch(
    ct: &str,
    width: Option<&str>,
    height: Option<&str>,
    count: Option<&str>,
    body: &[u8],
    limits: ReadLimits,
) -> ApiResult<Vec<Array2<f32>>> {
    match ct {
        "image/tiff" | "image/tif" => {
            let mut r = FrameReader::with_limits(Cursor::new(body), limits)?;
            let mut out = Vec::new();
            loop {
                let mut f = Array2::<f32>::zeros((r.height(), r.width()));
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
            Ok(body
                .chunks_exact(frame_bytes)
                .map(|c| {
                    Array2::from_shape_fn((h, w), |(r, col)| {
                        let i = 2 * (r * w + col);
                        f32::from(u16::from_le_bytes([c[i], c[i + 1]]))
                    })
                })
                .collect())
        }
        "" => Err(ApiError::UnsupportedMediaType(
            "missing Content-Type: use image/tiff or application/octet-stream".into(),
        )),
        other => Err(ApiError::UnsupportedMediaType(format!(
            "Content-Type {other} is not accepted: use image/tiff or application/octet-stream"
        ))),
    }
}
