//! Requests written by hand on a TCP socket, for what an HTTP client library hides: a request that sends
//! only its head, one that stalls, reading several responses from one keep-alive connection, a slow body.

use std::io::Read;
use std::time::{Duration, Instant};

/// Send only the request line and headers (with `Content-Length: len`), then read the response:
/// (status, content type, body).
pub(crate) fn raw_request_headers_only(
    port: u16,
    path: &str,
    ct: &str,
    len: usize,
) -> (u16, String, String) {
    use std::io::Write;
    let mut sock = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(10)))
        .unwrap();
    write!(
        sock,
        "POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {ct}\r\nContent-Length: {len}\r\n\
         Expect: 100-continue\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut resp = String::new();
    let _ = sock.read_to_string(&mut resp);
    let (head, body) = resp.split_once("\r\n\r\n").unwrap_or((&resp, ""));
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    let ct = head
        .lines()
        .find_map(|l| {
            l.to_ascii_lowercase()
                .strip_prefix("content-type:")
                .map(|v| v.trim().to_string())
        })
        .unwrap_or_default();
    (status, ct, body.to_string())
}

/// Send the head of a POST (declaring `len` body bytes) and `sent` body bytes, then stall; returns the
/// status line's code and the seconds until the response.
pub(crate) fn stalled_post(port: u16, path: &str, ct: &str, len: usize, sent: &[u8]) -> (u16, f64) {
    use std::io::Write;
    let mut sock = std::net::TcpStream::connect(("127.0.0.1", port)).unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(20)))
        .unwrap();
    write!(
        sock,
        "POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {ct}\r\nContent-Length: {len}\r\n\r\n"
    )
    .unwrap();
    sock.write_all(sent).unwrap();
    let t0 = Instant::now();
    let mut buf = [0u8; 512];
    let n = sock.read(&mut buf).unwrap_or(0);
    let head = String::from_utf8_lossy(&buf[..n]).to_string();
    let status = head
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(0);
    (status, t0.elapsed().as_secs_f64())
}

/// Read one HTTP/1.1 response (status, body) from a keep-alive socket: the head, then `Content-Length` bytes.
pub(crate) fn read_response(sock: &mut std::net::TcpStream) -> Option<(u16, String)> {
    let mut buf = Vec::new();
    let mut byte = [0u8; 1];
    while !buf.ends_with(b"\r\n\r\n") {
        if sock.read(&mut byte).ok()? == 0 {
            return None;
        }
        buf.push(byte[0]);
    }
    let head = String::from_utf8_lossy(&buf).to_string();
    let status = head.split_whitespace().nth(1)?.parse().ok()?;
    let len: usize = head
        .lines()
        .find_map(|l| {
            l.to_ascii_lowercase()
                .strip_prefix("content-length:")
                .and_then(|v| v.trim().parse().ok())
        })
        .unwrap_or(0);
    let mut body = vec![0u8; len];
    sock.read_exact(&mut body).ok()?;
    Some((status, String::from_utf8_lossy(&body).to_string()))
}

/// A blocking reader that yields `pieces` with a pause before each (a slow client).
pub(crate) fn futures_free_body(
    pieces: Vec<Vec<u8>>,
    pause: Duration,
) -> impl Read + Send + 'static {
    struct Slow {
        pieces: std::collections::VecDeque<Vec<u8>>,
        cur: std::io::Cursor<Vec<u8>>,
        pause: Duration,
    }
    impl Read for Slow {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            loop {
                let n = self.cur.read(buf)?;
                if n > 0 {
                    return Ok(n);
                }
                match self.pieces.pop_front() {
                    Some(p) => {
                        std::thread::sleep(self.pause);
                        self.cur = std::io::Cursor::new(p);
                    }
                    None => return Ok(0),
                }
            }
        }
    }
    Slow {
        pieces: pieces.into(),
        cur: std::io::Cursor::new(Vec::new()),
        pause,
    }
}
