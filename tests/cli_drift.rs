//! End-to-end runs of `ckm drift` and `ckm merge` on small simulated tables, and their error paths.

mod common;

use std::path::Path;

use ckm::analysis::drift::{parse_drift_csv, residual_rms_nm, simulate, SimParams};
use ckm::io::table::{read_path, write_path, LocTable, Localization, TableFormat};

use common::{ckm, ckm_ok};

fn p(path: &Path) -> &str {
    path.to_str().expect("utf-8 path")
}

#[test]
fn drift_corrects_every_format_and_writes_its_files() {
    let dir = tempfile::tempdir().unwrap();
    let sim = simulate(&SimParams::standard(20_000, 2000, 11)).unwrap();
    let input = dir.path().join("locs.csv");
    write_path(&LocTable::new(sim.rows.clone()), &input, TableFormat::Csv).unwrap();
    let (drift_csv, png, picasso) = (
        dir.path().join("drift.csv"),
        dir.path().join("drift.png"),
        dir.path().join("drift.txt"),
    );
    for ext in ["csv", "json", "ndjson"] {
        let out = dir.path().join(format!("corrected.{ext}"));
        ckm_ok(&[
            "drift",
            p(&input),
            "--out",
            p(&out),
            "--drift-out",
            p(&drift_csv),
            "--plot",
            p(&png),
            "--picasso-drift-out",
            p(&picasso),
        ]);
        let corrected = read_path(&out).unwrap();
        assert_eq!(corrected.rows.len(), sim.rows.len());
        let text = std::fs::read_to_string(&drift_csv).unwrap();
        assert!(text.starts_with("frame,dx_nm,dy_nm,dz_nm\n1,0.0000,0.0000,0.0000\n"));
        let d = parse_drift_csv(&text).unwrap();
        assert_eq!(d.n_frames(), 2000);
        let r = residual_rms_nm(&d, &sim.drift);
        assert!(r[0] < 3.0 && r[1] < 3.0 && r[2] < 8.0, "{r:?}");
        // Same rows, same order, corrected by the drift of their frame.
        for (a, b) in sim.rows.iter().zip(&corrected.rows).step_by(97) {
            let dd = d.at(a.frame as usize);
            assert_eq!(a.frame, b.frame);
            assert!((a.x_nm - dd[0] - b.x_nm).abs() < 1e-3);
            assert!((a.z_nm - dd[2] - b.z_nm).abs() < 1e-3);
            assert_eq!(a.uncertainty_z_nm, b.uncertainty_z_nm);
        }
        let meta = if ext == "json" {
            corrected.metadata
        } else {
            let side = std::fs::read_to_string(format!("{}.json", out.display())).unwrap();
            serde_json::from_str(&side).unwrap()
        };
        assert!(meta["drift"]["precision_nm"]["x"].as_f64().unwrap() > 0.0);
    }
    assert!(std::fs::metadata(&png).unwrap().len() > 1000);
    assert_eq!(
        std::fs::read_to_string(&picasso).unwrap().lines().count(),
        2000
    );

    // --apply with the written drift (4 decimals) gives the same positions.
    let again = dir.path().join("again.csv");
    ckm_ok(&[
        "drift",
        p(&input),
        "--out",
        p(&again),
        "--apply",
        p(&drift_csv),
    ]);
    let (a, b) = (
        read_path(&again).unwrap().rows,
        read_path(&dir.path().join("corrected.csv")).unwrap().rows,
    );
    assert_eq!(a.len(), b.len());
    for (u, v) in a.iter().zip(&b) {
        assert_eq!(u.frame, v.frame);
        for (s, t) in [(u.x_nm, v.x_nm), (u.y_nm, v.y_nm), (u.z_nm, v.z_nm)] {
            assert!((s - t).abs() < 1e-3, "{s} vs {t}");
        }
    }
}

#[test]
fn drift_errors_are_clear_and_write_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("out.csv");
    let cases: Vec<(&str, String, &str)> = vec![
        (
            "noframe.csv",
            "\"x [nm]\",\"y [nm]\"\n1,2\n3,4\n".into(),
            "frame",
        ),
        (
            "oneframe.csv",
            "\"frame\",\"x [nm]\",\"y [nm]\"\n1,1,2\n1,3,4\n".into(),
            "one frame",
        ),
        (
            "nan.csv",
            "\"frame\",\"x [nm]\",\"y [nm]\"\n1,1,2\n2,NaN,4\n".into(),
            "row 2",
        ),
        (
            "sparse.csv",
            {
                let mut s =
                    String::from("\"frame\",\"x [nm]\",\"y [nm]\",\"uncertainty_xy [nm]\"\n");
                for i in 0..50 {
                    s.push_str(&format!("{},{},{},10\n", i + 1, i * 37 % 500, i * 53 % 700));
                }
                s
            },
            "too sparse",
        ),
    ];
    for (name, text, needle) in cases {
        let path = dir.path().join(name);
        std::fs::write(&path, text).unwrap();
        let o = ckm(&["drift", p(&path), "--out", p(&out)]);
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{name} succeeded");
        assert!(err.contains(needle), "{name}: {err}");
        assert!(!out.exists(), "{name} wrote output");
    }
    // A drift file with a gap.
    let locs = dir.path().join("two.csv");
    std::fs::write(&locs, "\"frame\",\"x [nm]\",\"y [nm]\"\n1,1,2\n3,3,4\n").unwrap();
    let gap = dir.path().join("gap.csv");
    std::fs::write(&gap, "frame,dx_nm,dy_nm,dz_nm\n1,0,0,0\n3,1,1,1\n").unwrap();
    let o = ckm(&["drift", p(&locs), "--out", p(&out), "--apply", p(&gap)]);
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("without gaps"));
}

#[test]
fn merge_writes_one_row_per_event_with_n_frames() {
    let dir = tempfile::tempdir().unwrap();
    let rows: Vec<Localization> = (0..4u32)
        .map(|f| {
            let mut l = Localization::new(f, 100.0 + f64::from(f), 200.0, 0.0);
            l.uncertainty_xy_nm = 10.0;
            l.intensity = 1000.0;
            l
        })
        .chain(
            [Localization::new(9, 5000.0, 5000.0, 0.0)]
                .into_iter()
                .map(|mut l| {
                    l.uncertainty_xy_nm = 10.0;
                    l.intensity = 500.0;
                    l
                }),
        )
        .collect();
    let input = dir.path().join("locs.json");
    write_path(&LocTable::new(rows), &input, TableFormat::Json).unwrap();
    let out = dir.path().join("merged.csv");
    ckm_ok(&["merge", p(&input), "--out", p(&out)]);
    let text = std::fs::read_to_string(&out).unwrap();
    let header = text.lines().next().unwrap();
    assert!(header.ends_with(",\"n_frames\",\"n_locs\""), "{header}");
    let merged = read_path(&out).unwrap();
    assert_eq!(merged.rows.len(), 2);
    assert_eq!(merged.rows[0].intensity, 4000.0);
    assert!((merged.rows[0].x_nm - 101.5).abs() < 1e-9);
    assert!((merged.rows[0].uncertainty_x_nm - 5.0).abs() < 1e-9);
    assert!(text.lines().nth(1).unwrap().ends_with(",4,4"));
}
