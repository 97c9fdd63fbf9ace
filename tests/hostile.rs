//! The service attacked as a hostile or careless client would (issue 39): browser attacks on a token-less
//! server (DNS rebinding, CSRF), slow clients and connection floods (real sockets), parallel submissions
//! against the queue bound, deleting a calibration in use, decompression bombs (checked from the declared
//! sizes and the decoded-bytes budget, never by allocating them), session caps and idle expiry, and the
//! small contract points (canonical ids, 422 for ranges, no CLI names or raw bytes in messages, file modes,
//! plots served when their cache cannot be written).
//!
//! Everything runs in process: the router through `tower::ServiceExt::oneshot`, or [`serve_on`] on a
//! loopback port for the connection-level cases. The calibration is the repository's demo profile
//! (2 × 128 × 128 px camera, frames 256 × 128 px), imported as a tarball.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Duration;

use axum::body::{Body, Bytes};
use axum::http::{header, HeaderMap, Method, Request, StatusCode};
use axum::Router;
use ckm::service::{
    app, decode_frame_batch, exposure_warning, host_allowed, serve_on, AppState, BatchLimits,
    Config,
};
use serde_json::{json, Value};
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tower::ServiceExt;

const FRAME_W: usize = 256;
const FRAME_H: usize = 128;

fn demo_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/demo")
}

/// A server state on a fresh data directory with `edit` applied to the default configuration.
fn server(edit: impl FnOnce(&mut Config)) -> (tempfile::TempDir, AppState, Router) {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = Config::new(dir.path());
    edit(&mut cfg);
    let st = AppState::open(cfg).unwrap();
    let r = app(st.clone());
    (dir, st, r)
}

struct Reply {
    status: StatusCode,
    headers: HeaderMap,
    body: Bytes,
}

impl Reply {
    fn json(&self) -> Value {
        serde_json::from_slice(&self.body).unwrap_or(Value::Null)
    }
    fn detail(&self) -> String {
        self.json()["detail"].as_str().unwrap_or("").to_string()
    }
}

async fn call(r: &Router, req: Request<Body>) -> Reply {
    let resp = r.clone().oneshot(req).await.unwrap();
    let status = resp.status();
    let headers = resp.headers().clone();
    let body = axum::body::to_bytes(resp.into_body(), usize::MAX)
        .await
        .unwrap();
    Reply {
        status,
        headers,
        body,
    }
}

fn get(uri: &str) -> Request<Body> {
    Request::get(uri).body(Body::empty()).unwrap()
}

/// A multipart/form-data body of (name, file name, bytes) parts and its content type.
fn multipart(parts: &[(&str, Option<&str>, &[u8])]) -> (String, Vec<u8>) {
    let b = "ckm-hostile-boundary-7f3a";
    let mut body = Vec::new();
    for (name, file, data) in parts {
        write!(
            body,
            "--{b}\r\nContent-Disposition: form-data; name=\"{name}\""
        )
        .unwrap();
        if let Some(f) = file {
            write!(
                body,
                "; filename=\"{f}\"\r\nContent-Type: application/octet-stream"
            )
            .unwrap();
        }
        body.extend_from_slice(b"\r\n\r\n");
        body.extend_from_slice(data);
        body.extend_from_slice(b"\r\n");
    }
    write!(body, "--{b}--\r\n").unwrap();
    (format!("multipart/form-data; boundary={b}"), body)
}

fn post_form(uri: &str, parts: &[(&str, Option<&str>, &[u8])]) -> Request<Body> {
    let (ct, body) = multipart(parts);
    Request::post(uri)
        .header(header::CONTENT_TYPE, ct)
        .body(Body::from(body))
        .unwrap()
}

fn post_json(uri: &str, v: &Value) -> Request<Body> {
    Request::post(uri)
        .header(header::CONTENT_TYPE, "application/json")
        .body(Body::from(v.to_string()))
        .unwrap()
}

/// The demo profile as an uncompressed tarball.
fn demo_tar() -> Vec<u8> {
    let mut b = tar::Builder::new(Vec::new());
    for name in ckm::service::import::PROFILE_FILES {
        b.append_path_with_name(demo_dir().join(name), name)
            .unwrap();
    }
    b.into_inner().unwrap()
}

/// Import the demo profile; its calibration id.
async fn import_demo(r: &Router) -> String {
    let req = Request::post("/v1/calibrations:import")
        .header(header::CONTENT_TYPE, "application/x-tar")
        .body(Body::from(demo_tar()))
        .unwrap();
    let rep = call(r, req).await;
    assert_eq!(rep.status, StatusCode::CREATED, "{}", rep.detail());
    rep.json()["id"].as_str().unwrap().to_string()
}

