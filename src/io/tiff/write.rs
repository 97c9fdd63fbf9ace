//! Atomic TIFF writers: [`write_stack_u16`], [`write_stack_f32`] and the streaming [`StackWriterU16`] /
//! [`StackWriterF32`] write to a temporary file in the destination directory, flush and `fsync` it, then
//! rename it over the destination. On any error (or if a streaming writer is dropped without `finish`) the
//! temporary file is removed and an existing destination is left untouched. Output is uncompressed, one
//! page per frame, single-channel, native byte order. BigTIFF is used automatically when a stack would
//! exceed [`BIGTIFF_THRESHOLD_BYTES`] (~3.5 GB) for the slice writers; streaming writers take an explicit
//! `bigtiff` choice and refuse, with [`TiffError::TooLarge`], to grow a classic TIFF past 4 GB.
//! [`to_bytes_u16`] / [`to_bytes_f32`] encode into memory (for tests and HTTP clients).

use std::fs::File;
use std::io::{self, BufWriter, Cursor, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use ndarray::{Array2, ArrayView2};
use tempfile::TempPath;
use tiff::encoder::{colortype, TiffEncoder, TiffKind, TiffKindBig, TiffKindStandard};

use super::TiffError;

/// Estimated file size (bytes) above which the slice writers switch from classic TIFF to BigTIFF.
pub const BIGTIFF_THRESHOLD_BYTES: u64 = 3_500_000_000;

/// Largest estimated file size (bytes) a classic-TIFF streaming writer accepts (offsets are 32-bit).
const CLASSIC_MAX_BYTES: u64 = 4_000_000_000;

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
pub(super) fn estimated_page_bytes(width: usize, height: usize, bytes_per_sample: u64) -> u64 {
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
