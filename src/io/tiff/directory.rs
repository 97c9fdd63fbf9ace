//! The file header and the chain of page directories (IFDs), read with our own code and no decoder: byte
//! order and container flavour for the reader, and frame counts without decoding any pixels. Every offset
//! is bounds-checked and a loop in the chain is an error, so hostile files cannot hang or crash it.

use std::collections::HashSet;
use std::fs::File;
use std::io::{self, BufReader, Cursor, Read, Seek, SeekFrom};
use std::path::Path;

use super::{ReadLimits, TiffError, SUBFILE_SKIP_MASK};

/// Byte order and container flavour from the file header.
#[derive(Debug, Clone, Copy)]
pub(super) struct Header {
    big_endian: bool,
    pub(super) bigtiff: bool,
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
pub(super) fn read_header<R: Read + Seek>(r: &mut R) -> Result<Header, TiffError> {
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
/// Skips preview/mask pages like [`FrameReader`](super::FrameReader) does. Errors: not a TIFF, truncated or cyclic chain,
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
