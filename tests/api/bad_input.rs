//! Bad requests get the documented 4xx problem and leave the server serving; a bad first field is
//! answered after the whole body, on a connection that stays usable.

use std::time::Duration;

use reqwest::blocking::multipart;
use serde_json::Value;

use crate::fixtures::{fixtures, uuid_like};
use crate::server::{assert_problem, calibrate, client, Server};
use crate::wire::{raw_request_headers_only, read_response};

#[test]
fn bad_input_corpus_gets_documented_4xx_problems_and_the_server_survives() {
    let f = fixtures();
    let s = Server::start(&["--workers", "2", "--max-frame-px", "1024"]);
    let c = client();
    let cal = calibrate(&s, &c);
    let stack = f.stack.clone();
    let movie = f.movie.clone();
    let truncated = movie[..movie.len() / 2].to_vec();
    let mut corrupt = movie.clone();
    for b in corrupt.iter_mut().skip(4).take(64) {
        *b = 0xff;
    }
    let small =
        ckm::io::tiff::to_bytes_u16(&vec![ndarray::Array2::<u16>::zeros((64, 64)); 3]).unwrap();
    let wide = ckm::io::tiff::to_bytes_u16(&[ndarray::Array2::<u16>::zeros((8, 2048))]).unwrap();
    let part = |b: &[u8]| multipart::Part::bytes(b.to_vec()).file_name("x.tif");
    let cal_form = |stack: &[u8]| {
        multipart::Form::new()
            .part("stack", part(stack))
            .text("z_start_nm", "-6000")
            .text("z_step_nm", "200")
    };
    let jf = |frames: &[u8]| {
        multipart::Form::new()
            .text("calibration_id", cal.clone())
            .part("frames", part(frames))
    };
    let post_cal = |form: multipart::Form| {
        c.post(s.url("/v1/calibrations"))
            .multipart(form)
            .send()
            .unwrap()
    };
    let post_job =
        |form: multipart::Form| c.post(s.url("/v1/jobs")).multipart(form).send().unwrap();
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
    let frames_url = s.url(&format!("/v1/sessions/{sid}/frames"));
    let raw = |q: &str, body: Vec<u8>| {
        c.post(format!("{frames_url}{q}"))
            .header("content-type", "application/octet-stream")
            .body(body)
            .send()
            .unwrap()
    };
    let unknown = uuid_like();
    let mut n = 0;
    let mut case = |r: reqwest::blocking::Response, status: u16, name: &str| {
        assert_problem(r, status, name);
        n += 1;
        // The server keeps answering.
        assert_eq!(
            c.get(s.url("/healthz")).send().unwrap().status(),
            200,
            "after {name}"
        );
    };

    // Calibrations.
    case(post_cal(cal_form(&[])), 422, "zero-byte stack");
    case(post_cal(cal_form(b"GIF89a not a tiff")), 422, "not a TIFF");
    case(
        post_cal(cal_form(&stack[..stack.len() / 3])),
        422,
        "truncated stack",
    );
    case(post_cal(cal_form(&small)), 422, "stack with 3 planes");
    case(
        post_cal(
            multipart::Form::new()
                .text("z_start_nm", "0")
                .text("z_step_nm", "1"),
        ),
        400,
        "missing stack",
    );
    case(
        post_cal(
            multipart::Form::new()
                .part("stack", part(&stack))
                .text("z_step_nm", "1"),
        ),
        400,
        "missing z_start_nm",
    );
    case(
        post_cal(cal_form(&stack).text("setup", "{not json")),
        422,
        "malformed setup JSON",
    );
    case(
        post_cal(
            cal_form(&stack).text("setup", "{\"schema\":\"ckm-setup/1\",\"pixel_size_nm\":-1}"),
        ),
        422,
        "invalid setup",
    );
    case(
        post_cal(
            multipart::Form::new()
                .part("stack", part(&stack))
                .text("z_start_nm", "NaN")
                .text("z_step_nm", "200"),
        ),
        422,
        "NaN z_start_nm",
    );
    case(
        post_cal(
            multipart::Form::new()
                .part("stack", part(&stack))
                .text("z_start_nm", "0")
                .text("z_step_nm", "abc"),
        ),
        400,
        "non-numeric z_step_nm",
    );
    case(
        post_cal(
            multipart::Form::new()
                .part("stack", part(&stack))
                .text("z_start_nm", "0")
                .text("z_step_nm", "0"),
        ),
        422,
        "zero z step",
    );
    case(
        post_cal(cal_form(&stack).text("colour", "blue")),
        400,
        "unknown calibration field",
    );
    case(
        c.post(s.url("/v1/calibrations"))
            .header("content-type", "application/json")
            .body("{}")
            .send()
            .unwrap(),
        415,
        "calibration as JSON",
    );
    case(
        c.get(s.url(&format!("/v1/calibrations/{unknown}")))
            .send()
            .unwrap(),
        404,
        "unknown calibration id",
    );
    case(
        c.get(s.url("/v1/calibrations/..%2F..%2Fetc%2Fpasswd"))
            .send()
            .unwrap(),
        400,
        "path-like calibration id",
    );
    case(
        c.delete(s.url("/v1/calibrations/not-a-uuid"))
            .send()
            .unwrap(),
        400,
        "malformed calibration id",
    );

    // Jobs.
    case(post_job(jf(&[])), 422, "zero-byte movie");
    case(post_job(jf(&truncated)), 422, "truncated movie");
    case(post_job(jf(&corrupt)), 422, "corrupt movie header");
    case(post_job(jf(&small)), 422, "frame size mismatch");
    case(post_job(jf(&wide)), 422, "frame wider than --max-frame-px");
    case(
        post_job(multipart::Form::new().part("frames", part(&movie))),
        400,
        "missing calibration_id",
    );
    case(
        post_job(multipart::Form::new().text("calibration_id", cal.clone())),
        400,
        "missing frames",
    );
    case(
        post_job(
            multipart::Form::new()
                .text("calibration_id", unknown.clone())
                .part("frames", part(&movie)),
        ),
        404,
        "unknown calibration id in job",
    );
    case(
        post_job(
            multipart::Form::new()
                .text("calibration_id", "../../etc")
                .part("frames", part(&movie)),
        ),
        400,
        "path-like calibration id in job",
    );
    case(
        post_job(jf(&movie).text("threshold_sigma", "NaN")),
        422,
        "NaN threshold_sigma",
    );
    case(
        post_job(jf(&movie).text("threshold_sigma", "-3")),
        422,
        "negative threshold_sigma",
    );
    case(
        post_job(jf(&movie).text("pair_max_px", "inf")),
        422,
        "infinite pair_max_px",
    );
    case(
        post_job(jf(&movie).text("lateral", "sideways")),
        400,
        "unknown lateral mode",
    );
    case(
        post_job(jf(&movie).text("joint_detection", "maybe")),
        400,
        "non-boolean joint_detection",
    );
    case(
        post_job(jf(&movie).text("residual_detection", "often")),
        400,
        "non-boolean residual_detection",
    );
    case(
        post_job(jf(&movie).text("frame_range", "5:2")),
        400,
        "reversed frame range",
    );
    case(
        post_job(jf(&movie).text("frame_range", "50:60")),
        422,
        "frame range past the end",
    );
    case(
        post_job(jf(&movie).text("z_relative_to_focus", "maybe")),
        400,
        "bad boolean",
    );
    case(
        c.post(s.url("/v1/jobs"))
            .header("content-type", "text/plain")
            .body("hello")
            .send()
            .unwrap(),
        415,
        "job as text/plain",
    );
    case(
        c.post(s.url("/v1/jobs"))
            .header("content-type", "multipart/form-data; boundary=XYZ")
            .body("--XYZ\r\nContent-Disposition: form-data; name=\"frames\"\r\n\r\nabc")
            .send()
            .unwrap(),
        400,
        "malformed multipart body",
    );
    case(
        c.get(s.url(&format!("/v1/jobs/{unknown}"))).send().unwrap(),
        404,
        "unknown job id",
    );
    case(
        c.get(s.url("/v1/jobs/..%2F..%2Fetc/localizations"))
            .send()
            .unwrap(),
        400,
        "path-like job id",
    );
    case(
        c.get(s.url("/v1/jobs/%2Fetc%2Fpasswd/render.png"))
            .send()
            .unwrap(),
        400,
        "absolute-path job id",
    );
    case(
        c.get(s.url(&format!("/v1/jobs/{unknown}/localizations?format=xml")))
            .send()
            .unwrap(),
        400,
        "unknown table format",
    );
    case(
        c.get(s.url(&format!("/v1/jobs/{unknown}/localizations?bogus=1")))
            .send()
            .unwrap(),
        400,
        "unknown query parameter",
    );

    // Sessions.
    case(
        c.post(s.url("/v1/sessions"))
            .header("content-type", "application/json")
            .body("{\"calibration_id\":")
            .send()
            .unwrap(),
        400,
        "truncated session JSON",
    );
    case(
        c.post(s.url("/v1/sessions"))
            .json(&serde_json::json!({"calibration_id": cal, "options": {"threshold_sigma": -1}}))
            .send()
            .unwrap(),
        422,
        "invalid session option",
    );
    case(
        c.post(s.url("/v1/sessions"))
            .json(&serde_json::json!({"calibration_id": cal, "options": {"speed": 11}}))
            .send()
            .unwrap(),
        400,
        "unknown session option",
    );
    case(
        c.post(s.url("/v1/sessions"))
            .header("content-type", "text/plain")
            .body("{}")
            .send()
            .unwrap(),
        415,
        "session as text/plain",
    );
    case(
        c.post(s.url("/v1/sessions"))
            .json(&serde_json::json!({"calibration_id": unknown}))
            .send()
            .unwrap(),
        404,
        "session with unknown calibration",
    );
    case(
        raw("?width=256&height=128&count=2", vec![0u8; 256 * 128 * 2]),
        422,
        "raw count mismatch",
    );
    case(
        raw("?width=256&height=128", vec![0u8; 1000]),
        422,
        "raw length not a whole frame",
    );
    case(
        raw("?width=128&height=128", vec![0u8; 128 * 128 * 2]),
        422,
        "raw frame size mismatch",
    );
    case(
        raw("?width=0&height=128", vec![0u8; 10]),
        422,
        "raw zero width",
    );
    case(
        raw("?width=-5&height=128", vec![0u8; 10]),
        400,
        "raw negative width",
    );
    case(
        raw("", vec![0u8; 256 * 128 * 2]),
        400,
        "raw without width/height",
    );
    case(raw("?width=256&height=128", vec![]), 422, "raw empty body");
    case(
        c.post(&frames_url)
            .header("content-type", "image/tiff")
            .body(truncated.clone())
            .send()
            .unwrap(),
        422,
        "truncated TIFF batch",
    );
    case(
        c.post(&frames_url)
            .header("content-type", "image/tiff")
            .body(small.clone())
            .send()
            .unwrap(),
        422,
        "TIFF batch of the wrong frame size",
    );
    case(
        c.post(&frames_url)
            .header("content-type", "image/png")
            .body(vec![1, 2, 3])
            .send()
            .unwrap(),
        415,
        "frames as PNG",
    );
    case(
        c.post(s.url(&format!("/v1/sessions/{unknown}/frames")))
            .header("content-type", "image/tiff")
            .body(movie.clone())
            .send()
            .unwrap(),
        404,
        "frames to unknown session",
    );
    case(
        c.get(s.url("/v1/sessions/..%2F..%2Fetc")).send().unwrap(),
        400,
        "path-like session id",
    );

    // Routing.
    case(
        c.get(s.url("/v1/nothing")).send().unwrap(),
        404,
        "unknown route",
    );
    case(
        c.put(s.url("/v1/jobs")).send().unwrap(),
        405,
        "wrong method",
    );
    assert!(n >= 30, "only {n} cases");

    // The session still works after all the rejected batches.
    let ok: Value = c
        .post(&frames_url)
        .header("content-type", "image/tiff")
        .body(f.movie.clone())
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(ok["metadata"]["first_frame"], 0);
    assert_eq!(ok["metadata"]["frames"], 10);
    // No stray uploads were left behind by the rejected requests.
    assert_eq!(std::fs::read_dir(s.data.join("tmp")).unwrap().count(), 0);

    // Oversized uploads on a server with a 1 MiB limit: the server answers from the headers (as curl sees it
    // with `Expect: 100-continue`), without waiting for the body.
    let tiny = Server::start(&["--max-upload-mb", "1"]);
    for (path, ct) in [
        (
            "/v1/calibrations".to_string(),
            "multipart/form-data; boundary=XYZ",
        ),
        ("/v1/jobs".to_string(), "multipart/form-data; boundary=XYZ"),
        (
            format!("/v1/sessions/{unknown}/frames?width=8&height=8"),
            "application/octet-stream",
        ),
    ] {
        let (status, ct_resp, body) =
            raw_request_headers_only(tiny.port, &path, ct, 3 * 1024 * 1024 / 2);
        assert_eq!(status, 413, "{path}: {body}");
        assert_eq!(ct_resp, "application/problem+json");
        let v: Value = serde_json::from_str(&body).unwrap();
        assert_eq!(v["status"], 413);
    }
    assert_eq!(c.get(tiny.url("/healthz")).send().unwrap().status(), 200);
}