/// Import the demo profile and open a session on it; the calibration's and the session's ids.
async fn open_demo_session(r: &Router) -> (String, String) {
    let cal = import_demo(r).await;
    let rep = call(
        r,
        post_json("/v1/sessions", &json!({ "calibration_id": cal })),
    )
    .await;
    assert_eq!(rep.status, StatusCode::CREATED, "{}", rep.detail());
    (cal, rep.json()["id"].as_str().unwrap().to_string())
}

/// A movie of `n` dark frames of the demo camera.
fn movie(n: usize) -> Vec<u8> {
    let frames: Vec<ndarray::Array2<u16>> = (0..n)
        .map(|k| ndarray::Array2::from_elem((FRAME_H, FRAME_W), 100 + k as u16))
        .collect();
    ckm::io::tiff::to_bytes_u16(&frames).unwrap()
}

/// A little-endian TIFF whose pages have the declared (width, height) and, as their single strip,
/// `data` (uncompressed 16-bit samples declared; the strip is as long as `data`, so a large declared page
/// is a short, truncated strip). Only headers matter to the size checks.
fn declared_tiff(pages: &[(u32, u32, Vec<u8>)]) -> Vec<u8> {
    let mut out = b"II*\0".to_vec();
    out.extend_from_slice(&0u32.to_le_bytes());
    let mut prev_link = 4usize;
    for (w, h, data) in pages {
        let strip_at = out.len() as u32;
        out.extend_from_slice(data);
        if out.len() % 2 == 1 {
            out.push(0);
        }
        let ifd_at = out.len();
        out[prev_link..prev_link + 4].copy_from_slice(&(ifd_at as u32).to_le_bytes());
        let declared = w * h * 2;
        let entries: [(u16, u16, u32); 9] = [
            (256, 4, *w),
            (257, 4, *h),
            (258, 3, 16),
            (259, 3, 1),
            (262, 3, 1),
            (273, 4, strip_at),
            (277, 3, 1),
            (278, 4, *h),
            (279, 4, declared),
        ];
        out.extend_from_slice(&(entries.len() as u16).to_le_bytes());
        for (tag, ty, v) in entries {
            out.extend_from_slice(&tag.to_le_bytes());
            out.extend_from_slice(&ty.to_le_bytes());
            out.extend_from_slice(&1u32.to_le_bytes());
            if ty == 3 {
                out.extend_from_slice(&(v as u16).to_le_bytes());
                out.extend_from_slice(&[0, 0]);
            } else {
                out.extend_from_slice(&v.to_le_bytes());
            }
        }
        prev_link = out.len();
        out.extend_from_slice(&0u32.to_le_bytes());
    }
    out
}

// -------------------------------------------------------------------------------------------------------
// (a) Browser attacks

#[tokio::test]
async fn dns_rebinding_host_is_refused() {
    let (_d, _st, r) = server(|c| c.allowed_hosts = vec!["ckm.lab".into()]);
    let with_host = |h: &str| {
        Request::get("/v1/calibrations")
            .header(header::HOST, h)
            .body(Body::empty())
            .unwrap()
    };
    let rep = call(&r, with_host("evil.example:8571")).await;
    assert_eq!(rep.status, StatusCode::FORBIDDEN);
    assert!(!rep.body.windows(12).any(|w| w == b"calibrations"));
    for ok in [
        "localhost:8571",
        "127.0.0.1:8571",
        "[::1]:8571",
        "ckm.lab",
        "CKM.LAB:80",
    ] {
        assert_eq!(call(&r, with_host(ok)).await.status, StatusCode::OK, "{ok}");
    }
    // A LAN address is only accepted when the server listens on it (or on every address).
    let mut cfg = Config::new("unused");
    assert!(!host_allowed(&cfg, "192.168.1.5:8571"));
    cfg.bind_ip = Some("192.168.1.5".parse().unwrap());
    assert!(host_allowed(&cfg, "192.168.1.5:8571"));
    assert!(!host_allowed(&cfg, "192.168.1.6:8571"));
    assert!(!host_allowed(&cfg, "192.168.1.5.evil.example"));
    cfg.bind_ip = Some("0.0.0.0".parse().unwrap());
    assert!(host_allowed(&cfg, "10.0.0.7"));
    assert!(!host_allowed(&cfg, "evil.example"));
    cfg.allowed_hosts = vec!["*".into()];
    assert!(host_allowed(&cfg, "evil.example"));
}

