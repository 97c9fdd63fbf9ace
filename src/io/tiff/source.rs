//! [`FrameSource`]: what the pipeline reads frames from (a TIFF file, several files, frames in memory),
//! one frame at a time into a reused buffer; and [`ArraySource`] for frames already in memory.

use ndarray::Array2;

use super::TiffError;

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
