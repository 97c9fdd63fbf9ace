//! Streaming: buffer reuse, frame-size mismatches, ten thousand pages, multi-file chains, the atomic and
//! streaming writers and their size estimate, and in-memory sources.

use super::*;

#[test]
fn streaming_reuses_the_callers_buffer() {
    let frames = random_u16_frames(4, 23, 37, 6);
    let bytes = to_bytes_u16(&frames).unwrap();
    let mut reader = FrameReader::new(Cursor::new(bytes.clone())).unwrap();
    assert_eq!((reader.width(), reader.height()), (37, 23));
    let mut out = Array2::<f32>::zeros((23, 37));
    let ptr = out.as_ptr();
    for want in &frames {
        assert!(reader.next_frame_into(&mut out).unwrap());
        assert_eq!(out.as_ptr(), ptr, "buffer was reallocated");
        assert!(out
            .iter()
            .zip(want.iter())
            .all(|(a, b)| *a == f32::from(*b)));
    }
    assert!(!reader.next_frame_into(&mut out).unwrap());
    assert!(!reader.next_frame_into(&mut out).unwrap(), "end is sticky");
    assert_eq!(reader.frames_read(), 4);

    // A wrongly shaped buffer is resized; a column-major one is filled in logical order.
    let mut reader = FrameReader::from_bytes(&bytes).unwrap();
    let mut wrong = Array2::<f32>::zeros((2, 2));
    assert!(reader.next_frame_into(&mut wrong).unwrap());
    assert_eq!(wrong.dim(), (23, 37));
    let mut fortran = Array2::<f32>::zeros((23, 37).f());
    assert!(reader.next_frame_into(&mut fortran).unwrap());
    assert!(fortran
        .iter()
        .zip(frames[1].iter())
        .all(|(a, b)| *a == f32::from(*b)));
    assert_eq!(fortran[[5, 30]], f32::from(frames[1][[5, 30]]));
}

#[test]
fn inconsistent_page_sizes_are_an_error() {
    let a = Array2::<u16>::from_elem((10, 10), 7);
    let b = Array2::<u16>::from_elem((10, 11), 9); // 11 wide, 10 high
    let bytes = encode_with!(colortype::Gray16, pages(&[a.clone(), b]));
    let mut reader = FrameReader::from_bytes(&bytes).unwrap();
    let mut out = Array2::zeros((10, 10));
    assert!(reader.next_frame_into(&mut out).unwrap());
    match reader.next_frame_into(&mut out) {
        Err(TiffError::InconsistentFrameSize {
            page: 1,
            expected: (10, 10),
            got: (11, 10),
        }) => {}
        other => panic!("expected InconsistentFrameSize, got {other:?}"),
    }
    assert!(matches!(
        reader.next_frame_into(&mut out),
        Err(TiffError::Aborted)
    ));
    assert!(matches!(
        read_stack_bytes(&bytes),
        Err(TiffError::InconsistentFrameSize { page: 1, .. })
    ));
    // The writers refuse the same thing before creating anything.
    let dir = tempfile::tempdir().unwrap();
    let err = write_stack_u16(&dir.path().join("x.tif"), &[a, Array2::zeros((11, 10))]);
    assert!(matches!(
        err,
        Err(TiffError::InconsistentFrameSize { page: 1, .. })
    ));
    assert!(dir_listing(dir.path()).is_empty());
}

