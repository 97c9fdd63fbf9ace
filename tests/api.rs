//! End-to-end tests of `ckm serve`: the real binary on a loopback port with a temporary data directory,
//! driven over HTTP with tiny simulated data; results compared row for row with `ckm localize`.

use std::io::Read;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use ckm::instrument::setup::Setup;
use ckm::instrument::simulate::{simulate_calibration, simulate_movie, CalibrationSim, MovieSim};
use reqwest::blocking::{multipart, Client};
use serde_json::Value;

const BIN: &str = env!("CARGO_BIN_EXE_ckm");

/// Simulated inputs, written once per test process.
struct Fixtures {
    dir: tempfile::TempDir,
    stack: Vec<u8>,
    movie: Vec<u8>,
    movie_frames: Vec<ndarray::Array2<u16>>,
    setup_json: String,
}

impl Fixtures {
    fn stack_path(&self) -> PathBuf {
        self.dir.path().join("stack.tif")
    }
    fn movie_path(&self) -> PathBuf {
        self.dir.path().join("movie.tif")
    }
}

fn fixtures() -> &'static Fixtures {
    static F: OnceLock<Fixtures> = OnceLock::new();
    F.get_or_init(|| {
        let setup = Setup::demo();
        let cal = simulate_calibration(
            &setup,
            &CalibrationSim {
                channel_px: (128, 128),
                beads: 8,
                min_separation_px: 40.0,
                margin_px: 24.0,
                z_start_nm: -6000.0,
                z_step_nm: 200.0,
                z_count: 61,
                photons: 1e6,
                ..Default::default()
            },
            None,
            &|_| {},
        )
        .unwrap();
        let movie = simulate_movie(
            &setup,
            &MovieSim {
                channel_px: (128, 128),
                frames: 10,
                density_per_um2: 0.003,
                margin_px: 20.0,
                z_min_nm: -5000.0,
                z_max_nm: 5000.0,
                ..Default::default()
            },
            None,
            &|_| {},
        )
        .unwrap();
        let dir = tempfile::tempdir().unwrap();
        let stack = ckm::io::tiff::to_bytes_u16(&cal.frames).unwrap();
        let movie_bytes = ckm::io::tiff::to_bytes_u16(&movie.frames).unwrap();
        let setup_json = serde_json::to_string_pretty(&setup).unwrap();
        std::fs::write(dir.path().join("stack.tif"), &stack).unwrap();
        std::fs::write(dir.path().join("movie.tif"), &movie_bytes).unwrap();
        std::fs::write(dir.path().join("setup.json"), &setup_json).unwrap();
        Fixtures {
            dir,
            stack,
            movie: movie_bytes,
            movie_frames: movie.frames,
            setup_json,
        }
    })
}

/// A running `ckm serve` child process (killed on drop).
struct Server {
    child: Option<Child>,
    base: String,
    data: PathBuf,
    _keep: Option<tempfile::TempDir>,
    args: Vec<String>,
    port: u16,
}

