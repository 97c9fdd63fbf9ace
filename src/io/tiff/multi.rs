//! [`MultiFileReader`]: several TIFF files read back to back as one stack (e.g. `acq_0.tif`, `acq_1.tif`,
//! …, as Micro-Manager splits long acquisitions), behind the same [`FrameSource`] trait as one file. All
//! files must have the same frame size; every file's first directory is checked when the chain is opened,
//! so a missing file or a mismatch is reported before any frame is processed.

use std::fs::File;
use std::io::BufReader;
use std::path::{Path, PathBuf};

use ndarray::Array2;

use super::{FrameReader, FrameSource, PixelType, ReadLimits, TiffError};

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
