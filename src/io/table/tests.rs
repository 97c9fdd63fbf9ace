//! Round trips in every format, the exact CSV header, frame numbering, ThunderSTORM files, error locations,
//! format sniffing, atomic writes and the truth file.

use std::io;
use std::path::Path;

use serde_json::Value;

use super::*;

/// Equal within `ulps` units in the last place (0 = bitwise), NaN equal to NaN, ±0 equal.
fn within_ulps(a: f64, b: f64, ulps: u64) -> bool {
    (a.is_nan() && b.is_nan())
        || (a == 0.0 && b == 0.0)
        || (a.is_sign_negative() == b.is_sign_negative()
            && a.to_bits().abs_diff(b.to_bits()) <= ulps)
}

/// Row equality over every column; floats within `ulps` (CSV: 0; JSON: 1, as serde_json's default
/// float parser is not correctly rounded).
fn assert_rows_eq(a: &[Localization], b: &[Localization], ulps: u64) {
    assert_eq!(a.len(), b.len());
    for (i, (p, q)) in a.iter().zip(b).enumerate() {
        for c in COLUMNS {
            if let (Some(u), Some(v)) = (p.get(c.field), q.get(c.field)) {
                assert!(
                    within_ulps(u, v, ulps),
                    "row {i} column {}: {u} vs {v}",
                    c.name
                );
            }
        }
    }
}

/// A table exercising awkward values: NaN, infinities, tiny, huge, negative, frame 0 and u32::MAX.
fn sample() -> LocTable {
    let mut rows = Vec::new();
    for i in 0..20u32 {
        let f = f64::from(i);
        let mut l = Localization::new(
            i * 7,
            1234.5678 + f * 0.1,
            -98.765_432_1 * f,
            f * 1e-9 - 300.0,
        );
        l.sigma1_nm = 150.0 + f / 3.0;
        l.sigma2_nm = 160.0 - f / 7.0;
        l.intensity = 4000.0 * f.sqrt();
        l.offset = 10.0 / (f + 1.0);
        l.bkgstd = 3.2;
        l.chi2 = 1e12 + f;
        l.uncertainty_xy_nm = 0.1 + 0.2;
        l.uncertainty_z_nm = 40.0 * f;
        l.uncertainty_x_nm = 1.0 / 3.0;
        l.uncertainty_y_nm = 2.0 / 3.0;
        l.disparity_nm = -123.456e-3 * f;
        l.status = (i % 5) as u8;
        rows.push(l);
    }
    let mut odd = Localization::new(u32::MAX, f64::MIN_POSITIVE, 1e300, -0.0);
    odd.chi2 = f64::INFINITY;
    odd.disparity_nm = f64::NEG_INFINITY;
    odd.status = 255;
    rows.push(odd);
    rows.push(Localization::new(0, 0.0, 0.0, 0.0));
    LocTable {
        rows,
        metadata: serde_json::json!({"source": "test", "pixel_size_nm": 162.5}),
    }
}

/// What JSON gives back: it has no infinities, they are written null and read as NaN.
fn without_infinities(rows: &[Localization]) -> Vec<Localization> {
    let mut out = rows.to_vec();
    for l in &mut out {
        for v in [&mut l.chi2, &mut l.disparity_nm] {
            if v.is_infinite() {
                *v = f64::NAN;
            }
        }
    }
    out
}

const EXPECTED_HEADER: &str = "\"id\",\"frame\",\"x [nm]\",\"y [nm]\",\"z [nm]\",\"sigma1 [nm]\",\
\"sigma2 [nm]\",\"intensity [photon]\",\"offset [photon]\",\"bkgstd [photon]\",\"chi2\",\
\"uncertainty_xy [nm]\",\"uncertainty_z [nm]\",\"uncertainty_x [nm]\",\"uncertainty_y [nm]\",\
\"disparity [nm]\",\"status\"";

#[test]
fn csv_header_matches_conventions() {
    let mut buf = Vec::new();
    write(&LocTable::default(), &mut buf, TableFormat::Csv).unwrap();
    let text = String::from_utf8(buf).unwrap();
    assert_eq!(text, format!("{EXPECTED_HEADER}\n"));
}

