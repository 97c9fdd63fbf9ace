//! Running the server: work interrupted by a crash is failed and never served half-written, the bearer
//! token, `/healthz` while every worker is busy, the bounded queue, and request timeouts.

use std::time::{Duration, Instant};

use reqwest::blocking::multipart;
use serde_json::Value;

use crate::fixtures::{calibration_form, demo_files, fixtures, job_form, raw_tar};
use crate::server::{assert_problem, calibrate, client, wait_done, Server};
use crate::wire::{futures_free_body, raw_request_headers_only, stalled_post};

#[test]
fn a_crash_leaves_interrupted_work_failed_and_serves_no_partial_result() {
    let f = fixtures();
    let s = Server::start(&["--workers", "1"]);
    let c = client();
    let cal = calibrate(&s, &c);
    // One worker: a second calibration (about a second) runs, the jobs wait behind it.
    let r = c
        .post(s.url("/v1/calibrations"))
        .multipart(calibration_form(f))
        .send()
        .unwrap();
    let cal2 = r.json::<Value>().unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    let mut ids = Vec::new();
    for _ in 0..3 {
        let r = c
            .post(s.url("/v1/jobs"))
            .multipart(job_form(f, &cal))
            .send()
            .unwrap();
        assert_eq!(r.status(), 202);
        ids.push(
            r.json::<Value>().unwrap()["id"]
                .as_str()
                .unwrap()
                .to_string(),
        );
    }
    let s = s.crash_and_restart();
    let mut interrupted = 0;
    for id in &ids {
        let v: Value = c
            .get(s.url(&format!("/v1/jobs/{id}")))
            .send()
            .unwrap()
            .json()
            .unwrap();
        let r = c
            .get(s.url(&format!("/v1/jobs/{id}/localizations")))
            .send()
            .unwrap();
        match v["state"].as_str().unwrap() {
            "failed" => {
                assert_eq!(v["error"], "interrupted", "{v}");
                interrupted += 1;
                assert_problem(r, 409, "results of an interrupted job");
                assert!(!s.data.join("results").join(format!("{id}.csv")).exists());
            }
            // The first job may have finished before the kill: then its result is complete.
            "done" => {
                assert_eq!(r.status(), 200);
                assert_eq!(
                    r.text().unwrap().lines().count() as u64,
                    v["localizations"].as_u64().unwrap() + 1
                );
            }
            other => panic!("job {id} is {other} after restart"),
        }
    }
    assert!(interrupted >= 2, "the queued jobs are interrupted");
    let v: Value = c
        .get(s.url(&format!("/v1/calibrations/{cal2}")))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(v["state"], "failed");
    assert_eq!(v["error"], "interrupted");
    // Nothing half-written is left in tmp/ or uploads/, and the old calibration still works.
    assert_eq!(std::fs::read_dir(s.data.join("tmp")).unwrap().count(), 0);
    assert_eq!(
        std::fs::read_dir(s.data.join("uploads")).unwrap().count(),
        0
    );
    let r = c
        .post(s.url("/v1/jobs"))
        .multipart(job_form(f, &cal))
        .send()
        .unwrap();
    let id = r.json::<Value>().unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(
        wait_done(&c, &s.url(&format!("/v1/jobs/{id}")))["state"],
        "done"
    );
}

#[test]
fn bearer_token_is_required_except_on_healthz() {
    let dir = tempfile::tempdir().unwrap();
    let tok = dir.path().join("token");
    std::fs::write(&tok, "s3cret-token-value\n").unwrap();
    let s = Server::start(&["--token-file", tok.to_str().unwrap()]);
    let c = client();
    assert_eq!(c.get(s.url("/healthz")).send().unwrap().status(), 200);
    assert_problem(c.get(s.url("/v1/jobs")).send().unwrap(), 401, "no token");
    assert_problem(
        c.get(s.url("/v1/jobs"))
            .bearer_auth("s3cret-token-valuX")
            .send()
            .unwrap(),
        401,
        "wrong token",
    );
    assert_problem(
        c.get(s.url("/v1/jobs"))
            .bearer_auth("s3cret")
            .send()
            .unwrap(),
        401,
        "prefix of the token",
    );
    assert_problem(
        c.get(s.url("/metrics")).send().unwrap(),
        401,
        "metrics without token",
    );
    assert_problem(
        c.post(s.url("/v1/calibrations"))
            .multipart(multipart::Form::new().text("z_start_nm", "0"))
            .send()
            .unwrap(),
        401,
        "upload without token",
    );
    // An upload with a body: rejected from the headers, before the body is read.
    let (status, ct, _) = raw_request_headers_only(
        s.port,
        "/v1/jobs",
        "multipart/form-data; boundary=X",
        1 << 20,
    );
    assert_eq!((status, ct.as_str()), (401, "application/problem+json"));
    let r = c
        .get(s.url("/v1/jobs"))
        .bearer_auth("s3cret-token-value")
        .send()
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.headers().contains_key("x-request-id"));
}

