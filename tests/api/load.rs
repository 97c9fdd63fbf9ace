//! Load and throughput (ignored by default: slow on 2 cores): twenty concurrent clients, and the server's
//! job and live paths against `ckm localize` on the same data.

use std::io::Read;
use std::time::{Duration, Instant};

use ckm::instrument::setup::Setup;
use ckm::instrument::simulate::{simulate_calibration, simulate_movie, CalibrationSim, MovieSim};
use reqwest::blocking::multipart;
use serde_json::Value;

use crate::common::ckm_ok as run_cli;
use crate::fixtures::{fixtures, job_form, json_rows, same_rows};
use crate::server::{calibrate, client, post_tar, wait_done, Server};

#[test]
#[ignore = "load test: 20 concurrent clients (slow on 2 cores)"]
fn twenty_concurrent_clients_each_run_a_job_and_a_session() {
    let f = fixtures();
    let s = Server::start(&[
        "--workers",
        "2",
        "--max-queued",
        "64",
        "--max-sessions",
        "64",
        "--max-session-uploads",
        "64",
    ]);
    let c = client();
    let cal = calibrate(&s, &c);
    // Reference row count from one job.
    let r = c
        .post(s.url("/v1/jobs"))
        .multipart(job_form(f, &cal))
        .send()
        .unwrap();
    let id = r.json::<Value>().unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let want = wait_done(&c, &s.url(&format!("/v1/jobs/{id}")))["localizations"]
        .as_u64()
        .unwrap();
    let t0 = Instant::now();
    std::thread::scope(|sc| {
        for _ in 0..20 {
            sc.spawn(|| {
                let c = client();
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
                let r = c
                    .post(s.url("/v1/sessions"))
                    .json(&serde_json::json!({"calibration_id": cal}))
                    .send()
                    .unwrap();
                assert_eq!(r.status(), 201);
                let sid = r.json::<Value>().unwrap()["id"]
                    .as_str()
                    .unwrap()
                    .to_string();
                let mut live = 0;
                for k in 0..f.movie_frames.len() {
                    let b = ckm::io::tiff::to_bytes_u16(&f.movie_frames[k..k + 1]).unwrap();
                    let r = c
                        .post(s.url(&format!("/v1/sessions/{sid}/frames")))
                        .header("content-type", "image/tiff")
                        .body(b)
                        .send()
                        .unwrap();
                    assert_eq!(r.status(), 200);
                    live += json_rows(&r.json::<Value>().unwrap()).len() as u64;
                }
                assert_eq!(live, want);
                let closed: Value = c
                    .delete(s.url(&format!("/v1/sessions/{sid}")))
                    .send()
                    .unwrap()
                    .json()
                    .unwrap();
                assert_eq!(closed["localizations"].as_u64().unwrap(), want);
                let v = wait_done(&c, &s.url(&format!("/v1/jobs/{id}")));
                assert_eq!(v["state"], "done");
                assert_eq!(v["localizations"].as_u64().unwrap(), want);
                let mut body = String::new();
                c.get(s.url(&format!("/v1/jobs/{id}/localizations")))
                    .send()
                    .unwrap()
                    .read_to_string(&mut body)
                    .unwrap();
                assert_eq!(body.lines().count() as u64, want + 1);
            });
        }
    });
    eprintln!(
        "20 clients × (10-frame job + 10-frame session): {:.2} s",
        t0.elapsed().as_secs_f64()
    );
}

