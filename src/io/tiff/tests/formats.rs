//! Round trips and every supported layout: sample types, compression, BigTIFF, byte order, tiles,
//! strips, previews; unsupported formats are refused clearly.

use super::*;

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