#[tokio::test]
async fn cross_origin_state_changes_are_refused_unless_allowed() {
    let (_d, _st, r) = server(|c| c.cors_origins = vec!["http://app.lab:3000".into()]);
    let body = json!({"calibration_id": "0b7e7c52-3f1a-4d2e-9c7b-1a2b3c4d5e6f"});
    let with = |origin: &str, method: Method, uri: &str| {
        Request::builder()
            .method(method)
            .uri(uri)
            .header(header::HOST, "127.0.0.1:8571")
            .header(header::ORIGIN, origin)
            .header(header::CONTENT_TYPE, "application/json")
            .body(Body::from(body.to_string()))
            .unwrap()
    };
    // CSRF: a page of another site posting a form or deleting.
    for (m, uri) in [
        (Method::POST, "/v1/sessions"),
        (
            Method::DELETE,
            "/v1/calibrations/0b7e7c52-3f1a-4d2e-9c7b-1a2b3c4d5e6f",
        ),
    ] {
        let rep = call(&r, with("http://evil.example", m.clone(), uri)).await;
        assert_eq!(rep.status, StatusCode::FORBIDDEN, "{m} {uri}");
        let rep = call(&r, with("null", m.clone(), uri)).await;
        assert_eq!(
            rep.status,
            StatusCode::FORBIDDEN,
            "{m} {uri} from a null origin"
        );
    }
    // The server's own pages and the allowed origin reach the handler (404: no such calibration).
    let rep = call(
        &r,
        with("http://127.0.0.1:8571", Method::POST, "/v1/sessions"),
    )
    .await;
    assert_eq!(rep.status, StatusCode::NOT_FOUND, "{}", rep.detail());
    assert!(rep
        .headers
        .get(header::ACCESS_CONTROL_ALLOW_ORIGIN)
        .is_none());
    let rep = call(
        &r,
        with("http://app.lab:3000", Method::POST, "/v1/sessions"),
    )
    .await;
    assert_eq!(rep.status, StatusCode::NOT_FOUND);
    assert_eq!(
        rep.headers[header::ACCESS_CONTROL_ALLOW_ORIGIN],
        "http://app.lab:3000"
    );
    // Preflights: answered for the allowed origin only.
    let pre = |origin: &str| {
        Request::builder()
            .method(Method::OPTIONS)
            .uri("/v1/jobs")
            .header(header::ORIGIN, origin)
            .header(header::ACCESS_CONTROL_REQUEST_METHOD, "POST")
            .body(Body::empty())
            .unwrap()
    };
    let rep = call(&r, pre("http://app.lab:3000")).await;
    assert_eq!(rep.status, StatusCode::NO_CONTENT);
    assert!(rep.headers[header::ACCESS_CONTROL_ALLOW_METHODS]
        .to_str()
        .unwrap()
        .contains("POST"));
    assert_eq!(
        call(&r, pre("http://evil.example")).await.status,
        StatusCode::FORBIDDEN
    );
    // Reads from another origin are not refused (the browser hides them without CORS headers).
    let rep = call(
        &r,
        Request::get("/v1/calibrations")
            .header(header::ORIGIN, "http://evil.example")
            .body(Body::empty())
            .unwrap(),
    )
    .await;
    assert_eq!(rep.status, StatusCode::OK);
    assert!(rep
        .headers
        .get(header::ACCESS_CONTROL_ALLOW_ORIGIN)
        .is_none());
}

#[test]
fn exposed_without_token_warns() {
    let warn = |a: &str, t: bool| exposure_warning(&a.parse().unwrap(), t);
    assert!(warn("0.0.0.0:8571", false).is_some_and(|w| w.contains("0.0.0.0:8571")));
    assert!(warn("192.168.1.5:8571", false).is_some());
    assert!(warn("0.0.0.0:8571", true).is_none());
    assert!(warn("127.0.0.1:8571", false).is_none());
    assert!(warn("[::1]:8571", false).is_none());
}

// -------------------------------------------------------------------------------------------------------
// (b) Slow clients, on a real socket

/// Serve `cfg` on a loopback port; its address and the sender that stops it.
async fn serve_socket(cfg: Config) -> (std::net::SocketAddr, tokio::sync::oneshot::Sender<()>) {
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (tx, rx) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(async move {
        serve_on(listener, cfg, async {
            let _ = rx.await;
        })
        .await
        .unwrap();
    });
    (addr, tx)
}

