//! A `ckm serve` child process on a free loopback port with a temporary data directory, an HTTP client,
//! and the checks shared by the tests (polling until done, calibrating the fixture stack, problem bodies).

use std::net::TcpListener;
use std::path::PathBuf;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use reqwest::blocking::Client;
use serde_json::Value;

use crate::common::BIN;
use crate::fixtures::{calibration_form, fixtures};

/// A running `ckm serve` child process (killed on drop).
pub(crate) struct Server {
    child: Option<Child>,
    base: String,
    pub(crate) data: PathBuf,
    _keep: Option<tempfile::TempDir>,
    args: Vec<String>,
    pub(crate) port: u16,
}

/// A loopback port nobody listens on (yet).
fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

impl Server {
    /// Start `ckm serve` with options `extra` on a new data directory and a free port; waits until ready.
    pub(crate) fn start(extra: &[&str]) -> Server {
        let tmp = tempfile::tempdir().unwrap();
        let data = tmp.path().join("data");
        Self::start_on(data, Some(tmp), extra, free_port())
    }

    /// Start `ckm serve` on `data` and `port` (keeping `keep` alive as long as the server).
    fn start_on(
        data: PathBuf,
        keep: Option<tempfile::TempDir>,
        extra: &[&str],
        port: u16,
    ) -> Server {
        let args: Vec<String> = extra.iter().map(|s| s.to_string()).collect();
        let child = Command::new(BIN)
            .arg("serve")
            .arg("--addr")
            .arg(format!("127.0.0.1:{port}"))
            .arg("--data")
            .arg(&data)
            .args(&args)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let s = Server {
            child: Some(child),
            base: format!("http://127.0.0.1:{port}"),
            data,
            _keep: keep,
            args,
            port,
        };
        s.wait_ready();
        s
    }

    fn wait_ready(&self) {
        let c = Client::builder()
            .timeout(Duration::from_secs(2))
            .build()
            .unwrap();
        let t0 = Instant::now();
        while t0.elapsed() < Duration::from_secs(30) {
            if let Ok(r) = c.get(self.url("/healthz")).send() {
                if r.status() == 200 {
                    return;
                }
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        panic!("server did not become ready");
    }

    /// The server process's id (for its memory and descriptor counts in `/proc`).
    pub(crate) fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, |c| c.id())
    }

    /// The URL of path `p` on this server.
    pub(crate) fn url(&self, p: &str) -> String {
        format!("{}{p}", self.base)
    }

    /// kill -9 and restart on the same data directory and port.
    pub(crate) fn crash_and_restart(mut self) -> Server {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
        let keep = self._keep.take();
        let args: Vec<&str> = self.args.iter().map(|s| s.as_str()).collect();
        Server::start_on(self.data.clone(), keep, &args, self.port)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// A blocking client with a 120 s timeout.
pub(crate) fn client() -> Client {
    Client::builder()
        .timeout(Duration::from_secs(120))
        .build()
        .unwrap()
}

/// Poll `url` until `state` is terminal; returns the final JSON.
pub(crate) fn wait_done(c: &Client, url: &str) -> Value {
    let t0 = Instant::now();
    loop {
        let v: Value = c.get(url).send().unwrap().json().unwrap();
        let s = v["state"].as_str().unwrap_or("").to_string();
        if ["done", "failed", "cancelled"].contains(&s.as_str()) {
            return v;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "timeout waiting for {url}: {v}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
}

/// Calibrate the fixture stack on `s` and wait until it is done; returns the calibration's id.
pub(crate) fn calibrate(s: &Server, c: &Client) -> String {
    let r = c
        .post(s.url("/v1/calibrations"))
        .multipart(calibration_form(fixtures()))
        .send()
        .unwrap();
    assert_eq!(r.status(), 202);
    let v: Value = r.json().unwrap();
    let id = v["id"].as_str().unwrap().to_string();
    let done = wait_done(c, &s.url(&format!("/v1/calibrations/{id}")));
    assert_eq!(done["state"], "done", "{done}");
    id
}

/// `POST /v1/calibrations:import` with `body` as `ct`.
pub(crate) fn post_tar(
    c: &Client,
    s: &Server,
    ct: &str,
    body: Vec<u8>,
) -> reqwest::blocking::Response {
    c.post(s.url("/v1/calibrations:import"))
        .header("content-type", ct)
        .body(body)
        .send()
        .unwrap()
}

/// Check an error response: `status`, `application/problem+json`, and a body with `type`, `title`, `detail`.
pub(crate) fn assert_problem(r: reqwest::blocking::Response, status: u16, case: &str) {
    assert_eq!(r.status().as_u16(), status, "case {case}");
    assert_eq!(
        r.headers()
            .get("content-type")
            .map(|v| v.to_str().unwrap().to_string()),
        Some("application/problem+json".to_string()),
        "case {case}"
    );
    let v: Value = r
        .json()
        .unwrap_or_else(|e| panic!("case {case}: body is not JSON: {e}"));
    assert_eq!(v["status"], status, "case {case}: {v}");
    for k in ["type", "title", "detail"] {
        assert!(v[k].is_string(), "case {case}: no {k} in {v}");
    }
}

/// Status and problem detail of an error response (checks it is problem+json with that status).
pub(crate) fn problem_detail(r: reqwest::blocking::Response, status: u16, case: &str) -> String {
    assert_eq!(r.status().as_u16(), status, "case {case}");
    assert_eq!(
        r.headers()
            .get("content-type")
            .and_then(|v| v.to_str().ok()),
        Some("application/problem+json"),
        "case {case}"
    );
    let v: Value = r.json().unwrap();
    assert_eq!(v["status"], status, "case {case}: {v}");
    v["detail"].as_str().unwrap_or("").to_string()
}
