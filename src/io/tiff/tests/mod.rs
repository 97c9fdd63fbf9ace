//! Tests of the TIFF layer: shared fixtures (random stacks, TIFFs assembled byte by byte, an independent
//! encoder) and, per submodule, formats, hostile input, and streaming readers and writers.

use std::io::Cursor;
use std::path::{Path, PathBuf};

use ndarray::{Array2, ShapeBuilder};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tiff::encoder::compression::{Deflate, Lzw, Packbits};
use tiff::encoder::{colortype, TiffEncoder};
use tiff::tags::Tag;

use super::decode::guarded;
use super::write::estimated_page_bytes;
use super::*;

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
fn build_tiff(big_endian: bool, entries: &[(u16, u16, Vec<u32>, bool)], data: &[u8]) -> Vec<u8> {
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

/// Decode `bytes` fully; Ok(frame count) or Err. A panic escaping here fails the test.
fn try_read(bytes: &[u8]) -> Result<usize, TiffError> {
    let frames = read_stack_bytes(bytes)?;
    let shape = frames[0].dim();
    assert!(frames.iter().all(|f| f.dim() == shape));
    let _ = count_frames_bytes(bytes);
    let _ = stack_info_bytes(bytes);
    Ok(frames.len())
}

mod formats;
mod hostile;
mod streams;
