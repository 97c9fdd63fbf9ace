//! [`FrameReader`], the streaming reader of one multi-page TIFF / BigTIFF: it decodes one page per call
//! into a caller-owned `Array2<f32>` (rows = y, cols = x) that is reused from frame to frame, as is the
//! per-page sample buffer, so memory is bounded by about two frames whatever the number of pages (a
//! 10,000-page stack streams). The source is any `Read + Seek`: a file ([`FrameReader::open`]) or an upload
//! held in memory (`std::io::Cursor<&[u8]>` / `Cursor<Vec<u8>>`, see [`FrameReader::from_bytes`]). After any
//! error the reader is fused. Also the whole-stack convenience readers and [`stack_info`].

use std::fs::File;
use std::io::{BufReader, Cursor, Read, Seek};
use std::path::Path;

use ndarray::Array2;
use tiff::decoder::{Decoder, Limits};

use super::decode::{decode_page, from_decoder, guarded, inspect_page, PageInfo, Scratch};
use super::directory::{count_frames, count_frames_bytes, read_header};
use super::{FrameSource, PixelType, ReadLimits, StackInfo, TiffError};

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