#[test]
fn healthz_answers_quickly_while_all_workers_are_busy_and_the_queue_is_bounded() {
    let f = fixtures();
    let s = Server::start(&["--workers", "1", "--max-queued", "2"]);
    let c = client();
    // Keep the only worker busy with calibrations (about a second each) and fill the queue.
    let mut accepted = 0;
    let mut rejected = None;
    for _ in 0..4 {
        let r = c
            .post(s.url("/v1/calibrations"))
            .multipart(calibration_form(f))
            .send()
            .unwrap();
        match r.status().as_u16() {
            202 => accepted += 1,
            429 => {
                assert!(r.headers().contains_key("retry-after"));
                rejected = Some(r);
                break;
            }
            st => panic!("unexpected {st}"),
        }
    }
    assert_eq!(accepted, 3, "one running + two queued");
    assert_problem(
        rejected.expect("the fourth submission is refused"),
        429,
        "queue full",
    );
    let m = c.get(s.url("/metrics")).send().unwrap().text().unwrap();
    assert!(m.contains("ckm_busy_workers 1"), "{m}");
    assert!(m.contains("ckm_queue_depth 2"), "{m}");
    let mut ms = Vec::new();
    for _ in 0..20 {
        let t0 = Instant::now();
        let r = c.get(s.url("/healthz")).send().unwrap();
        ms.push(t0.elapsed().as_secs_f64() * 1e3);
        assert_eq!(r.status(), 200);
    }
    ms.sort_by(|a, b| a.partial_cmp(b).unwrap());
    eprintln!(
        "healthz while busy: median {:.2} ms, max {:.2} ms",
        ms[10], ms[19]
    );
    assert!(
        ms[10] < 50.0,
        "median healthz latency {:.1} ms while workers are busy",
        ms[10]
    );
}

#[test]
fn stalled_clients_get_408_but_slow_steady_uploads_are_not_cut() {
    let f = fixtures();
    let s = Server::start(&["--workers", "1", "--request-timeout-s", "0.6"]);
    let c = client();
    // A JSON request whose body never comes.
    let (st, t) = stalled_post(s.port, "/v1/sessions", "application/json", 100, b"{\"calib");
    assert_eq!(st, 408, "stalled JSON body");
    assert!((0.5..5.0).contains(&t), "408 after {t:.2} s");
    // An upload that stalls midway.
    let (st, t) = stalled_post(
        s.port,
        "/v1/jobs",
        "multipart/form-data; boundary=XyZ",
        100_000,
        b"--XyZ\r\nContent-Disposition: form-data; name=\"frames\"; filename=\"m.tif\"\r\n\r\nII*\0",
    );
    assert_eq!(st, 408, "stalled upload");
    assert!((0.5..5.0).contains(&t), "408 after {t:.2} s");
    // A slow but steady upload taking longer than the timeout (1.5 MB in 12 pieces over ~2 s) succeeds.
    let tar = raw_tar(&demo_files());
    let pieces: Vec<Vec<u8>> = tar.chunks(tar.len() / 12 + 1).map(|c| c.to_vec()).collect();
    let stream = futures_free_body(pieces, Duration::from_millis(170));
    let t0 = Instant::now();
    let r = c
        .post(s.url("/v1/calibrations:import"))
        .header("content-type", "application/x-tar")
        .body(reqwest::blocking::Body::new(stream))
        .send()
        .unwrap();
    assert!(t0.elapsed() > Duration::from_millis(1200));
    assert_eq!(r.status(), 201);
    let cal = r.json::<Value>().unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    // A non-upload request that cannot be answered in time (its worker is busy calibrating) → 408.
    for _ in 0..2 {
        let r = c
            .post(s.url("/v1/calibrations"))
            .multipart(calibration_form(f))
            .send()
            .unwrap();
        assert_eq!(r.status(), 202);
    }
    let r = c
        .get(s.url(&format!("/v1/calibrations/{cal}/plots/psf_focus.png")))
        .send()
        .unwrap();
    assert_problem(r, 408, "plot while the only worker is busy");
    assert_eq!(c.get(s.url("/healthz")).send().unwrap().status(), 200);
}