#[test]
fn csv_round_trip_is_exact() {
    let t = sample();
    let mut buf = Vec::new();
    write(&t, &mut buf, TableFormat::Csv).unwrap();
    let back = read_csv(buf.as_slice()).unwrap();
    assert_rows_eq(&t.rows, &back.rows, 0);
    assert_eq!(back.metadata, serde_json::json!({}));
}

#[test]
fn json_round_trip_within_one_ulp_and_keeps_metadata() {
    let t = sample();
    let mut buf = Vec::new();
    write(&t, &mut buf, TableFormat::Json).unwrap();
    let back = read_json(buf.as_slice()).unwrap();
    assert_rows_eq(&without_infinities(&t.rows), &back.rows, 1);
    assert_eq!(back.metadata, t.metadata);
    // And it is valid JSON with the documented layout.
    let v: Value = serde_json::from_slice(&buf).unwrap();
    let names: Vec<&str> = COLUMNS.iter().map(|c| c.name).collect();
    assert_eq!(v["columns"], serde_json::json!(names));
    assert_eq!(v["units"]["x"], "nm");
    assert_eq!(v["units"]["intensity"], "e-");
    assert_eq!(v["rows"].as_array().unwrap().len(), t.rows.len());
}

#[test]
fn ndjson_round_trip_within_one_ulp() {
    let t = sample();
    let mut buf = Vec::new();
    write(&t, &mut buf, TableFormat::Ndjson).unwrap();
    let text = String::from_utf8(buf.clone()).unwrap();
    assert_eq!(text.lines().count(), t.rows.len());
    let back = read_ndjson(buf.as_slice()).unwrap();
    assert_rows_eq(&without_infinities(&t.rows), &back.rows, 1);
    // Every line also parses with the serde derive of `Localization` (same key names).
    for (line, a) in text.lines().zip(&t.rows) {
        let l: Localization = serde_json::from_str(line).unwrap();
        assert_eq!(l.frame, a.frame);
        assert!(within_ulps(l.sigma1_nm, a.sigma1_nm, 1));
    }
}

#[test]
fn frames_are_one_based_in_csv_and_zero_based_in_json() {
    let t = LocTable::new(vec![
        Localization::new(0, 1.5, 2.5, 3.5),
        Localization::new(41, 0.0, 0.0, 0.0),
    ]);
    let mut csv = Vec::new();
    write(&t, &mut csv, TableFormat::Csv).unwrap();
    let csv = String::from_utf8(csv).unwrap();
    let lines: Vec<&str> = csv.lines().collect();
    assert!(lines[1].starts_with("1,1,1.5,2.5,3.5,NaN,"), "{}", lines[1]);
    assert!(lines[2].starts_with("2,42,0,0,0,"), "{}", lines[2]);

    let mut json = Vec::new();
    write(&t, &mut json, TableFormat::Json).unwrap();
    let v: Value = serde_json::from_slice(&json).unwrap();
    assert_eq!(v["rows"][0][0], 1);
    assert_eq!(v["rows"][0][1], 0);
    assert_eq!(v["rows"][1][1], 41);
    assert!(v["rows"][0][5].is_null());

    let mut nd = Vec::new();
    write(&t, &mut nd, TableFormat::Ndjson).unwrap();
    let first: Value =
        serde_json::from_str(String::from_utf8(nd).unwrap().lines().next().unwrap()).unwrap();
    assert_eq!(first["id"], 1);
    assert_eq!(first["frame"], 0);
    assert_eq!(first["x"], 1.5);
}

