//! Hostile input: empty, random, truncated and corrupted files are errors (never panics), limits are
//! checked before allocating, and decoder panics become errors.

use super::*;

#[test]
fn empty_and_random_inputs_are_errors() {
    assert!(matches!(
        read_stack_bytes(&[]),
        Err(TiffError::NotTiff { .. })
    ));
    assert!(matches!(
        count_frames_bytes(&[]),
        Err(TiffError::NotTiff { .. })
    ));
    let dir = tempfile::tempdir().unwrap();
    let empty = dir.path().join("empty.tif");
    std::fs::write(&empty, b"").unwrap();
    assert!(matches!(read_stack(&empty), Err(TiffError::NotTiff { .. })));
    assert!(matches!(
        read_stack(&dir.path().join("missing.tif")),
        Err(TiffError::Io { .. })
    ));
    assert!(matches!(
        read_stack_bytes(b"II*\0"),
        Err(TiffError::NotTiff { .. })
    ));
    assert!(matches!(
        read_stack_bytes(b"II*\0\0\0\0\0"),
        Err(TiffError::Empty)
    ));

    let mut r = rng(7);
    for len in [1usize, 2, 3, 7, 8, 9, 16, 100, 1000, 10_000] {
        for _ in 0..20 {
            let mut b: Vec<u8> = (0..len).map(|_| r.gen()).collect();
            assert!(try_read(&b).is_err(), "random {len} bytes accepted");
            // With a valid header the parser goes further; must still fail cleanly.
            if len >= 8 {
                b[..4].copy_from_slice(if r.gen() { b"II*\0" } else { b"MM\0*" });
                let _ = try_read(&b);
            }
            if len >= 16 {
                b[..8].copy_from_slice(b"II+\0\x08\0\0\0");
                let _ = try_read(&b);
            }
        }
    }
}

#[test]
fn truncated_files_are_errors_at_every_length() {
    let frames = random_u16_frames(3, 23, 37, 8);
    for bytes in [
        to_bytes_u16(&frames).unwrap(),
        encode_with!(colortype::Gray16, pages(&frames), big),
        encode_with!(colortype::Gray16, pages(&frames), compress Lzw),
        encode_with!(colortype::Gray16, pages(&frames), compress Deflate::default()),
        encode_with!(colortype::Gray16, pages(&frames), compress Packbits),
    ] {
        assert_eq!(try_read(&bytes).unwrap(), 3);
        let mut tested = 0;
        for len in (0..bytes.len())
            .step_by(37)
            .chain(bytes.len() - 8..bytes.len())
        {
            // Every prefix misses at least the last directory's next-page pointer.
            assert!(
                try_read(&bytes[..len]).is_err(),
                "prefix of {len} bytes accepted"
            );
            tested += 1;
        }
        assert!(tested > 20);
    }
}

#[test]
fn single_byte_corruptions_never_panic() {
    let frames = random_u16_frames(3, 23, 37, 9);
    let smooth: Vec<Array2<u16>> = (0..3)
        .map(|k| Array2::from_shape_fn((23, 37), |(y, x)| (k * 50 + y * 3 + x) as u16))
        .collect();
    let files = [
        to_bytes_u16(&frames).unwrap(),
        encode_with!(colortype::Gray16, pages(&frames), big),
        encode_with!(colortype::Gray16, pages(&smooth), compress Lzw),
        encode_with!(colortype::Gray16, pages(&smooth), compress Deflate::default()),
        encode_with!(colortype::Gray16, pages(&smooth), compress Packbits),
    ];
    let mut r = rng(10);
    let (mut ok, mut err) = (0, 0);
    for bytes in &files {
        for _ in 0..300 {
            let mut b = bytes.clone();
            let pos = r.gen_range(0..b.len());
            let new = r.gen::<u8>();
            b[pos] = new;
            match try_read(&b) {
                Ok(n) => {
                    assert!((1..=3).contains(&n));
                    ok += 1;
                }
                Err(_) => err += 1,
            }
        }
        // Also corrupt the directories specifically (they sit after each page's data).
        for _ in 0..100 {
            let mut b = bytes.clone();
            let pos = b.len() - 1 - r.gen_range(0..200.min(b.len()));
            b[pos] ^= 1 << r.gen_range(0..8);
            let _ = try_read(&b);
        }
    }
    eprintln!("single-byte corruptions: {ok} read, {err} rejected");
    assert!(ok > 0 && err > 0, "ok {ok}, err {err}");
}

#[test]
fn limits_refuse_huge_headers_before_allocating() {
    // Claims 100000 × 100000 u16 (20 GB) with 4 bytes of data.
    let bytes = handmade(false, 100_000, 100_000, 16, 1, 1, 1, &[0; 4]);
    match FrameReader::from_bytes(&bytes) {
        Err(TiffError::TooLarge {
            page: 0,
            what,
            value: 100_000,
            limit: 8192,
        }) => assert!(what.contains("width")),
        other => panic!("expected TooLarge, got {:?}", other.err()),
    }
    let tall = handmade(false, 10, 100_000, 16, 1, 1, 1, &[0; 4]);
    assert!(matches!(
        read_stack_bytes(&tall),
        Err(TiffError::TooLarge { what, .. }) if what.contains("height")
    ));
    // Custom limits on a valid file.
    let frames = random_u16_frames(5, 23, 37, 11);
    let bytes = to_bytes_u16(&frames).unwrap();
    let narrow = ReadLimits {
        max_width: 36,
        ..ReadLimits::default()
    };
    assert!(matches!(
        read_stack_bytes_with_limits(&bytes, &narrow),
        Err(TiffError::TooLarge {
            value: 37,
            limit: 36,
            ..
        })
    ));
    let two = ReadLimits {
        max_frames: 2,
        ..ReadLimits::default()
    };
    assert!(matches!(
        read_stack_bytes_with_limits(&bytes, &two),
        Err(TiffError::TooLarge {
            page: 2,
            value: 3,
            limit: 2,
            ..
        })
    ));
    assert!(matches!(
        count_frames_in(&mut Cursor::new(&bytes), &two),
        Err(TiffError::TooLarge { value: 3, .. })
    ));
    let mut reader = FrameReader::with_limits(Cursor::new(&bytes[..]), two).unwrap();
    let mut out = Array2::zeros((23, 37));
    assert!(reader.next_frame_into(&mut out).unwrap());
    assert!(reader.next_frame_into(&mut out).unwrap());
    assert!(reader.next_frame_into(&mut out).is_err());
}

#[test]
fn decoder_panics_become_corrupt_errors() {
    let r: Result<(), TiffError> = guarded(4, || panic!("simulated decoder bug"));
    match r {
        Err(TiffError::Corrupt { page: 4, reason }) => {
            assert!(reason.contains("simulated decoder bug"))
        }
        other => panic!("expected Corrupt, got {other:?}"),
    }
    let r: Result<u8, TiffError> = guarded(0, || Ok(3));
    assert_eq!(r.unwrap(), 3);
}
