//! A job and a live session on the fixture movie give the rows of `ckm localize`, in every table
//! format, with the frame filter, the rendering, the closed session's table and the metrics.

use std::time::Instant;

use serde_json::Value;

use crate::common::ckm_ok as run_cli;
use crate::fixtures::{fixtures, job_form, json_rows, same_rows};
use crate::server::{calibrate, client, wait_done, Server};

#[test]
fn job_and_session_results_equal_the_cli_row_for_row() {
    let f = fixtures();
    let s = Server::start(&["--workers", "2"]);
    let c = client();
    let cal = calibrate(&s, &c);
    let calv: Value = c
        .get(s.url(&format!("/v1/calibrations/{cal}")))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert!(
        calv["summary"]["beads_used"].as_u64().unwrap() >= 4,
        "{calv}"
    );
    let list: Value = c
        .get(s.url("/v1/calibrations"))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(list["calibrations"].as_array().unwrap().len(), 1);

    // The CLI calibrates the same stack to the same summary.
    let work = tempfile::tempdir().unwrap();
    let cli_cal = work.path().join("cal");
    run_cli(&[
        "calibrate",
        f.stack_path().to_str().unwrap(),
        "--setup",
        f.dir.path().join("setup.json").to_str().unwrap(),
        "--z-start-nm=-6000",
        "--z-step-nm=200",
        "--out",
        cli_cal.to_str().unwrap(),
    ]);
    let cli_summary = ckm::profile::Profile::load_summary(&cli_cal)
        .unwrap()
        .summary;
    assert_eq!(serde_json::to_value(&cli_summary).unwrap(), calv["summary"]);

    // Job.
    let r = c
        .post(s.url("/v1/jobs"))
        .multipart(job_form(f, &cal))
        .send()
        .unwrap();
    assert_eq!(r.status(), 202);
    let id = r.json::<Value>().unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let t0 = Instant::now();
    let job = wait_done(&c, &s.url(&format!("/v1/jobs/{id}")));
    let server_s = t0.elapsed().as_secs_f64();
    assert_eq!(job["state"], "done", "{job}");
    assert_eq!(job["frames_done"], 10);
    assert_eq!(job["frames_total"], 10);

    // The CLI on the same files with the server's profile.
    let prof = s.data.join("calibrations").join(&cal);
    let cli_csv = work.path().join("cli.csv");
    let cli_json = work.path().join("cli.json");
    let t0 = Instant::now();
    run_cli(&[
        "localize",
        f.movie_path().to_str().unwrap(),
        "--calibration",
        prof.to_str().unwrap(),
        "--out",
        cli_csv.to_str().unwrap(),
    ]);
    let cli_s = t0.elapsed().as_secs_f64();
    run_cli(&[
        "localize",
        f.movie_path().to_str().unwrap(),
        "--calibration",
        prof.to_str().unwrap(),
        "--out",
        cli_json.to_str().unwrap(),
    ]);
    eprintln!("10 frames: server job {server_s:.3} s (submit→done, incl. polling), CLI {cli_s:.3} s (process incl. startup)");

    let csv = c
        .get(s.url(&format!("/v1/jobs/{id}/localizations?format=csv")))
        .send()
        .unwrap();
    assert_eq!(csv.status(), 200);
    assert_eq!(csv.headers()["content-type"], "text/csv");
    let csv = csv.text().unwrap();
    let cli_csv_text = std::fs::read_to_string(&cli_csv).unwrap();
    let n = cli_csv_text.lines().count() - 1;
    assert!(
        n >= 5,
        "too few localisations ({n}) for a meaningful comparison"
    );
    assert_eq!(csv, cli_csv_text, "server CSV differs from ckm localize");
    assert_eq!(job["localizations"].as_u64().unwrap() as usize, n);

    let js: Value = c
        .get(s.url(&format!("/v1/jobs/{id}/localizations?format=json")))
        .send()
        .unwrap()
        .json()
        .unwrap();
    let cli_js: Value = serde_json::from_str(&std::fs::read_to_string(&cli_json).unwrap()).unwrap();
    assert_eq!(js["columns"], cli_js["columns"]);
    assert_eq!(js["units"], cli_js["units"]);
    assert!(
        same_rows(&json_rows(&js), &json_rows(&cli_js)),
        "server JSON rows differ from ckm localize"
    );
    assert_eq!(js["metadata"]["counts"], cli_js["metadata"]["counts"]);

    // NDJSON and a frame filter (1-based inclusive 3:5 = 0-based frames 2, 3, 4).
    let nd = c
        .get(s.url(&format!(
            "/v1/jobs/{id}/localizations?format=ndjson&frames=3:5"
        )))
        .send()
        .unwrap()
        .text()
        .unwrap();
    let all = json_rows(&cli_js);
    let want: Vec<&Vec<f64>> = all.iter().filter(|r| (2.0..=4.0).contains(&r[1])).collect();
    let got: Vec<Value> = nd
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    assert_eq!(got.len(), want.len());
    for (g, w) in got.iter().zip(&want) {
        assert_eq!(g["id"].as_f64().unwrap(), w[0]);
        assert_eq!(g["frame"].as_f64().unwrap(), w[1]);
        assert_eq!(g["x"].as_f64().unwrap(), w[2]);
    }

    // Render.
    let png = c
        .get(s.url(&format!("/v1/jobs/{id}/render.png?pixel_nm=50")))
        .send()
        .unwrap();
    assert_eq!(png.status(), 200);
    assert_eq!(png.headers()["content-type"], "image/png");
    assert_eq!(&png.bytes().unwrap()[..8], b"\x89PNG\r\n\x1a\n");

    // Live session: 4 frames as TIFF, the remaining 6 as raw u16, frame numbers continue.
    let r = c
        .post(s.url("/v1/sessions"))
        .json(&serde_json::json!({"calibration_id": cal, "options": {}}))
        .send()
        .unwrap();
    assert_eq!(r.status(), 201);
    let sid = r.json::<Value>().unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let tiff4 = ckm::io::tiff::to_bytes_u16(&f.movie_frames[..4]).unwrap();
    let b1: Value = c
        .post(s.url(&format!("/v1/sessions/{sid}/frames")))
        .header("content-type", "image/tiff")
        .body(tiff4)
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(b1["metadata"]["first_frame"], 0);
    let (h, w) = f.movie_frames[0].dim();
    let mut raw = Vec::new();
    for fr in &f.movie_frames[4..] {
        for v in fr.iter() {
            raw.extend_from_slice(&v.to_le_bytes());
        }
    }
    let b2 = c
        .post(s.url(&format!(
            "/v1/sessions/{sid}/frames?width={w}&height={h}&count=6"
        )))
        .header("content-type", "application/octet-stream")
        .header("accept", "application/x-ndjson")
        .body(raw)
        .send()
        .unwrap();
    assert_eq!(b2.status(), 200);
    assert_eq!(b2.headers()["content-type"], "application/x-ndjson");
    let b2: Vec<Value> = b2
        .text()
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let mut live = json_rows(&b1);
    for o in &b2 {
        let cols = cli_js["columns"].as_array().unwrap();
        live.push(
            cols.iter()
                .map(|k| o[k.as_str().unwrap()].as_f64().unwrap_or(f64::NAN))
                .collect(),
        );
    }
    assert!(
        same_rows(&live, &json_rows(&cli_js)),
        "live session rows differ from ckm localize"
    );
    let since: Value = c
        .get(s.url(&format!("/v1/sessions/{sid}/localizations?since_frame=4")))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(json_rows(&since).len(), b2.len());
    let closed: Value = c
        .delete(s.url(&format!("/v1/sessions/{sid}")))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(closed["state"], "closed");
    let sjob = closed["job_id"].as_str().unwrap();
    let scsv = c
        .get(s.url(&format!("/v1/jobs/{sjob}/localizations")))
        .send()
        .unwrap()
        .text()
        .unwrap();
    assert_eq!(
        scsv, cli_csv_text,
        "closed session table differs from ckm localize"
    );
    // A closed session accepts no more frames.
    let r = c
        .post(s.url(&format!("/v1/sessions/{sid}/frames")))
        .header("content-type", "image/tiff")
        .body(f.movie.clone())
        .send()
        .unwrap();
    assert_eq!(r.status(), 409);

    // Metrics.
    let m = c.get(s.url("/metrics")).send().unwrap().text().unwrap();
    assert!(
        m.contains("ckm_items{kind=\"job\",state=\"done\"} 2"),
        "{m}"
    );
    assert!(m.contains("ckm_frames_processed_total 20"), "{m}");
    assert!(
        m.contains(&format!("ckm_localizations_total {}", 2 * n)),
        "{m}"
    );

    // Deleting a finished job removes it and its files.
    assert_eq!(
        c.delete(s.url(&format!("/v1/jobs/{id}")))
            .send()
            .unwrap()
            .status(),
        204
    );
    assert_eq!(
        c.get(s.url(&format!("/v1/jobs/{id}")))
            .send()
            .unwrap()
            .status(),
        404
    );
    assert!(!s.data.join("results").join(format!("{id}.csv")).exists());
}