#[test]
fn reads_thunderstorm_csv_in_other_order_with_extra_columns() {
    // As ThunderSTORM writes a 2D result (floats for id/frame, "sigma", "uncertainty"), columns shuffled
    // and two extra columns, one quoted text with a comma.
    let text = "\"y [nm]\",\"detections\",\"x [nm]\",\"id\",\"frame\",\"sigma [nm]\",\"intensity [photon]\",\
\"offset [photon]\",\"bkgstd [photon]\",\"uncertainty [nm]\",\"note\"\r\n\
2345.6,1.0,1234.5,1.0,1.0,150.2,2000.0,10.0,3.0,12.5,\"a, b\"\r\n\
\r\n\
7.25,2.0,-8.5,2.0,3.0,99.0,1e3,0.5,0.25,7.0,plain\r\n";
    let t = read_csv(text.as_bytes()).unwrap();
    assert_eq!(t.rows.len(), 2);
    let a = &t.rows[0];
    assert_eq!((a.frame, a.x_nm, a.y_nm, a.z_nm), (0, 1234.5, 2345.6, 0.0));
    assert_eq!(
        (a.sigma1_nm, a.sigma2_nm, a.intensity),
        (150.2, 150.2, 2000.0)
    );
    assert_eq!(
        (a.offset, a.bkgstd, a.uncertainty_xy_nm, a.status),
        (10.0, 3.0, 12.5, 0)
    );
    assert!(a.chi2.is_nan() && a.uncertainty_z_nm.is_nan() && a.disparity_nm.is_nan());
    let b = &t.rows[1];
    assert_eq!(
        (b.frame, b.x_nm, b.y_nm, b.intensity),
        (2, -8.5, 7.25, 1000.0)
    );

    // Unquoted headers, bare names, micrometres.
    let text = "frame,x [um],y,z [µm],status\n5,1.5,-2,0.25,3\n";
    let t = read_csv(text.as_bytes()).unwrap();
    let l = &t.rows[0];
    assert_eq!(
        (l.frame, l.x_nm, l.y_nm, l.z_nm, l.status),
        (4, 1500.0, -2.0, 250.0, 3)
    );
}

#[test]
fn malformed_csv_errors_name_the_line() {
    let head = format!("{EXPECTED_HEADER}\n");
    let good = "1,1,1,2,3,4,5,6,7,8,9,10,11,12,13,14,0\n";
    // Wrong field count on line 3.
    let text = format!("{head}{good}1,2,3\n");
    let e = read_csv(text.as_bytes()).unwrap_err();
    assert!(
        matches!(
            e,
            TableError::FieldCount {
                at: Location::Line(3),
                expected: 17,
                found: 3
            }
        ),
        "{e:?}"
    );
    assert!(e.to_string().contains("line 3"), "{e}");
    // Non-numeric value on line 2.
    let text = format!("{head}1,1,abc,2,3,4,5,6,7,8,9,10,11,12,13,14,0\n");
    let e = read_csv(text.as_bytes()).unwrap_err();
    assert!(
        e.to_string().contains("line 2") && e.to_string().contains("x [nm]"),
        "{e}"
    );
    assert!(e.to_string().contains("abc"), "{e}");
    // Frame 0 is not a 1-based frame; fractional status; unterminated quote.
    for (bad, needle) in [
        ("1,0,1,2,3,4,5,6,7,8,9,10,11,12,13,14,0\n", "frame"),
        ("1,1,1,2,3,4,5,6,7,8,9,10,11,12,13,14,0.5\n", "status"),
        ("1,1,\"1,2,3,4,5,6,7,8,9,10,11,12,13,14,0\n", "unterminated"),
    ] {
        let e = read_csv(format!("{head}{good}{bad}").as_bytes()).unwrap_err();
        assert!(
            e.to_string().contains("line 3") && e.to_string().contains(needle),
            "{e}"
        );
    }
    // Missing required column, duplicate column, unsupported unit, empty input.
    assert!(matches!(
        read_csv("frame,y\n1,2\n".as_bytes()),
        Err(TableError::MissingColumn("x"))
    ));
    assert!(matches!(
        read_csv("frame,x,y,x [nm]\n1,2,3,4\n".as_bytes()),
        Err(TableError::DuplicateColumn(_))
    ));
    let e = read_csv("frame,x [px],y [px]\n1,2,3\n".as_bytes()).unwrap_err();
    assert!(matches!(e, TableError::UnsupportedUnit { .. }), "{e:?}");
    assert!(matches!(
        read_csv("\n\n".as_bytes()),
        Err(TableError::Empty)
    ));
}

