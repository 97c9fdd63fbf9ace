//! Hostile load (issue 39; ignored by default): 64 clients posting live-session frames at once, then a
//! flood of connections that never finish their headers. Prints the figures recorded in BENCHMARKS.md; run
//! with `cargo test --release --test api -- --ignored --nocapture hostile_load`.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::time::{Duration, Instant};

use serde_json::Value;

use crate::fixtures::fixtures;
use crate::server::{calibrate, client, Server};

/// A `/proc/<pid>/status` field in kB (0 when unreadable, e.g. not Linux).
fn proc_kb(pid: u32, key: &str) -> u64 {
    std::fs::read_to_string(format!("/proc/{pid}/status"))
        .ok()
        .and_then(|t| {
            t.lines()
                .find(|l| l.starts_with(key))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse().ok())
        })
        .unwrap_or(0)
}

/// Open file descriptors of process `pid`.
fn fds(pid: u32) -> usize {
    std::fs::read_dir(format!("/proc/{pid}/fd")).map_or(0, |d| d.count())
}

#[test]
#[ignore = "load test: 64 session clients and 2000 slow connections (about a minute)"]
fn hostile_load_sessions_and_slow_headers() {
    let f = fixtures();
    let s = Server::start(&[
        "--workers",
        "2",
        "--max-sessions",
        "64",
        "--max-session-uploads",
        "64",
    ]);
    let c = client();
    let cal = calibrate(&s, &c);
    let rss0 = proc_kb(s.pid(), "VmRSS:");
    // 64 clients, each a session of the fixture movie posted one frame per batch.
    let t0 = Instant::now();
    let per_client: Vec<(Vec<f64>, usize)> = std::thread::scope(|sc| {
        let hs: Vec<_> = (0..64)
            .map(|_| {
                sc.spawn(|| {
                    let c = client();
                    let mut lat = Vec::new();
                    let mut errors = 0;
                    let r = c
                        .post(s.url("/v1/sessions"))
                        .json(&serde_json::json!({"calibration_id": cal}))
                        .send()
                        .unwrap();
                    if r.status() != 201 {
                        eprintln!("session refused: {}", r.status());
                        return (lat, 1);
                    }
                    let sid = r.json::<Value>().unwrap()["id"]
                        .as_str()
                        .unwrap()
                        .to_string();
                    for k in 0..f.movie_frames.len() {
                        let b = ckm::io::tiff::to_bytes_u16(&f.movie_frames[k..k + 1]).unwrap();
                        let t = Instant::now();
                        let r = c
                            .post(s.url(&format!("/v1/sessions/{sid}/frames")))
                            .header("content-type", "image/tiff")
                            .body(b)
                            .send()
                            .unwrap();
                        if r.status() != 200 {
                            eprintln!("batch refused: {}", r.status());
                            errors += 1;
                        }
                        let _ = r.bytes();
                        lat.push(t.elapsed().as_secs_f64() * 1e3);
                    }
                    let r = c
                        .delete(s.url(&format!("/v1/sessions/{sid}")))
                        .send()
                        .unwrap();
                    if r.status() != 200 {
                        errors += 1;
                    }
                    (lat, errors)
                })
            })
            .collect();
        hs.into_iter().map(|h| h.join().unwrap()).collect()
    });
    let wall = t0.elapsed().as_secs_f64();
    let errors: usize = per_client.iter().map(|p| p.1).sum();
    let mut lat: Vec<f64> = per_client.into_iter().flat_map(|p| p.0).collect();
    lat.sort_by(f64::total_cmp);
    let q = |p: f64| lat[((lat.len() as f64 - 1.0) * p).round() as usize];
    let hwm = proc_kb(s.pid(), "VmHWM:");
    eprintln!(
        "64 session clients × {} one-frame batches: {} batches in {wall:.1} s, {errors} errors, latency p50 \
         {:.0} ms, p99 {:.0} ms, max {:.0} ms; RSS before {} MB, peak {} MB",
        fixtures().movie_frames.len(),
        lat.len(),
        q(0.5),
        q(0.99),
        q(1.0),
        rss0 / 1024,
        hwm / 1024
    );
    assert_eq!(errors, 0);
    drop(s);
    // 2000 connections that send half a request head and then nothing, on a server with a 5 s timeout.
    let s = Server::start(&["--request-timeout-s", "5"]);
    let c = client();
    let fds0 = fds(s.pid());
    let t0 = Instant::now();
    let mut slow = Vec::new();
    for _ in 0..2000 {
        let addr = format!("127.0.0.1:{}", s.port).parse().unwrap();
        if let Ok(mut k) = TcpStream::connect_timeout(&addr, Duration::from_secs(1)) {
            let _ = k.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ");
            k.set_read_timeout(Some(Duration::from_millis(1))).unwrap();
            slow.push(k);
        }
    }
    let opened = slow.len();
    std::thread::sleep(Duration::from_secs(1));
    let fds_peak = fds(s.pid());
    let rss_peak = proc_kb(s.pid(), "VmRSS:");
    // Healthy clients are still served meanwhile.
    let t = Instant::now();
    let ok = c
        .get(s.url("/healthz"))
        .send()
        .is_ok_and(|r| r.status() == 200);
    let health_ms = t.elapsed().as_secs_f64() * 1e3;
    let mut open_at = Vec::new();
    for secs in [6u64, 12, 30] {
        while t0.elapsed() < Duration::from_secs(secs) {
            std::thread::sleep(Duration::from_millis(100));
        }
        let mut still = 0;
        for k in &mut slow {
            let mut b = [0u8; 64];
            match k.read(&mut b) {
                Ok(0) => {}
                Ok(_) => {}
                Err(e)
                    if e.kind() == std::io::ErrorKind::WouldBlock
                        || e.kind() == std::io::ErrorKind::TimedOut =>
                {
                    still += 1
                }
                Err(_) => {}
            }
        }
        open_at.push((secs, still, fds(s.pid())));
    }
    eprintln!(
        "{opened} slow-header connections (timeout 5 s, cap 512): server fds {fds0} → {fds_peak}, RSS {} MB; \
         /healthz meanwhile {} in {health_ms:.0} ms; still open (client view, server fds): {open_at:?}",
        rss_peak / 1024,
        if ok { "200" } else { "failed" },
    );
    assert!(ok);
    assert_eq!(open_at.last().map(|o| o.1), Some(0));
}