#[test]
fn atomic_writer_leaves_no_temp_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("out.tif");
    let a = random_u16_frames(2, 23, 37, 12);
    write_stack_u16(&path, &a).unwrap();
    assert_eq!(dir_listing(dir.path()), vec!["out.tif".to_string()]);
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&path).unwrap().permissions().mode();
        assert_eq!(mode & 0o600, 0o600, "owner read/write");
    }

    // Directory does not exist: error, nothing created anywhere.
    let missing = dir.path().join("no_such_dir").join("out.tif");
    assert!(matches!(
        write_stack_u16(&missing, &a),
        Err(TiffError::Io { .. })
    ));
    assert!(matches!(
        StackWriterF32::create(&missing),
        Err(TiffError::Io { .. })
    ));
    assert_eq!(dir_listing(dir.path()), vec!["out.tif".to_string()]);

    // A failed overwrite leaves the old file intact.
    let bad = vec![Array2::<u16>::zeros((23, 37)), Array2::zeros((0, 37))];
    assert!(matches!(
        write_stack_u16(&path, &bad),
        Err(TiffError::InconsistentFrameSize { .. })
    ));
    let zero = vec![Array2::<u16>::zeros((0, 37))];
    assert!(matches!(
        write_stack_u16(&path, &zero),
        Err(TiffError::InvalidFrame { page: 0, .. })
    ));
    assert!(matches!(write_stack_u16(&path, &[]), Err(TiffError::Empty)));
    assert_frames_eq_u16(&read_stack(&path).unwrap(), &a);
    assert_eq!(dir_listing(dir.path()), vec!["out.tif".to_string()]);

    // Streaming writer: an error mid-stream, then drop without finish -> temp removed, old file kept.
    let mut w = StackWriterU16::create(&path).unwrap();
    w.push(a[0].view()).unwrap();
    assert_eq!(
        dir_listing(dir.path()).len(),
        2,
        "temp file exists while writing"
    );
    assert!(matches!(
        w.push(Array2::<u16>::zeros((5, 5)).view()),
        Err(TiffError::InconsistentFrameSize { page: 1, .. })
    ));
    w.push(a[1].view()).unwrap(); // validation errors do not poison the writer
    drop(w);
    assert_eq!(dir_listing(dir.path()), vec!["out.tif".to_string()]);
    assert_frames_eq_u16(&read_stack(&path).unwrap(), &a);

    // Finish with no frames -> Empty, nothing left.
    let other = dir.path().join("other.tif");
    let w = StackWriterU16::create(&other).unwrap();
    assert!(matches!(w.finish(), Err(TiffError::Empty)));
    assert_eq!(dir_listing(dir.path()), vec!["out.tif".to_string()]);

    // A successful streaming overwrite replaces the content.
    let b = random_u16_frames(3, 23, 37, 13);
    let mut w = StackWriterU16::create(&path).unwrap();
    for f in &b {
        w.push(f.view()).unwrap();
    }
    w.finish().unwrap();
    assert_frames_eq_u16(&read_stack(&path).unwrap(), &b);
    assert_eq!(dir_listing(dir.path()), vec!["out.tif".to_string()]);
}

#[test]
fn streaming_writer_accepts_non_contiguous_views() {
    let base = random_u16_frames(2, 37, 23, 14); // 37 rows × 23 cols
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.tif");
    let mut w = StackWriterU16::create(&path).unwrap();
    for f in &base {
        w.push(f.t()).unwrap(); // 23 rows × 37 cols, column-major view
    }
    w.finish().unwrap();
    let got = read_stack(&path).unwrap();
    let want: Vec<Array2<u16>> = base.iter().map(|f| f.t().to_owned()).collect();
    assert_frames_eq_u16(&got, &want);

    let fl: Vec<Array2<f32>> = vec![Array2::from_shape_fn((4, 3), |(y, x)| {
        y as f32 - x as f32 * 0.5
    })];
    let fpath = dir.path().join("f.tif");
    let mut w = StackWriterF32::create(&fpath).unwrap();
    w.push(fl[0].slice_axis(ndarray::Axis(1), ndarray::Slice::new(0, None, 2)))
        .unwrap();
    w.finish().unwrap();
    let got = read_stack(&fpath).unwrap();
    assert_eq!(
        got[0],
        fl[0].slice_axis(ndarray::Axis(1), ndarray::Slice::new(0, None, 2))
    );
}