#[test]
fn malformed_json_and_ndjson_errors_name_the_place() {
    let e = read_json(r#"{"columns":["frame","x","y"],"rows":[[0,1,2],[0,1]]}"#.as_bytes())
        .unwrap_err();
    assert!(e.to_string().contains("row 2"), "{e}");
    let e =
        read_json(r#"{"columns":["frame","x","y"],"rows":[[0,"a",2]]}"#.as_bytes()).unwrap_err();
    assert!(
        e.to_string().contains("row 1") && e.to_string().contains("\"x\""),
        "{e}"
    );
    let e = read_json("{\"columns\":[\"frame\",\"x\",\"y\"],\n\"rows\":[[0,1,2]\n".as_bytes())
        .unwrap_err();
    assert!(matches!(e, TableError::Syntax { .. }), "{e:?}");
    let e = read_ndjson("{\"frame\":0,\"x\":1,\"y\":2}\n{\"frame\":0,\"x\":1}\n".as_bytes())
        .unwrap_err();
    assert!(
        e.to_string().contains("line 2") && e.to_string().contains('y'),
        "{e}"
    );
    let e = read_ndjson(
        "{\"frame\":0,\"x\":1,\"y\":2}\n\n{\"frame\":0.5,\"x\":1,\"y\":2}\n".as_bytes(),
    )
    .unwrap_err();
    assert!(e.to_string().contains("line 3"), "{e}");
    // JSON units are honoured; extra columns with strings are ignored.
    let t = read_json(
        r#"{"columns":["tag","y","x","frame"],"units":{"x":"um"},"rows":[["a",1,2.5,3]]}"#
            .as_bytes(),
    )
    .unwrap();
    assert_eq!(
        (t.rows[0].frame, t.rows[0].x_nm, t.rows[0].y_nm),
        (3, 2500.0, 1.0)
    );
}

#[test]
fn serde_names_are_the_column_names() {
    let v = serde_json::to_value(Localization::new(3, 1.0, 2.0, 3.0)).unwrap();
    let mut keys: Vec<&str> = v.as_object().unwrap().keys().map(String::as_str).collect();
    let mut names: Vec<&str> = COLUMNS
        .iter()
        .map(|c| c.name)
        .filter(|n| *n != "id")
        .collect();
    keys.sort_unstable();
    names.sort_unstable();
    assert_eq!(keys, names);
    assert!(v["sigma1"].is_null());
    let back: Localization = serde_json::from_value(v).unwrap();
    assert!(back.sigma1_nm.is_nan() && back.z_nm == 3.0);
}

#[test]
fn format_names_and_sniffing() {
    assert_eq!("CSV".parse::<TableFormat>().unwrap(), TableFormat::Csv);
    assert_eq!("jsonl".parse::<TableFormat>().unwrap(), TableFormat::Ndjson);
    assert!(matches!(
        "xls".parse::<TableFormat>(),
        Err(TableError::UnknownFormat(_))
    ));
    assert_eq!(
        TableFormat::from_path(Path::new("a/b.NDJSON")),
        Some(TableFormat::Ndjson)
    );
    assert_eq!(TableFormat::from_path(Path::new("a/b.txt")), None);
    let t = sample();
    for f in [TableFormat::Csv, TableFormat::Json, TableFormat::Ndjson] {
        let mut buf = Vec::new();
        write(&t, &mut buf, f).unwrap();
        assert_eq!(sniff_format(std::str::from_utf8(&buf).unwrap()), f);
    }
}

#[test]
fn atomic_write_and_read_path() {
    let dir = tempfile::tempdir().unwrap();
    let t = sample();
    for f in [TableFormat::Csv, TableFormat::Json, TableFormat::Ndjson] {
        // Known extension, and an unknown one that must be sniffed.
        for name in [format!("locs.{}", f.extension()), format!("locs-{f}.txt")] {
            let p = dir.path().join(name);
            write_path(&t, &p, f).unwrap();
            let back = read_path(&p).unwrap();
            assert_eq!(back.rows.len(), t.rows.len());
            assert!(within_ulps(back.rows[3].x_nm, t.rows[3].x_nm, 1));
        }
    }
    // Overwrite in place, then a failing write: the old content stays and no temp file is left.
    let p = dir.path().join("locs.csv");
    write_path(&LocTable::new(t.rows[..2].to_vec()), &p, TableFormat::Csv).unwrap();
    let before = std::fs::read(&p).unwrap();
    let err = write_atomic(&p, |w| {
        w.write_all(b"partial")?;
        Err(io::Error::other("boom"))
    });
    assert!(err.is_err());
    assert_eq!(std::fs::read(&p).unwrap(), before);
    let mut names: Vec<String> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(names.len(), 6, "{names:?}");
    assert!(
        names.iter().all(|n| !n.starts_with(".ckm-tmp")),
        "{names:?}"
    );
    assert!(matches!(
        read_path(&dir.path().join("missing.csv")),
        Err(TableError::File { .. })
    ));
}

#[test]
fn truth_csv_round_trip_and_format() {
    let rows: Vec<TruthRow> = (0..10u32)
        .map(|i| TruthRow {
            frame: i / 3,
            x_nm: 100.0 * f64::from(i) + 0.125,
            y_nm: -1.0 / f64::from(i + 1),
            z_nm: 250.0 - f64::from(i),
            photons: 5000.0 + f64::from(i) / 3.0,
            background: 12.5,
        })
        .collect();
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("truth.csv");
    write_truth_csv(&p, &rows).unwrap();
    let text = std::fs::read_to_string(&p).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next(),
        Some("frame,x_nm,y_nm,z_nm,photons,background")
    );
    assert!(lines
        .next()
        .unwrap()
        .starts_with("1,0.125,-1,250,5000,12.5"));
    assert_eq!(read_truth_csv(&p).unwrap(), rows);
    assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    // Other column order, quoted headers, extra column, no z.
    let t = read_truth("\"y_nm\",\"frame\",\"x_nm\",\"extra\"\n2,7,1,x\n".as_bytes()).unwrap();
    assert_eq!(
        (t[0].frame, t[0].x_nm, t[0].y_nm, t[0].z_nm),
        (6, 1.0, 2.0, 0.0)
    );
    assert!(t[0].photons.is_nan());
    let e = read_truth("frame,x_nm,y_nm\n0,1,2\n".as_bytes()).unwrap_err();
    assert!(e.to_string().contains("line 2"), "{e}");
    assert!(matches!(
        read_truth("frame,x_nm\n1,2\n".as_bytes()),
        Err(TableError::MissingColumn("y_nm"))
    ));
}

#[test]
fn table_writer_bytes_in_every_format() {
    let mut l = Localization::new(2, 1.5, -2.25, 0.0);
    l.status = RowStatus::ZClamped.code();
    let meta = serde_json::json!({"a": 1});
    let bytes = |format| {
        let mut w = TableWriter::new(Vec::new(), format).unwrap();
        assert_eq!(w.format(), format);
        w.write_row(&l, 7).unwrap();
        w.write_row(&l, 8).unwrap();
        assert_eq!(w.rows(), 2);
        String::from_utf8(w.finish(&meta).unwrap()).unwrap()
    };
    let nan11 = ["NaN"; 11].join(",");
    assert_eq!(
        bytes(TableFormat::Csv),
        format!("{EXPECTED_HEADER}\n7,3,1.5,-2.25,0,{nan11},5\n8,3,1.5,-2.25,0,{nan11},5\n")
    );
    let nulls: String = COLUMNS[5..16]
        .iter()
        .map(|c| format!(",\"{}\":null", c.name))
        .collect();
    let obj = |id: u64| {
        format!("{{\"id\":{id},\"frame\":2,\"x\":1.5,\"y\":-2.25,\"z\":0{nulls},\"status\":5}}\n")
    };
    assert_eq!(bytes(TableFormat::Ndjson), obj(7) + &obj(8));
    let null11 = ["null"; 11].join(",");
    let json = bytes(TableFormat::Json);
    assert!(
        json.starts_with("{\"columns\":[\"id\",\"frame\",\"x\","),
        "{json}"
    );
    assert!(json.contains("\"status\"],\n\"units\":{\""), "{json}");
    assert!(
        json.ends_with(&format!(
            ",\n\"rows\":[\n[7,2,1.5,-2.25,0,{null11},5],\n[8,2,1.5,-2.25,0,{null11},5]\n],\n\"metadata\":{{\"a\":1}}}}\n"
        )),
        "{json}"
    );
    // An empty JSON table still closes its rows; CSV and NDJSON ignore the metadata.
    let empty = TableWriter::new(Vec::new(), TableFormat::Json).unwrap();
    let text = String::from_utf8(empty.finish(&meta).unwrap()).unwrap();
    assert!(
        text.ends_with(",\n\"rows\":[\n],\n\"metadata\":{\"a\":1}}\n"),
        "{text}"
    );
    let nd = TableWriter::new(Vec::new(), TableFormat::Ndjson).unwrap();
    assert!(nd.finish(&meta).unwrap().is_empty());
}