/// Read until the peer closes; what was read, or None if it stays open for `wait`.
async fn read_until_closed(s: &mut tokio::net::TcpStream, wait: Duration) -> Option<Vec<u8>> {
    let mut got = Vec::new();
    let mut buf = [0u8; 4096];
    let end = tokio::time::Instant::now() + wait;
    loop {
        match tokio::time::timeout_at(end, s.read(&mut buf)).await {
            Err(_) => return None,
            Ok(Ok(0)) | Ok(Err(_)) => return Some(got),
            Ok(Ok(n)) => got.extend_from_slice(&buf[..n]),
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn unfinished_headers_are_closed_at_the_timeout() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = Config::new(dir.path());
    cfg.request_timeout = Duration::from_millis(400);
    let (addr, _stop) = serve_socket(cfg).await;
    let mut conns = Vec::new();
    for _ in 0..20 {
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        s.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: ")
            .await
            .unwrap();
        conns.push(s);
    }
    let t0 = tokio::time::Instant::now();
    for s in &mut conns {
        assert!(
            read_until_closed(s, Duration::from_secs(5)).await.is_some(),
            "a connection with unfinished headers stayed open"
        );
    }
    assert!(t0.elapsed() < Duration::from_secs(5));
    // A complete request on a fresh connection is still served.
    let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
    s.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let got = read_until_closed(&mut s, Duration::from_secs(5))
        .await
        .unwrap();
    assert!(got.starts_with(b"HTTP/1.1 200"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_beyond_the_cap_wait() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = Config::new(dir.path());
    cfg.max_connections = 2;
    let (addr, _stop) = serve_socket(cfg).await;
    let mut idle = Vec::new();
    for _ in 0..2 {
        let mut s = tokio::net::TcpStream::connect(addr).await.unwrap();
        s.write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            .await
            .unwrap();
        // Read the reply; the connection stays open (keep-alive) and holds its place.
        let mut buf = [0u8; 1024];
        let n = s.read(&mut buf).await.unwrap();
        assert!(buf[..n].starts_with(b"HTTP/1.1 200"));
        idle.push(s);
    }
    let mut third = tokio::net::TcpStream::connect(addr).await.unwrap();
    third
        .write_all(b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        .await
        .unwrap();
    let mut buf = [0u8; 1024];
    assert!(
        tokio::time::timeout(Duration::from_millis(500), third.read(&mut buf))
            .await
            .is_err(),
        "a third connection was served although the cap is 2"
    );
    drop(idle);
    let got = read_until_closed(&mut third, Duration::from_secs(5))
        .await
        .unwrap();
    assert!(got.starts_with(b"HTTP/1.1 200"));
}

// -------------------------------------------------------------------------------------------------------
// (c, d) Queue admission and calibrations in use

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn queue_bound_is_exact_under_parallel_posts() {
    let (dir, st, r) = server(|c| {
        c.workers = 1;
        c.max_queued = 8;
    });
    let cal = import_demo(&r).await;
    let _paused = st.pause_workers().await.unwrap();
    let m = movie(1);
    let mut tasks = Vec::new();
    for _ in 0..32 {
        let (r, cal, m) = (r.clone(), cal.clone(), m.clone());
        tasks.push(tokio::spawn(async move {
            let req = post_form(
                "/v1/jobs",
                &[
                    ("calibration_id", None, cal.as_bytes()),
                    ("frames", Some("movie.tif"), &m),
                ],
            );
            call(&r, req).await
        }));
    }
    let mut accepted = 0;
    let mut refused = 0;
    for t in tasks {
        let rep = t.await.unwrap();
        match rep.status {
            StatusCode::ACCEPTED => accepted += 1,
            StatusCode::TOO_MANY_REQUESTS => {
                assert!(rep.headers.contains_key(header::RETRY_AFTER));
                refused += 1;
            }
            s => panic!("unexpected {s}: {}", rep.detail()),
        }
    }
    assert_eq!((accepted, refused), (8, 24));
    let uploads = std::fs::read_dir(dir.path().join("uploads"))
        .unwrap()
        .count();
    assert_eq!(uploads, 8);
    let tmp = std::fs::read_dir(dir.path().join("tmp")).unwrap().count();
    assert_eq!(tmp, 0, "refused uploads left files behind");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn deleting_a_calibration_in_use_conflicts() {
    let (_d, st, r) = server(|c| c.workers = 1);
    let cal = import_demo(&r).await;
    let paused = st.pause_workers().await.unwrap();
    let m = movie(1);
    let req = post_form(
        "/v1/jobs",
        &[
            ("calibration_id", None, cal.as_bytes()),
            ("frames", Some("movie.tif"), &m),
        ],
    );
    let rep = call(&r, req).await;
    assert_eq!(rep.status, StatusCode::ACCEPTED, "{}", rep.detail());
    let job = rep.json()["id"].as_str().unwrap().to_string();
    let del = || {
        Request::delete(format!("/v1/calibrations/{cal}"))
            .body(Body::empty())
            .unwrap()
    };
    let rep = call(&r, del()).await;
    assert_eq!(rep.status, StatusCode::CONFLICT);
    assert!(rep.detail().contains("used by 1"), "{}", rep.detail());
    // Cancel the queued job: the calibration is free again.
    let rep = call(
        &r,
        Request::delete(format!("/v1/jobs/{job}"))
            .body(Body::empty())
            .unwrap(),
    )
    .await;
    assert_eq!(rep.status, StatusCode::ACCEPTED);
    drop(paused);
    assert_eq!(call(&r, del()).await.status, StatusCode::NO_CONTENT);
    assert_eq!(
        call(&r, get(&format!("/v1/calibrations/{cal}")))
            .await
            .status,
        StatusCode::NOT_FOUND
    );
}

// -------------------------------------------------------------------------------------------------------
// (e) Decompression bombs

#[test]
fn batch_pages_are_checked_against_the_calibration_before_decoding() {
    let limits = BatchLimits {
        read: ckm::io::tiff::ReadLimits::default(),
        frame_size: Some((FRAME_W, FRAME_H)),
        max_decoded_bytes: 1 << 30,
    };
    // A first page declaring 8192 × 8192 px (256 MiB as f32) in a file of a few hundred bytes.
    let bomb = declared_tiff(&[(8192, 8192, vec![0u8; 64])]);
    assert!(bomb.len() < 1024);
    let e = decode_frame_batch("image/tiff", None, None, None, &bomb, limits).unwrap_err();
    assert_eq!(e.status(), StatusCode::UNPROCESSABLE_ENTITY);
    assert!(
        e.to_string().contains("8192×8192") && e.to_string().contains("256×128"),
        "{e}"
    );
    // A good first page followed by a huge one: refused from the second page's header.
    let good = vec![0u8; FRAME_W * FRAME_H * 2];
    let two = declared_tiff(&[
        (FRAME_W as u32, FRAME_H as u32, good.clone()),
        (8192, 8192, vec![0u8; 64]),
    ]);
    let e = decode_frame_batch("image/tiff", None, None, None, &two, limits).unwrap_err();
    assert_eq!(e.status(), StatusCode::UNPROCESSABLE_ENTITY);
    assert!(e.to_string().contains("8192"), "{e}");
    // Raw frames of the wrong size are refused from the query alone.
    let e = decode_frame_batch(
        "application/octet-stream",
        Some("8192"),
        Some("8192"),
        None,
        &[0u8, 0],
        limits,
    )
    .unwrap_err();
    assert_eq!(e.status(), StatusCode::UNPROCESSABLE_ENTITY);
    assert!(e.to_string().contains("256×128"), "{e}");
}

#[test]
fn batch_decoded_bytes_are_budgeted() {
    let frame_bytes = FRAME_W * FRAME_H * 4;
    let limits = BatchLimits {
        read: ckm::io::tiff::ReadLimits::default(),
        frame_size: Some((FRAME_W, FRAME_H)),
        max_decoded_bytes: 3 * frame_bytes,
    };
    // Exactly at the budget: accepted, values intact.
    let ok = decode_frame_batch("image/tiff", None, None, None, &movie(3), limits).unwrap();
    assert_eq!(ok.len(), 3);
    assert_eq!(ok[2][[5, 7]], 102.0);
    // One frame over: 413, for TIFF and raw bodies alike.
    let e = decode_frame_batch("image/tiff", None, None, None, &movie(4), limits).unwrap_err();
    assert_eq!(e.status(), StatusCode::PAYLOAD_TOO_LARGE);
    let raw = vec![1u8; 4 * FRAME_W * FRAME_H * 2];
    let (w, h) = (FRAME_W.to_string(), FRAME_H.to_string());
    let e = decode_frame_batch(
        "application/octet-stream",
        Some(&w),
        Some(&h),
        None,
        &raw,
        limits,
    )
    .unwrap_err();
    assert_eq!(e.status(), StatusCode::PAYLOAD_TOO_LARGE);
    let three = decode_frame_batch(
        "application/octet-stream",
        Some(&w),
        Some(&h),
        None,
        &raw[..3 * FRAME_W * FRAME_H * 2],
        limits,
    )
    .unwrap();
    assert_eq!(three[1][[0, 0]], 257.0);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn session_bomb_is_refused() {
    let (_d, _st, r) = server(|_| {});
    let (_, sid) = open_demo_session(&r).await;
    let pages: Vec<(u32, u32, Vec<u8>)> = (0..20).map(|_| (8192, 8192, vec![0u8; 64])).collect();
    let req = Request::post(format!("/v1/sessions/{sid}/frames"))
        .header(header::CONTENT_TYPE, "image/tiff")
        .body(Body::from(declared_tiff(&pages)))
        .unwrap();
    let rep = call(&r, req).await;
    assert_eq!(rep.status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(rep.detail().contains("256×128"), "{}", rep.detail());
    // The session still works.
    let req = Request::post(format!("/v1/sessions/{sid}/frames"))
        .header(header::CONTENT_TYPE, "image/tiff")
        .body(Body::from(movie(2)))
        .unwrap();
    let rep = call(&r, req).await;
    assert_eq!(rep.status, StatusCode::OK, "{}", rep.detail());
    assert_eq!(rep.json()["metadata"]["frames"], 2, "{}", rep.json());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn depthmap_frame_larger_than_the_calibration_is_refused_undecoded() {
    let (_d, _st, r) = server(|_| {});
    let cal = import_demo(&r).await;
    let bomb = declared_tiff(&[(8192, 8192, vec![0u8; 64])]);
    let req = post_form(
        "/v1/depthmaps",
        &[
            ("calibration_id", None, cal.as_bytes()),
            ("frame", Some("frame.tif"), &bomb),
        ],
    );
    let rep = call(&r, req).await;
    assert_eq!(
        rep.status,
        StatusCode::UNPROCESSABLE_ENTITY,
        "{}",
        rep.detail()
    );
    assert!(rep.detail().contains("8192"), "{}", rep.detail());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn calibration_stack_over_the_decoded_budget_is_413() {
    let (dir, _st, r) = server(|c| c.max_decoded_bytes = 4 << 20);
    // Five planes declaring 2048 × 2048 px: 80 MiB decoded, from a file of a few KiB.
    let pages: Vec<(u32, u32, Vec<u8>)> = (0..5).map(|_| (2048, 2048, vec![0u8; 64])).collect();
    let stack = declared_tiff(&pages);
    let req = post_form(
        "/v1/calibrations",
        &[
            ("stack", Some("stack.tif"), &stack),
            ("z_start_nm", None, b"-1000"),
            ("z_step_nm", None, b"500"),
        ],
    );
    let rep = call(&r, req).await;
    assert_eq!(
        rep.status,
        StatusCode::PAYLOAD_TOO_LARGE,
        "{}",
        rep.detail()
    );
    assert!(rep.detail().contains("80 MiB"), "{}", rep.detail());
    assert_eq!(
        std::fs::read_dir(dir.path().join("uploads"))
            .unwrap()
            .count(),
        0
    );
    assert_eq!(
        std::fs::read_dir(dir.path().join("tmp")).unwrap().count(),
        0
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn gzip_import_bomb_is_bounded() {
    let budget = 8usize << 20;
    let (dir, _st, r) = server(|c| c.max_decoded_bytes = budget);
    // A gzip'ed tar whose profile.json holds 64 MiB of zeros: about 64 KiB on the wire.
    let declared = 64u64 << 20;
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::best());
    let mut h = tar::Header::new_gnu();
    h.set_path("profile.json").unwrap();
    h.set_size(declared);
    h.set_mode(0o644);
    h.set_entry_type(tar::EntryType::Regular);
    h.set_cksum();
    gz.write_all(h.as_bytes()).unwrap();
    let zeros = vec![0u8; 1 << 20];
    for _ in 0..(declared >> 20) {
        gz.write_all(&zeros).unwrap();
    }
    gz.write_all(&[0u8; 1024]).unwrap();
    let body = gz.finish().unwrap();
    assert!(body.len() < 1 << 20);
    let req = Request::post("/v1/calibrations:import")
        .header(header::CONTENT_TYPE, "application/gzip")
        .body(Body::from(body))
        .unwrap();
    let rep = call(&r, req).await;
    assert_eq!(
        rep.status,
        StatusCode::PAYLOAD_TOO_LARGE,
        "{}",
        rep.detail()
    );
    // Refused from the entry's header: nothing was unpacked, nothing is left.
    assert_eq!(
        std::fs::read_dir(dir.path().join("tmp")).unwrap().count(),
        0
    );
    assert_eq!(
        std::fs::read_dir(dir.path().join("calibrations"))
            .unwrap()
            .count(),
        0
    );
}

// -------------------------------------------------------------------------------------------------------
// (f) Sessions: cap, idle expiry, uploads in flight

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sessions_are_capped_and_expire_when_idle() {
    let (_d, _st, r) = server(|c| {
        c.max_sessions = 2;
        c.session_idle = Duration::from_millis(300);
    });
    let cal = import_demo(&r).await;
    let open = || post_json("/v1/sessions", &json!({ "calibration_id": cal }));
    let first = call(&r, open()).await;
    assert_eq!(first.status, StatusCode::CREATED);
    let first = first.json()["id"].as_str().unwrap().to_string();
    assert_eq!(call(&r, open()).await.status, StatusCode::CREATED);
    let rep = call(&r, open()).await;
    assert_eq!(rep.status, StatusCode::TOO_MANY_REQUESTS);
    assert!(rep.headers.contains_key(header::RETRY_AFTER));
    tokio::time::sleep(Duration::from_millis(700)).await;
    // Both idle sessions are closed (their tables kept as jobs), which frees their places.
    assert_eq!(call(&r, open()).await.status, StatusCode::CREATED);
    let s = call(&r, get(&format!("/v1/sessions/{first}"))).await.json();
    assert_eq!(s["state"], "closed", "{s}");
    let job = s["job_id"].as_str().unwrap();
    let j = call(&r, get(&format!("/v1/jobs/{job}"))).await.json();
    assert_eq!(j["state"], "done", "{j}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn session_uploads_in_flight_are_capped() {
    let (_d, _st, r) = server(|c| c.max_session_uploads = 1);
    let (_, sid) = open_demo_session(&r).await;
    let uri = format!("/v1/sessions/{sid}/frames");
    // A batch whose body is still arriving holds the only place. The body is read only once the batch is
    // admitted, so its first poll says that the place is taken.
    let (tx, rx) = tokio::sync::mpsc::channel::<Result<Bytes, std::io::Error>>(4);
    let (polled_tx, polled_rx) = tokio::sync::oneshot::channel::<()>();
    let stream =
        futures_util::stream::unfold((rx, Some(polled_tx)), |(mut rx, mut polled)| async move {
            if let Some(p) = polled.take() {
                let _ = p.send(());
            }
            rx.recv().await.map(|item| (item, (rx, polled)))
        });
    let slow = Request::post(&uri)
        .header(header::CONTENT_TYPE, "image/tiff")
        .body(Body::from_stream(stream))
        .unwrap();
    let (r2, m) = (r.clone(), movie(1));
    let pending = tokio::spawn(async move { call(&r2, slow).await });
    tx.send(Ok(Bytes::copy_from_slice(&m[..100])))
        .await
        .unwrap();
    tokio::time::timeout(Duration::from_secs(10), polled_rx)
        .await
        .expect("the first batch was never admitted")
        .unwrap();
    let other = || {
        Request::post(&uri)
            .header(header::CONTENT_TYPE, "image/tiff")
            .body(Body::from(movie(1)))
            .unwrap()
    };
    let refused = call(&r, other()).await;
    assert_eq!(refused.status, StatusCode::TOO_MANY_REQUESTS);
    assert_eq!(refused.headers[header::RETRY_AFTER], "1");
    tx.send(Ok(Bytes::copy_from_slice(&m[100..])))
        .await
        .unwrap();
    drop(tx);
    assert_eq!(pending.await.unwrap().status, StatusCode::OK);
    assert_eq!(call(&r, other()).await.status, StatusCode::OK);
}

// -------------------------------------------------------------------------------------------------------
// (g) Small things

#[tokio::test]
async fn ids_must_be_canonical() {
    let (_d, _st, r) = server(|_| {});
    let u = "0b7e7c52-3f1a-4d2e-9c7b-1a2b3c4d5e6f";
    assert_eq!(
        call(&r, get(&format!("/v1/jobs/{u}"))).await.status,
        StatusCode::NOT_FOUND
    );
    for bad in [
        u.to_ascii_uppercase(),
        u.replace('-', ""),
        format!("%7B{u}%7D"),
        format!("urn:uuid:{u}"),
    ] {
        let rep = call(&r, get(&format!("/v1/jobs/{bad}"))).await;
        assert_eq!(rep.status, StatusCode::BAD_REQUEST, "{bad}");
    }
    let rep = call(
        &r,
        post_json(
            "/v1/sessions",
            &json!({ "calibration_id": u.to_ascii_uppercase() }),
        ),
    )
    .await;
    assert_eq!(rep.status, StatusCode::BAD_REQUEST);
}

#[tokio::test]
async fn range_errors_are_422_and_name_api_fields() {
    let (_d, _st, r) = server(|_| {});
    let u = "0b7e7c52-3f1a-4d2e-9c7b-1a2b3c4d5e6f";
    let nsr = |v: &'static str| {
        post_form(
            "/v1/depthmaps",
            &[
                ("calibration_id", None, u.as_bytes()),
                ("nsr", None, v.as_bytes()),
            ],
        )
    };
    assert_eq!(
        call(&r, nsr("-1")).await.status,
        StatusCode::UNPROCESSABLE_ENTITY
    );
    assert_eq!(call(&r, nsr("abc")).await.status, StatusCode::BAD_REQUEST);
    let rep = call(
        &r,
        post_json(
            "/v1/sessions",
            &json!({"calibration_id": u, "options": {"threshold_sigma": -1.0}}),
        ),
    )
    .await;
    assert_eq!(rep.status, StatusCode::UNPROCESSABLE_ENTITY);
    assert!(
        rep.detail().contains("threshold_sigma") && !rep.detail().contains("--"),
        "{}",
        rep.detail()
    );
}

#[tokio::test]
async fn binary_tar_errors_are_printable() {
    let (_d, _st, r) = server(|_| {});
    let mut h = tar::Header::new_old();
    let name = [0x01u8, 0x1b, b'[', b'2', b'J', 0xff, b'x'];
    h.as_old_mut().name[..name.len()].copy_from_slice(&name);
    h.set_size(4);
    h.set_mode(0o644);
    h.set_entry_type(tar::EntryType::Regular);
    h.set_cksum();
    let mut b = tar::Builder::new(Vec::new());
    b.append(&h, &b"abcd"[..]).unwrap();
    let req = Request::post("/v1/calibrations:import")
        .header(header::CONTENT_TYPE, "application/x-tar")
        .body(Body::from(b.into_inner().unwrap()))
        .unwrap();
    let rep = call(&r, req).await;
    assert_eq!(rep.status, StatusCode::UNPROCESSABLE_ENTITY);
    let d = rep.detail();
    assert!(
        d.chars().all(|c| !c.is_control() && c != '\u{fffd}'),
        "{d:?}"
    );
}

#[cfg(unix)]
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn session_results_share_one_mode_and_plots_survive_cache_failures() {
    use std::os::unix::fs::PermissionsExt;
    let (dir, _st, r) = server(|_| {});
    let (cal, sid) = open_demo_session(&r).await;
    let rep = call(
        &r,
        Request::delete(format!("/v1/sessions/{sid}"))
            .body(Body::empty())
            .unwrap(),
    )
    .await;
    assert_eq!(rep.status, StatusCode::OK);
    let job = rep.json()["job_id"].as_str().unwrap().to_string();
    let mode = |ext: &str| {
        std::fs::metadata(dir.path().join("results").join(format!("{job}{ext}")))
            .unwrap()
            .permissions()
            .mode()
            & 0o777
    };
    assert_eq!(mode(".csv"), mode(".json"));
    assert_eq!(mode(".csv"), 0o644);
    // A file where the plot cache directory should be: the figure is served anyway.
    std::fs::write(
        dir.path().join("calibrations").join(&cal).join("plots"),
        b"not a directory",
    )
    .unwrap();
    let rep = call(
        &r,
        get(&format!("/v1/calibrations/{cal}/plots/disparity_vs_z.png")),
    )
    .await;
    assert_eq!(rep.status, StatusCode::OK, "{}", rep.detail());
    assert!(rep.body.starts_with(b"\x89PNG"));
}

#[test]
fn cli_errors_name_the_address_and_the_path() {
    let bin = env!("CARGO_BIN_EXE_ckm");
    let dir = tempfile::tempdir().unwrap();
    // The port is taken: the error names the address and what to do.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let out = std::process::Command::new(bin)
        .args(["serve", "--addr", &addr, "--data"])
        .arg(dir.path().join("data"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("cannot listen on {addr}")) && err.contains("another address"),
        "{err}"
    );
    // --out below a file: the error names the file in the way.
    let movie_path = dir.path().join("movie.tif");
    std::fs::write(&movie_path, movie(1)).unwrap();
    let afile = dir.path().join("afile");
    std::fs::write(&afile, b"x").unwrap();
    let out = std::process::Command::new(bin)
        .arg("localize")
        .arg(&movie_path)
        .arg("--calibration")
        .arg(demo_dir())
        .arg("--out")
        .arg(afile.join("l.csv"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains(&format!("{} is a file, not a directory", afile.display())),
        "{err}"
    );
}