#[test]
fn a_bad_first_field_is_answered_after_the_whole_body_and_the_connection_stays_usable() {
    use std::io::Write;
    let s = Server::start(&[]);
    // A bad option first, then a 600 kB file field that the handler has no use for any more: the server must
    // still read it, answer 400, and keep the connection for the next request (a client that writes the
    // whole body before reading otherwise sees a reset; the Python client did once, under load).
    let cases = [
        ("/v1/depthmaps", "nsr", "sometimes", "frame", "nsr"),
        (
            "/v1/jobs",
            "threshold_sigma",
            "high",
            "frames",
            "threshold_sigma",
        ),
        (
            "/v1/calibrations",
            "z_step_nm",
            "fine",
            "stack",
            "z_step_nm",
        ),
    ];
    let mut sock = std::net::TcpStream::connect(("127.0.0.1", s.port)).unwrap();
    sock.set_read_timeout(Some(Duration::from_secs(30)))
        .unwrap();
    let file = vec![7u8; 600 * 1024];
    for (path, field, value, file_field, needle) in cases {
        let b = "ckmboundary7";
        let mut body = format!(
            "--{b}\r\nContent-Disposition: form-data; name=\"{field}\"\r\n\r\n{value}\r\n--{b}\r\n\
             Content-Disposition: form-data; name=\"{file_field}\"; filename=\"x.tif\"\r\n\
             Content-Type: image/tiff\r\n\r\n"
        )
        .into_bytes();
        body.extend_from_slice(&file);
        body.extend_from_slice(format!("\r\n--{b}--\r\n").as_bytes());
        write!(
            sock,
            "POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: multipart/form-data; boundary={b}\r\n\
             Content-Length: {}\r\n\r\n",
            body.len()
        )
        .unwrap();
        sock.write_all(&body).unwrap();
        let (status, text) =
            read_response(&mut sock).unwrap_or_else(|| panic!("{path}: no response"));
        assert_eq!(status, 400, "{path}: {text}");
        assert!(text.contains(needle), "{path}: {text}");
    }
    // The same connection still serves.
    write!(sock, "GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n").unwrap();
    let (status, _) = read_response(&mut sock).expect("the connection was closed");
    assert_eq!(status, 200);
}