#[test]
fn multi_file_reader_chains_and_rejects_mismatches() {
    let dir = tempfile::tempdir().unwrap();
    let parts = [
        random_u16_frames(2, 23, 37, 20),
        random_u16_frames(3, 23, 37, 21),
        random_u16_frames(1, 23, 37, 22),
    ];
    let paths: Vec<PathBuf> = (0..3)
        .map(|i| dir.path().join(format!("p{i}.tif")))
        .collect();
    for (p, f) in paths.iter().zip(&parts) {
        write_stack_u16(p, f).unwrap();
    }
    let mut m = MultiFileReader::open(&paths).unwrap();
    assert_eq!((m.width(), m.height(), m.file_count()), (37, 23, 3));
    let all: Vec<&Array2<u16>> = parts.iter().flatten().collect();
    let mut out = Array2::zeros((23, 37));
    for (i, want) in all.iter().enumerate() {
        assert!(m.next_frame_into(&mut out).unwrap(), "frame {i}");
        assert!(
            out.iter()
                .zip(want.iter())
                .all(|(a, b)| *a == f32::from(*b)),
            "frame {i}"
        );
    }
    assert!(!m.next_frame_into(&mut out).unwrap());
    assert_eq!((m.frames_read(), m.current_file()), (6, 3));

    // A file of another frame size is refused at open.
    let odd = dir.path().join("odd.tif");
    write_stack_u16(&odd, &random_u16_frames(1, 24, 37, 23)).unwrap();
    let mixed = [paths[0].clone(), odd.clone()];
    match MultiFileReader::open(&mixed) {
        Err(TiffError::InFile {
            index: 1, source, ..
        }) => assert!(matches!(
            *source,
            TiffError::InconsistentFrameSize {
                expected: (37, 23),
                got: (37, 24),
                ..
            }
        )),
        other => panic!("expected InFile mismatch, got {:?}", other.err()),
    }
    assert!(matches!(
        MultiFileReader::open::<PathBuf>(&[]),
        Err(TiffError::Empty)
    ));
    let with_missing = [paths[0].clone(), dir.path().join("nope.tif")];
    assert!(matches!(
        MultiFileReader::open(&with_missing),
        Err(TiffError::Io { .. })
    ));
    // Frame limit counts across files.
    let lim = ReadLimits {
        max_frames: 4,
        ..ReadLimits::default()
    };
    let mut m = MultiFileReader::open_with_limits(&paths, lim).unwrap();
    let mut n = 0;
    let res = loop {
        match m.next_frame_into(&mut out) {
            Ok(true) => n += 1,
            other => break other,
        }
    };
    assert_eq!(n, 4);
    assert!(matches!(res, Err(TiffError::InFile { index: 1, .. })));
    assert!(matches!(
        m.next_frame_into(&mut out),
        Err(TiffError::Aborted)
    ));
}

#[test]
fn ten_thousand_pages_stream() {
    let n = 10_000usize;
    let frames: Vec<Array2<u16>> = (0..n)
        .map(|i| Array2::from_shape_fn((3, 4), |(y, x)| (i + y * 4 + x) as u16))
        .collect();
    let bytes = to_bytes_u16(&frames).unwrap();
    assert_eq!(count_frames_bytes(&bytes).unwrap(), n);
    let mut reader = FrameReader::from_bytes(&bytes).unwrap();
    let mut out = Array2::zeros((3, 4));
    let mut k = 0usize;
    while reader.next_frame_into(&mut out).unwrap() {
        assert_eq!(out[[0, 0]], k as f32);
        assert_eq!(out[[2, 3]], (k + 11) as f32);
        k += 1;
    }
    assert_eq!(k, n);
}

#[test]
fn bigtiff_threshold_and_size_estimate() {
    // 1024² u16: 2 MiB pixels + ≤ 512 B directory + 3 strips (489 rows each) × 16 B.
    let per = 1024 * 1024 * 2 + 512 + 3 * 16;
    assert_eq!(estimated_page_bytes(1024, 1024, 2), per);
    let n_max = (BIGTIFF_THRESHOLD_BYTES - 16) / per;
    assert!(!needs_bigtiff(1024, 1024, n_max as usize, 2));
    assert!(needs_bigtiff(1024, 1024, n_max as usize + 1, 2));
    assert_eq!(n_max, 1668);
    // The estimate bounds the real file size from above, and not by much.
    for (h, w, n) in [(23usize, 37usize, 3usize), (700, 800, 2), (1, 1, 50)] {
        let frames: Vec<Array2<u16>> = (0..n).map(|_| Array2::zeros((h, w))).collect();
        let real = to_bytes_u16(&frames).unwrap().len() as u64;
        let est = 16 + n as u64 * estimated_page_bytes(w, h, 2);
        let pixels = (n * w * h * 2) as u64;
        assert!(
            real <= est && real > pixels,
            "{h}×{w}×{n}: real {real}, est {est}"
        );
    }
}

#[test]
fn array_source_streams_frames() {
    let frames = vec![Array2::<f32>::ones((2, 3)), Array2::zeros((2, 3))];
    let mut s = ArraySource::new(&frames).unwrap();
    let mut out = Array2::zeros((1, 1));
    assert!(s.next_frame_into(&mut out).unwrap());
    assert_eq!(out, frames[0]);
    assert!(s.next_frame_into(&mut out).unwrap());
    assert_eq!(out, frames[1]);
    assert!(!s.next_frame_into(&mut out).unwrap());
    assert!(ArraySource::new(&[]).is_err());
    let bad = vec![Array2::<f32>::ones((2, 3)), Array2::zeros((3, 2))];
    assert!(matches!(
        ArraySource::new(&bad),
        Err(TiffError::InconsistentFrameSize { page: 1, .. })
    ));
}