/// Throughput of the server (job upload path, live session path) against `ckm localize` on the same data and
/// the same binary; prints the numbers recorded in BENCHMARKS.md. Run with
/// `cargo test --release --test api -- --ignored --nocapture server_throughput`.
#[test]
#[ignore = "benchmark: 2 × 256 × 256 px, 200 frames (about a minute on 2 cores)"]
fn server_throughput_matches_the_cli() {
    let setup = Setup::demo();
    let dir = tempfile::tempdir().unwrap();
    let cal = simulate_calibration(
        &setup,
        &CalibrationSim {
            channel_px: (256, 256),
            beads: 30,
            min_separation_px: 40.0,
            margin_px: 26.0,
            z_start_nm: -10000.0,
            z_step_nm: 200.0,
            z_count: 101,
            photons: 1e6,
            ..Default::default()
        },
        None,
        &|_| {},
    )
    .unwrap();
    let stack = dir.path().join("stack.tif");
    ckm::io::tiff::write_stack_u16(&stack, &cal.frames).unwrap();
    drop(cal);
    let prof = dir.path().join("prof");
    run_cli(&[
        "calibrate",
        stack.to_str().unwrap(),
        "--z-start-nm=-10000",
        "--z-step-nm=200",
        "--out",
        prof.to_str().unwrap(),
    ]);
    let n_frames = 200;
    let movie = simulate_movie(
        &setup,
        &MovieSim {
            channel_px: (256, 256),
            frames: n_frames,
            density_per_um2: 0.0118,
            margin_px: 20.0,
            ..Default::default()
        },
        None,
        &|_| {},
    )
    .unwrap();
    let movie_path = dir.path().join("movie.tif");
    ckm::io::tiff::write_stack_u16(&movie_path, &movie.frames).unwrap();
    let movie_bytes = std::fs::read(&movie_path).unwrap();
    let runs = 3;
    let seconds_of = |v: &Value| v["metadata"]["seconds"].as_f64().unwrap_or(f64::NAN);

    // CLI: best of `runs`, process wall time and the localiser's own time.
    let out = dir.path().join("cli.json");
    let (mut cli_wall, mut cli_loc) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..runs {
        let t0 = Instant::now();
        run_cli(&[
            "localize",
            movie_path.to_str().unwrap(),
            "--calibration",
            prof.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        cli_wall = cli_wall.min(t0.elapsed().as_secs_f64());
        let v: Value = serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap();
        cli_loc = cli_loc.min(seconds_of(&v));
    }
    let cli_rows =
        json_rows(&serde_json::from_str(&std::fs::read_to_string(&out).unwrap()).unwrap());

    let s = Server::start(&["--workers", "2", "--max-upload-mb", "1024"]);
    let c = client();
    let mut b = tar::Builder::new(Vec::new());
    b.append_dir_all("prof", &prof).unwrap();
    let r = post_tar(&c, &s, "application/x-tar", b.into_inner().unwrap());
    assert_eq!(r.status(), 201);
    let calid = r.json::<Value>().unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();

    // Job path: POST (upload) → done, polled every 5 ms; and the localiser's own time.
    let (mut job_wall, mut job_loc) = (f64::INFINITY, f64::INFINITY);
    for _ in 0..runs {
        let form = multipart::Form::new()
            .text("calibration_id", calid.clone())
            .part(
                "frames",
                multipart::Part::bytes(movie_bytes.clone()).file_name("m.tif"),
            );
        let t0 = Instant::now();
        let r = c.post(s.url("/v1/jobs")).multipart(form).send().unwrap();
        assert_eq!(r.status(), 202);
        let id = r.json::<Value>().unwrap()["id"]
            .as_str()
            .unwrap()
            .to_string();
        loop {
            let v: Value = c
                .get(s.url(&format!("/v1/jobs/{id}")))
                .send()
                .unwrap()
                .json()
                .unwrap();
            if v["state"] == "done" {
                break;
            }
            assert!(
                ["queued", "running"].contains(&v["state"].as_str().unwrap()),
                "{v}"
            );
            std::thread::sleep(Duration::from_millis(5));
        }
        job_wall = job_wall.min(t0.elapsed().as_secs_f64());
        let v: Value = c
            .get(s.url(&format!("/v1/jobs/{id}/localizations?format=json")))
            .send()
            .unwrap()
            .json()
            .unwrap();
        job_loc = job_loc.min(seconds_of(&v));
        assert!(
            same_rows(&json_rows(&v), &cli_rows),
            "job rows differ from the CLI"
        );
    }

    // Live path: raw u16 batches of 20 frames, one client, sequential requests.
    let (w, h) = (movie.frames[0].ncols(), movie.frames[0].nrows());
    let batches: Vec<Vec<u8>> = movie
        .frames
        .chunks(20)
        .map(|fs| {
            fs.iter()
                .flat_map(|f| f.iter().flat_map(|v| v.to_le_bytes()).collect::<Vec<u8>>())
                .collect()
        })
        .collect();
    let mut live_wall = f64::INFINITY;
    for _ in 0..runs {
        let r = c
            .post(s.url("/v1/sessions"))
            .json(&serde_json::json!({"calibration_id": calid}))
            .send()
            .unwrap();
        assert_eq!(r.status(), 201);
        let sid = r.json::<Value>().unwrap()["id"]
            .as_str()
            .unwrap()
            .to_string();
        let t0 = Instant::now();
        let mut rows = 0;
        for b in &batches {
            let r = c
                .post(s.url(&format!("/v1/sessions/{sid}/frames?width={w}&height={h}")))
                .header("content-type", "application/octet-stream")
                .body(b.clone())
                .send()
                .unwrap();
            assert_eq!(r.status(), 200);
            rows += json_rows(&r.json::<Value>().unwrap()).len();
        }
        live_wall = live_wall.min(t0.elapsed().as_secs_f64());
        assert_eq!(
            rows,
            cli_rows.len(),
            "session row count differs from the CLI"
        );
        c.delete(s.url(&format!("/v1/sessions/{sid}")))
            .send()
            .unwrap();
    }
    let fps = |t: f64| n_frames as f64 / t;
    eprintln!(
        "{n_frames} frames 2×256×256, {} localisations, best of {runs}:\n\
         CLI  ckm localize: process {:.2} s = {:.1} frames/s; localiser {:.2} s = {:.1} frames/s\n\
         job  POST→done:    {:.2} s = {:.1} frames/s ({:+.1} % vs CLI process); localiser {:.2} s = {:.1} frames/s ({:+.1} %)\n\
         live 10×20-frame raw batches: {:.2} s = {:.1} frames/s ({:+.1} % vs CLI process, {:+.1} % vs CLI localiser)",
        cli_rows.len(),
        cli_wall,
        fps(cli_wall),
        cli_loc,
        fps(cli_loc),
        job_wall,
        fps(job_wall),
        100.0 * (fps(job_wall) / fps(cli_wall) - 1.0),
        job_loc,
        fps(job_loc),
        100.0 * (fps(job_loc) / fps(cli_loc) - 1.0),
        live_wall,
        fps(live_wall),
        100.0 * (fps(live_wall) / fps(cli_wall) - 1.0),
        100.0 * (fps(live_wall) / fps(cli_loc) - 1.0),
    );
}