fn free_port() -> u16 {
    TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

impl Server {
    fn start(extra: &[&str]) -> Server {
        let tmp = tempfile::tempdir().unwrap();
        let data = tmp.path().join("data");
        Self::start_on(data, Some(tmp), extra, free_port())
    }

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

    fn url(&self, p: &str) -> String {
        format!("{}{p}", self.base)
    }

    /// kill -9 and restart on the same data directory and port.
    fn crash_and_restart(mut self) -> Server {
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

fn client() -> Client {
    Client::builder()
        .timeout(Duration::from_secs(120))
        .build()
        .unwrap()
}

fn calibration_form(f: &Fixtures) -> multipart::Form {
    multipart::Form::new()
        .part(
            "stack",
            multipart::Part::bytes(f.stack.clone()).file_name("stack.tif"),
        )
        .text("setup", f.setup_json.clone())
        .text("z_start_nm", "-6000")
        .text("z_step_nm", "200")
}

fn job_form(f: &Fixtures, cal: &str) -> multipart::Form {
    multipart::Form::new()
        .text("calibration_id", cal.to_string())
        .part(
            "frames",
            multipart::Part::bytes(f.movie.clone()).file_name("movie.tif"),
        )
}

/// Poll `url` until `state` is terminal; returns the final JSON.
fn wait_done(c: &Client, url: &str) -> Value {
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

fn calibrate(s: &Server, c: &Client) -> String {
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

fn run_cli(args: &[&str]) {
    let out = Command::new(BIN).args(args).output().unwrap();
    assert!(
        out.status.success(),
        "ckm {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn json_rows(v: &Value) -> Vec<Vec<f64>> {
    v["rows"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| {
            r.as_array()
                .unwrap()
                .iter()
                .map(|x| x.as_f64().unwrap_or(f64::NAN))
                .collect()
        })
        .collect()
}

fn same_rows(a: &[Vec<f64>], b: &[Vec<f64>]) -> bool {
    a.len() == b.len()
        && a.iter().zip(b).all(|(x, y)| {
            x.len() == y.len()
                && x.iter()
                    .zip(y)
                    .all(|(p, q)| p == q || (p.is_nan() && q.is_nan()))
        })
}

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

fn assert_problem(r: reqwest::blocking::Response, status: u16, case: &str) {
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

/// Send only the request line and headers (with `Content-Length: len`), then read the response:
/// (status, content type, body).
fn raw_request_headers_only(port: u16, path: &str, ct: &str, len: usize) -> (u16, String, String) {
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

fn uuid_like() -> String {
    "0b7e7c52-3f1a-4d2e-9c7b-1a2b3c4d5e6f".to_string()
}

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
#[ignore = "load test: 20 concurrent clients (slow on 2 cores)"]
fn twenty_concurrent_clients_each_run_a_job_and_a_session() {
    let f = fixtures();
    let s = Server::start(&["--workers", "2", "--max-queued", "64"]);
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

/// Every route of the router is in `api/openapi.yaml` and vice versa (line scan of `paths:`).
#[test]
fn openapi_lists_exactly_the_routes_of_the_router() {
    let text =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("api/openapi.yaml"))
            .unwrap();
    let mut in_paths = false;
    let mut path = String::new();
    let mut spec = std::collections::BTreeSet::new();
    for line in text.lines() {
        if !line.starts_with(' ') && !line.trim().is_empty() {
            in_paths = line.trim_end() == "paths:";
            continue;
        }
        if !in_paths {
            continue;
        }
        if let Some(p) = line
            .strip_prefix("  /")
            .or_else(|| line.strip_prefix("  '/"))
        {
            // Paths with a ':' are quoted: `'/v1/calibrations:import':`.
            let p = p.trim_end().strip_suffix(':').unwrap_or(p);
            path = format!("/{}", p.trim_end_matches('\''));
        } else if let Some(m) = line.strip_prefix("    ") {
            let m = m.trim_end().trim_end_matches(':');
            if ["get", "post", "put", "delete", "patch"].contains(&m) {
                spec.insert((m.to_uppercase(), path.clone()));
            }
        }
    }
    let routes: std::collections::BTreeSet<(String, String)> = ckm::service::ROUTES
        .iter()
        .map(|(m, p)| (m.to_string(), p.to_string()))
        .collect();
    assert_eq!(spec, routes);
}

// ---------------------------------------------------------------------------------------------------------
// Profile import, calibration plots, request timeouts

const DEMO_FILES: [&str; 7] = [
    "profile.json",
    "psf_focus_1.tif",
    "psf_focus_2.tif",
    "psf_stack_1.tif",
    "psf_stack_2.tif",
    "plane_maps.json",
    "fiducials.csv",
];

fn demo_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/demo")
}

/// The demo profile's files as (name, bytes).
fn demo_files() -> Vec<(String, Vec<u8>)> {
    DEMO_FILES
        .iter()
        .map(|n| (n.to_string(), std::fs::read(demo_dir().join(n)).unwrap()))
        .collect()
}

/// A tar of regular files; names are written into the header verbatim (so unsafe names can be tested).
fn raw_tar(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
    let mut b = tar::Builder::new(Vec::new());
    for (name, data) in entries {
        let mut h = tar::Header::new_old();
        h.as_old_mut().name[..name.len()].copy_from_slice(name.as_bytes());
        h.set_size(data.len() as u64);
        h.set_mode(0o644);
        h.set_entry_type(tar::EntryType::Regular);
        h.set_cksum();
        b.append(&h, data.as_slice()).unwrap();
    }
    b.into_inner().unwrap()
}

fn with_prefix(prefix: &str, files: &[(String, Vec<u8>)]) -> Vec<(String, Vec<u8>)> {
    files
        .iter()
        .map(|(n, d)| (format!("{prefix}{n}"), d.clone()))
        .collect()
}

fn post_tar(c: &Client, s: &Server, ct: &str, body: Vec<u8>) -> reqwest::blocking::Response {
    c.post(s.url("/v1/calibrations:import"))
        .header("content-type", ct)
        .body(body)
        .send()
        .unwrap()
}

#[test]
fn profile_import_plots_and_unsafe_tarballs() {
    let f = fixtures();
    let s = Server::start(&["--workers", "2", "--max-upload-mb", "8"]);
    let c = client();
    let files = demo_files();
    let demo_summary = serde_json::to_value(
        ckm::profile::Profile::load_summary(&demo_dir())
            .unwrap()
            .summary,
    )
    .unwrap();

    // 1. A tarball with the files in a top-level directory (as `tar -C calib -cf - demo` makes).
    let mut b = tar::Builder::new(Vec::new());
    b.append_dir_all("demo", demo_dir()).unwrap();
    let tar_bytes = b.into_inner().unwrap();
    let r = post_tar(&c, &s, "application/x-tar", tar_bytes.clone());
    assert_eq!(r.status(), 201);
    let v: Value = r.json().unwrap();
    assert_eq!(v["state"], "done");
    assert_eq!(v["summary"], demo_summary);
    let cal = v["id"].as_str().unwrap().to_string();
    let row: Value = c
        .get(s.url(&format!("/v1/calibrations/{cal}")))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(row["state"], "done", "{row}");
    assert_eq!(row["summary"], demo_summary);
    // The files in place are byte-identical to the uploaded ones.
    for (n, d) in &files {
        let got = std::fs::read(s.data.join("calibrations").join(&cal).join(n)).unwrap();
        assert!(got == *d, "{n} differs after import");
    }

    // 2. gzip-compressed, files at the top level.
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
    std::io::Write::write_all(&mut gz, &raw_tar(&files)).unwrap();
    let r = post_tar(&c, &s, "application/gzip", gz.finish().unwrap());
    assert_eq!(r.status(), 201);

    // 3. Multipart, one file field per profile file.
    let mut form = multipart::Form::new();
    for (n, d) in &files {
        form = form.part(
            "file",
            multipart::Part::bytes(d.clone()).file_name(n.clone()),
        );
    }
    let r = c
        .post(s.url("/v1/calibrations:import"))
        .multipart(form)
        .send()
        .unwrap();
    assert_eq!(r.status(), 201);
    let list: Value = c
        .get(s.url("/v1/calibrations"))
        .send()
        .unwrap()
        .json()
        .unwrap();
    assert_eq!(list["calibrations"].as_array().unwrap().len(), 3);

    // The imported profile localises exactly like `ckm localize` with calib/demo.
    let r = c
        .post(s.url("/v1/jobs"))
        .multipart(job_form(f, &cal))
        .send()
        .unwrap();
    assert_eq!(r.status(), 202);
    let job = r.json::<Value>().unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(
        wait_done(&c, &s.url(&format!("/v1/jobs/{job}")))["state"],
        "done"
    );
    let work = tempfile::tempdir().unwrap();
    let cli_csv = work.path().join("cli.csv");
    run_cli(&[
        "localize",
        f.movie_path().to_str().unwrap(),
        "--calibration",
        demo_dir().to_str().unwrap(),
        "--out",
        cli_csv.to_str().unwrap(),
    ]);
    let server_csv = c
        .get(s.url(&format!("/v1/jobs/{job}/localizations")))
        .send()
        .unwrap()
        .text()
        .unwrap();
    let cli_text = std::fs::read_to_string(&cli_csv).unwrap();
    assert!(cli_text.lines().count() > 5, "too few rows to compare");
    assert_eq!(server_csv, cli_text);

    // Plots: byte-identical to `ckm calibration plots`, cached in the profile directory.
    let plots = work.path().join("plots");
    run_cli(&[
        "calibration",
        "plots",
        demo_dir().to_str().unwrap(),
        "--out",
        plots.to_str().unwrap(),
    ]);
    for name in [
        "disparity_vs_z",
        "z_residuals",
        "lateral_shift",
        "widths_vs_z",
        "psf_focus",
        "map_residuals",
    ] {
        let r = c
            .get(s.url(&format!("/v1/calibrations/{cal}/plots/{name}.png")))
            .send()
            .unwrap();
        assert_eq!(r.status(), 200, "{name}");
        assert_eq!(r.headers()["content-type"], "image/png");
        let png = r.bytes().unwrap();
        let want = std::fs::read(plots.join(format!("{name}.png"))).unwrap();
        assert!(
            png.as_ref() == want.as_slice(),
            "{name}.png differs from the CLI's"
        );
        let cached = s
            .data
            .join("calibrations")
            .join(&cal)
            .join("plots")
            .join(format!("{name}.png"));
        assert_eq!(std::fs::read(cached).unwrap(), want, "{name}: cache");
    }
    for (path, status) in [
        (format!("/v1/calibrations/{cal}/plots/nope.png"), 404),
        (format!("/v1/calibrations/{cal}/plots/psf_focus"), 404),
        (
            format!("/v1/calibrations/{cal}/plots/psf_focus.png.png"),
            404,
        ),
        (
            format!("/v1/calibrations/{cal}/plots/..%2Fprofile.json"),
            404,
        ),
        (
            format!("/v1/calibrations/{}/plots/psf_focus.png", uuid_like()),
            404,
        ),
        (
            "/v1/calibrations/not-a-uuid/plots/psf_focus.png".to_string(),
            400,
        ),
    ] {
        assert_problem(c.get(s.url(&path)).send().unwrap(), status, &path);
    }

    // Bad imports: each a problem+json 4xx, nothing left in tmp/ or calibrations/.
    let mut schema = files.clone();
    let pj = String::from_utf8(schema[0].1.clone()).unwrap();
    schema[0].1 = pj
        .replacen("\"ckm-calibration/1\"", "\"ckm-calibration/0\"", 1)
        .into_bytes();
    let mut broken_psf = files.clone();
    broken_psf[1].1.truncate(300);
    let mut symlink = tar::Builder::new(Vec::new());
    for (n, d) in &files[1..] {
        let mut h = tar::Header::new_gnu();
        h.set_size(d.len() as u64);
        h.set_mode(0o644);
        symlink.append_data(&mut h, n, d.as_slice()).unwrap();
    }
    let mut h = tar::Header::new_gnu();
    h.set_entry_type(tar::EntryType::Symlink);
    h.set_size(0);
    symlink
        .append_link(&mut h, "profile.json", "/etc/passwd")
        .unwrap();
    let symlink = symlink.into_inner().unwrap();
    let mut huge = raw_tar(&files[..1]);
    {
        // A header that claims a 10 GB entry.
        let mut h = tar::Header::new_old();
        h.as_old_mut().name[..15].copy_from_slice(b"psf_stack_1.tif");
        h.set_size(10_000_000_000);
        h.set_mode(0o644);
        h.set_cksum();
        huge.truncate(huge.len() - 1024); // drop the end-of-archive blocks
        huge.extend_from_slice(h.as_bytes());
        huge.extend_from_slice(&[0u8; 4096]);
    }
    let mut dup = files.clone();
    dup.push(files[6].clone());
    let mut extra = files.clone();
    extra.push(("notes.txt".into(), b"hello".to_vec()));
    let cases: Vec<(&str, &str, Vec<u8>, u16, &str)> = vec![
        (
            "traversal",
            "application/x-tar",
            raw_tar(&with_prefix("../", &files)),
            422,
            "'..'",
        ),
        (
            "traversal inside",
            "application/x-tar",
            raw_tar(&with_prefix("demo/../../", &files)),
            422,
            "'..'",
        ),
        (
            "absolute",
            "application/x-tar",
            raw_tar(&with_prefix("/tmp/", &files)),
            422,
            "absolute",
        ),
        (
            "two levels",
            "application/x-tar",
            raw_tar(&with_prefix("a/b/", &files)),
            422,
            "one directory",
        ),
        (
            "symlink",
            "application/x-tar",
            symlink,
            422,
            "only regular files",
        ),
        (
            "wrong schema",
            "application/x-tar",
            raw_tar(&schema),
            422,
            "ckm-calibration/0",
        ),
        (
            "corrupt PSF TIFF",
            "application/x-tar",
            raw_tar(&broken_psf),
            422,
            "psf_focus_1.tif",
        ),
        (
            "missing file",
            "application/x-tar",
            raw_tar(&files[..6]),
            422,
            "missing fiducials.csv",
        ),
        (
            "duplicate",
            "application/x-tar",
            raw_tar(&dup),
            422,
            "appears twice",
        ),
        (
            "unknown file",
            "application/x-tar",
            raw_tar(&extra),
            422,
            "notes.txt",
        ),
        (
            "truncated",
            "application/x-tar",
            tar_bytes[..tar_bytes.len() / 2].to_vec(),
            422,
            "truncated",
        ),
        (
            "truncated gzip",
            "application/gzip",
            {
                let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
                std::io::Write::write_all(&mut gz, &tar_bytes).unwrap();
                let g = gz.finish().unwrap();
                g[..g.len() / 3].to_vec()
            },
            422,
            "malformed tar",
        ),
        (
            "oversized entry",
            "application/x-tar",
            huge,
            413,
            "10000000000 bytes",
        ),
        (
            "not a tar",
            "application/x-tar",
            b"hello, this is not a tarball".repeat(40),
            422,
            "",
        ),
        (
            "empty",
            "application/x-tar",
            Vec::new(),
            422,
            "no profile files",
        ),
        (
            "wrong content type",
            "text/plain",
            raw_tar(&files[6..]),
            415,
            "text/plain",
        ),
    ];
    for (case, ct, body, status, detail) in cases {
        let r = post_tar(&c, &s, ct, body);
        assert_eq!(r.status().as_u16(), status, "case {case}");
        assert_eq!(
            r.headers()["content-type"],
            "application/problem+json",
            "case {case}"
        );
        let v: Value = r.json().unwrap();
        let d = v["detail"].as_str().unwrap_or("");
        assert!(
            d.contains(detail),
            "case {case}: detail {d:?} lacks {detail:?}"
        );
    }
    assert!(!s.data.parent().unwrap().join("tmp/profile.json").exists());
    assert!(!s.data.parent().unwrap().join("profile.json").exists());
    let left: Vec<_> = std::fs::read_dir(s.data.join("tmp")).unwrap().collect();
    assert!(left.is_empty(), "tmp/ not cleaned: {left:?}");
    let dirs = std::fs::read_dir(s.data.join("calibrations"))
        .unwrap()
        .count();
    assert_eq!(dirs, 3, "only the three good imports are in calibrations/");
    let mut form = multipart::Form::new();
    for (n, d) in &files {
        form = form.part(
            "file",
            multipart::Part::bytes(d.clone()).file_name(format!("x{n}")),
        );
    }
    let r = c
        .post(s.url("/v1/calibrations:import"))
        .multipart(form)
        .send()
        .unwrap();
    assert_problem(r, 422, "multipart with unknown file names");
    assert_eq!(c.get(s.url("/healthz")).send().unwrap().status(), 200);
}

/// Send the head of a POST (declaring `len` body bytes) and `sent` body bytes, then stall; returns the
/// status line's code and the seconds until the response.
fn stalled_post(port: u16, path: &str, ct: &str, len: usize, sent: &[u8]) -> (u16, f64) {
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

/// A blocking reader that yields `pieces` with a pause before each (a slow client).
fn futures_free_body(pieces: Vec<Vec<u8>>, pause: Duration) -> impl Read + Send + 'static {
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

// ---------------------------------------------------------------------------------------------------------
// Depth maps (issue 8)

/// Status and problem detail of an error response (checks it is problem+json with that status).
fn problem_detail(r: reqwest::blocking::Response, status: u16, case: &str) -> String {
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

#[test]
fn depthmap_route_equals_the_cli_and_rejects_bad_input() {
    use ckm::instrument::simulate::{render_scene, SceneSim};
    let s = Server::start(&["--workers", "2", "--max-upload-mb", "2"]);
    let c = client();
    // The demo calibration, imported.
    let mut b = tar::Builder::new(Vec::new());
    b.append_dir_all("demo", demo_dir()).unwrap();
    let r = post_tar(&c, &s, "application/x-tar", b.into_inner().unwrap());
    assert_eq!(r.status(), 201);
    let cal = r.json::<Value>().unwrap()["id"]
        .as_str()
        .unwrap()
        .to_string();
    // A small tilted textured scene (−2 … +2 µm along x) through the demo instrument, 60 dB.
    let prof = ckm::profile::Profile::load(&demo_dir()).unwrap();
    let scene = render_scene(
        &prof.setup,
        &SceneSim {
            tilt_nm: 4000.0,
            bump_nm: 0.0,
            layer_nm: 200.0,
            ..SceneSim::default()
        },
        None,
    )
    .unwrap();
    let frame = scene.expose(&prof.setup, 60.0, 3).unwrap().frame_adu;
    let tmp = tempfile::tempdir().unwrap();
    let frame_path = tmp.path().join("frame.tif");
    ckm::io::tiff::write_stack_f32(&frame_path, std::slice::from_ref(&frame)).unwrap();
    let frame_tif = std::fs::read(&frame_path).unwrap();
    let opts = [
        ("z_min_nm", "-3000"),
        ("z_max_nm", "3000"),
        ("z_step_nm", "500"),
        ("sigma_px", "4"),
        ("nsr", "2e-3"),
        // Not the defaults, so that the route must pass them on for the outputs to match the CLI's.
        ("intensity", "in-focus"),
        ("aligned_sigma_px", "7"),
    ];
    let form = |cal: &str, tif: &[u8], extra: &[(&str, &str)]| {
        let mut f = multipart::Form::new()
            .text("calibration_id", cal.to_string())
            .part(
                "frame",
                multipart::Part::bytes(tif.to_vec()).file_name("frame.tif"),
            );
        for (k, v) in extra {
            f = f.text(k.to_string(), v.to_string());
        }
        f
    };
    let post = |f: multipart::Form| c.post(s.url("/v1/depthmaps")).multipart(f).send().unwrap();

    // 1. The service's outputs are byte-identical to `ckm depthmap` on the same frame and calibration.
    let r = post(form(&cal, &frame_tif, &opts));
    assert_eq!(r.status(), 202);
    let v: Value = r.json().unwrap();
    assert_eq!(v["state"], "queued");
    let id = v["id"].as_str().unwrap().to_string();
    let done = wait_done(&c, &s.url(&format!("/v1/depthmaps/{id}")));
    assert_eq!(done["state"], "done", "{done}");
    assert_eq!(done["calibration_id"], cal.as_str());
    let out = tmp.path().join("cli");
    let demo = demo_dir();
    let mut args = vec![
        "depthmap".to_string(),
        frame_path.display().to_string(),
        "--calibration".into(),
        demo.display().to_string(),
        "--out".into(),
        out.display().to_string(),
    ];
    for (k, v) in &opts {
        args.push(format!("--{}={v}", k.replace('_', "-")));
    }
    let args: Vec<&str> = args.iter().map(|a| a.as_str()).collect();
    run_cli(&args);
    for name in [
        "depth.tif",
        "intensity.tif",
        "confidence.tif",
        "preview.png",
    ] {
        let url = done["files"][name].as_str().unwrap();
        let r = c.get(s.url(url)).send().unwrap();
        assert_eq!(r.status(), 200, "{name}");
        let ct = r.headers()["content-type"].to_str().unwrap().to_string();
        assert_eq!(
            ct,
            if name.ends_with(".png") {
                "image/png"
            } else {
                "image/tiff"
            }
        );
        let got = r.bytes().unwrap();
        let want = std::fs::read(out.join(name)).unwrap();
        assert!(
            got.as_ref() == want.as_slice(),
            "{name} differs from the CLI's"
        );
    }
    // summary.json: the same except the wall time.
    let cli_summary: Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let file_summary: Value = c
        .get(s.url(&format!("/v1/depthmaps/{id}/summary.json")))
        .send()
        .unwrap()
        .json()
        .unwrap();
    for mut sm in [done["summary"].clone(), file_summary] {
        assert!(sm["seconds"].as_f64().unwrap() > 0.0);
        let mut want = cli_summary.clone();
        sm["seconds"] = Value::Null;
        want["seconds"] = Value::Null;
        assert_eq!(sm, want);
    }
    assert_eq!(
        cli_summary["depths_nm"].as_array().unwrap().len(),
        13,
        "{cli_summary}"
    );
    assert_eq!(cli_summary["params"]["read_noise_e"], 1.5);
    // Not only identical but right: confident textured pixels near the truth (7 depths per 3 µm; the
    // numerics' own accuracy is tested in tests/depthmap.rs).
    let depth = ckm::io::tiff::read_stack(&out.join("depth.tif")).unwrap();
    let conf = ckm::io::tiff::read_stack(&out.join("confidence.tif")).unwrap();
    let (mut se, mut n) = (0.0f64, 0usize);
    let (h, w) = scene.depth_nm.dim();
    assert_eq!(depth[0].dim(), (h, w));
    for y in 16..h - 16 {
        for x in 16..w - 16 {
            if conf[0][[y, x]] >= 0.5 && scene.texture[[y, x]] >= 0.999 {
                se += f64::from(depth[0][[y, x]] - scene.depth_nm[[y, x]]).powi(2);
                n += 1;
            }
        }
    }
    let rms = (se / n.max(1) as f64).sqrt();
    assert!(n > (h - 32) * (w - 32) / 3, "{n} confident pixels");
    assert!(rms < 400.0, "depth rms error {rms:.0} nm over {n} px");

    // 2. Bad input: each with its status and a specific detail; nothing is queued.
    let small = ckm::io::tiff::to_bytes_u16(&[ndarray::Array2::<u16>::zeros((64, 64))]).unwrap();
    let d = problem_detail(post(form(&cal, &small, &[])), 422, "frame size");
    assert!(d.contains("64×64") && d.contains("256×128"), "{d}");
    let d = problem_detail(
        post(form(&cal, &frame_tif, &[("z_min_nm", "-20000")])),
        422,
        "range",
    );
    assert!(d.contains("outside the calibrated planes"), "{d}");
    let d = problem_detail(
        post(form(&cal, &frame_tif, &[("z_max_nm", "9000")])),
        422,
        "range",
    );
    assert!(
        d.contains("9000") && d.contains("outside the calibrated planes"),
        "{d}"
    );
    let d = problem_detail(
        post(form(&uuid_like(), &frame_tif, &[])),
        404,
        "unknown calibration",
    );
    assert!(d.contains("no calibration"), "{d}");
    let d = problem_detail(post(form("nope", &frame_tif, &[])), 400, "malformed id");
    assert!(d.contains("calibration_id"), "{d}");
    for (k, v, status, want) in [
        ("sigma_px", "wide", 400, "sigma_px: not a number"),
        ("sigma_px", "100", 422, "sigma_px: must be in 0.3 … 64 px"),
        ("sigma_px", "NaN", 422, "sigma_px must be finite"),
        ("nsr", "-1", 400, "nsr: NSR must be ≥ 0"),
        ("nsr", "auto*0", 400, "nsr: scale must be > 0"),
        ("z_step_nm", "0", 422, "z_step_nm: must be finite and > 0"),
        ("z_step_nm", "1", 422, "z_step_nm: gives 12001 depths"),
        ("guided_radius_px", "-2", 400, "guided_radius_px"),
        ("guided_radius_px", "300", 422, "guided.radius_px"),
        ("page", "2", 422, "page 2 out of range"),
        ("page", "0", 400, "1-based"),
        (
            "intensity",
            "sharp",
            400,
            "intensity: expected `fused` or `in-focus`",
        ),
        ("colour", "blue", 400, "unknown field \"colour\""),
    ] {
        let d = problem_detail(post(form(&cal, &frame_tif, &[(k, v)])), status, k);
        assert!(d.contains(want), "{k}={v}: {d}");
    }
    let r = post(multipart::Form::new().text("calibration_id", cal.clone()));
    assert!(problem_detail(r, 400, "no frame").contains("missing field frame"));
    let r = c
        .post(s.url("/v1/depthmaps"))
        .header("content-type", "image/tiff")
        .body(frame_tif.clone())
        .send()
        .unwrap();
    problem_detail(r, 415, "not multipart");
    // Oversized: refused from the Content-Length before the body is read.
    let (status, ct, body) = raw_request_headers_only(
        s.port,
        "/v1/depthmaps",
        "multipart/form-data; boundary=x",
        3 << 20,
    );
    assert_eq!((status, ct.as_str()), (413, "application/problem+json"));
    assert!(body.contains("2 MiB"), "{body}");
    let corrupt = b"II*\x00garbage-not-a-tiff".to_vec();
    assert!(!problem_detail(post(form(&cal, &corrupt, &[])), 422, "corrupt").is_empty());
    // Unknown ids and files.
    let r = c.get(s.url("/v1/depthmaps/not-a-uuid")).send().unwrap();
    problem_detail(r, 400, "bad id");
    let r = c
        .get(s.url(&format!("/v1/depthmaps/{}", uuid_like())))
        .send()
        .unwrap();
    problem_detail(r, 404, "unknown id");
    let r = c
        .get(s.url(&format!("/v1/depthmaps/{id}/../../ckm.sqlite")))
        .send()
        .unwrap();
    assert!(r.status() == 404 || r.status() == 400, "{}", r.status());
    let r = c
        .get(s.url(&format!("/v1/depthmaps/{id}/frame.tif")))
        .send()
        .unwrap();
    assert!(problem_detail(r, 404, "unknown file").contains("depth.tif"));
    let metrics = c.get(s.url("/metrics")).send().unwrap().text().unwrap();
    let lines: Vec<&str> = metrics
        .lines()
        .filter(|l| l.starts_with("ckm_items{kind=\"depthmap\""))
        .collect();
    assert_eq!(
        lines,
        ["ckm_items{kind=\"depthmap\",state=\"done\"} 1"],
        "only the good request made a depth map"
    );

    // 3. A restart keeps done depth maps; DELETE removes them.
    let s = s.crash_and_restart();
    let r = c
        .get(s.url(&format!("/v1/depthmaps/{id}/depth.tif")))
        .send()
        .unwrap();
    assert_eq!(r.status(), 200);
    assert!(
        r.bytes().unwrap().as_ref() == std::fs::read(out.join("depth.tif")).unwrap().as_slice()
    );
    let r = c
        .delete(s.url(&format!("/v1/depthmaps/{id}")))
        .send()
        .unwrap();
    assert_eq!(r.status(), 204);
    assert!(!s.data.join("depthmaps").join(&id).exists());
    let r = c.get(s.url(&format!("/v1/depthmaps/{id}"))).send().unwrap();
    problem_detail(r, 404, "deleted");
}

/// Read one HTTP/1.1 response (status, body) from a keep-alive socket: the head, then `Content-Length` bytes.
fn read_response(sock: &mut std::net::TcpStream) -> Option<(u16, String)> {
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
