//! `POST /v1/jobs/{id}/drift` and `POST /v1/jobs/{id}/merge` on the in-process router (served on a
//! loopback port from this process), with finished jobs whose tables come from the drift simulator
//! (`ckm::analysis::drift::simulate`) written straight into a temporary data directory.

use std::future::IntoFuture;

use ckm::analysis::drift::{residual_rms_nm, simulate, Drift, SimParams, SimTable};
use ckm::analysis::merge::{merge, MergeParams};
use ckm::io::table::{LocTable, TableFormat};
use ckm::service::db::{state, Db, NewJob};
use ckm::service::{app, AppState, Config};
use serde_json::{json, Value};

/// A server on a loopback port, its data directory and a second database handle for planting jobs.
struct Server {
    dir: tempfile::TempDir,
    base: String,
    db: Db,
    client: reqwest::blocking::Client,
}

impl Server {
    fn start() -> Self {
        let dir = tempfile::tempdir().expect("tempdir");
        let st = AppState::open(Config::new(dir.path())).expect("state");
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(1)
            .enable_all()
            .build()
            .expect("runtime");
        let listener = rt
            .block_on(tokio::net::TcpListener::bind("127.0.0.1:0"))
            .expect("bind");
        let addr = listener.local_addr().expect("addr");
        std::thread::spawn(move || {
            let _ = rt.block_on(axum::serve(listener, app(st)).into_future());
        });
        let db = Db::open(&dir.path().join("ckm.sqlite")).expect("db");
        Self {
            base: format!("http://{addr}"),
            dir,
            db,
            client: reqwest::blocking::Client::new(),
        }
    }

    /// A job in `job_state` whose result table is `table` (written only for a done job).
    fn plant(&self, table: &LocTable, job_state: &str) -> String {
        let id = uuid::Uuid::new_v4().to_string();
        self.db
            .insert_job(&NewJob {
                id: &id,
                kind: "job",
                calibration_id: "0b7e7c52-3f1a-4d2e-9c7b-1a2b3c4d5e6f",
                state: job_state,
                frames_total: 1,
                localizations: table.rows.len() as i64,
                params_json: "{}",
            })
            .expect("insert job");
        if job_state == state::DONE {
            let p = self.dir.path().join("results").join(format!("{id}.csv"));
            ckm::io::table::write_path(table, &p, TableFormat::Csv).expect("write result");
        }
        id
    }

    fn post(&self, path: &str, body: Option<Value>) -> reqwest::blocking::Response {
        let r = self.client.post(format!("{}{path}", self.base));
        let r = match body {
            Some(b) => r.json(&b),
            None => r,
        };
        r.send().expect("request")
    }
}

fn sim(n: usize, frames: u32, seed: u64) -> SimTable {
    simulate(&SimParams::standard(n, frames, seed)).expect("simulation")
}

fn table(s: &SimTable) -> LocTable {
    LocTable::new(s.rows.clone())
}

/// A JSON table's column `name` as numbers.
fn column(doc: &Value, name: &str) -> Vec<f64> {
    let cols = doc["columns"].as_array().expect("columns");
    let k = cols
        .iter()
        .position(|c| c == name)
        .unwrap_or_else(|| panic!("no column {name} in {cols:?}"));
    doc["rows"]
        .as_array()
        .expect("rows")
        .iter()
        .map(|r| r[k].as_f64().unwrap_or(f64::NAN))
        .collect()
}

#[test]
fn drift_route_corrects_a_done_job_like_the_library() {
    let srv = Server::start();
    let s = sim(8000, 1500, 11);
    let id = srv.plant(&table(&s), state::DONE);
    let r = srv.post(&format!("/v1/jobs/{id}/drift?format=json"), None);
    assert_eq!(r.status(), 200);
    let doc: Value = r.json().expect("json table");
    let x = column(&doc, "x");
    assert_eq!(x.len(), s.rows.len(), "same rows");
    // The trajectory in the metadata matches the truth; the rows are measured − drift(frame).
    let tr = &doc["metadata"]["drift"]["trajectory_nm"];
    let v = |k: &str| -> Vec<f64> {
        tr[k]
            .as_array()
            .expect("trajectory")
            .iter()
            .map(|v| v.as_f64().expect("number"))
            .collect()
    };
    let est = Drift {
        dx_nm: v("dx"),
        dy_nm: v("dy"),
        dz_nm: v("dz"),
    };
    assert_eq!(est.n_frames(), 1500);
    let res = residual_rms_nm(&est, &s.drift);
    assert!(
        res[0] < 4.0 && res[1] < 4.0 && res[2] < 15.0,
        "residual {res:?}"
    );
    let z = column(&doc, "z");
    for (k, row) in s.rows.iter().enumerate().step_by(97) {
        let d = est.at(row.frame as usize);
        assert!((x[k] - (row.x_nm - d[0])).abs() < 1e-3, "row {k}");
        assert!((z[k] - (row.z_nm - d[2])).abs() < 1e-3, "row {k}");
    }
    let prec = &doc["metadata"]["drift"]["precision_nm"];
    assert!(prec["x"].as_f64().expect("precision") > 0.0);
    // CSV (the default format) has the same number of data lines.
    let csv = srv
        .post(
            &format!("/v1/jobs/{id}/drift"),
            Some(json!({"method": "auto"})),
        )
        .text()
        .expect("csv");
    assert_eq!(csv.lines().count(), s.rows.len() + 1);
}

#[test]
fn merge_route_merges_a_done_job_into_events() {
    let srv = Server::start();
    let s = sim(3000, 4000, 12);
    // Merging is meant for corrected tables: remove the true drift first.
    let mut rows = s.rows.clone();
    ckm::analysis::drift::apply(&mut rows, &s.drift).expect("apply");
    let want = merge(&rows, &MergeParams::default()).expect("library merge");
    let id = srv.plant(&LocTable::new(rows), state::DONE);
    let r = srv.post(
        &format!("/v1/jobs/{id}/merge?format=json"),
        Some(json!({"max_gap_frames": 1})),
    );
    assert_eq!(r.status(), 200);
    let doc: Value = r.json().expect("json table");
    let n_locs = column(&doc, "n_locs");
    let events = n_locs.len() as f64;
    assert!(
        (events / s.n_events as f64 - 1.0).abs() < 0.05,
        "{events} events, {} true",
        s.n_events
    );
    assert_eq!(n_locs.iter().sum::<f64>() as usize, s.rows.len());
    // The route answers exactly the library's merge of the same table.
    assert_eq!(n_locs.len(), want.rows.len());
    for (x, w) in column(&doc, "x").iter().zip(&want.rows) {
        assert!((x - w.x_nm).abs() < 1e-6, "{x} vs {}", w.x_nm);
    }
    assert_eq!(doc["metadata"]["merge"]["events"], json!(n_locs.len()));
}

#[test]
fn bad_requests_get_clear_client_errors() {
    let srv = Server::start();
    let s = sim(3000, 400, 13);
    let done = srv.plant(&table(&s), state::DONE);
    let running = srv.plant(&table(&s), state::RUNNING);
    let few = srv.plant(&LocTable::new(s.rows[..50].to_vec()), state::DONE);
    let cases: Vec<(String, Option<Value>, u16, &str)> = vec![
        (
            "/v1/jobs/0b7e7c52-3f1a-4d2e-9c7b-1a2b3c4d5e6f/drift".into(),
            None,
            404,
            "no job",
        ),
        ("/v1/jobs/not-a-uuid/merge".into(), None, 400, ""),
        (format!("/v1/jobs/{running}/drift"), None, 409, "running"),
        (format!("/v1/jobs/{running}/merge"), None, 409, "running"),
        (
            format!("/v1/jobs/{done}/drift"),
            Some(json!({"method": "magic"})),
            422,
            "method",
        ),
        (
            format!("/v1/jobs/{done}/drift"),
            Some(json!({"max_shift_nm": -5})),
            422,
            "max_shift_nm",
        ),
        (
            format!("/v1/jobs/{done}/drift"),
            Some(json!({"segment_frame": 10})),
            400,
            "unknown field",
        ),
        (
            format!("/v1/jobs/{done}/merge"),
            Some(json!({"max_distance_nm": 0})),
            422,
            "max_distance_nm",
        ),
        (
            format!("/v1/jobs/{done}/drift?format=xml"),
            None,
            400,
            "format",
        ),
        (format!("/v1/jobs/{few}/drift"), None, 422, "too sparse"),
    ];
    for (path, body, status, text) in cases {
        let r = srv.post(&path, body.clone());
        let got = r.status().as_u16();
        let msg = r.text().unwrap_or_default();
        assert_eq!(got, status, "{path} {body:?}: {msg}");
        assert!(msg.contains(text), "{path} {body:?}: {msg}");
    }
    // A body that is not JSON.
    let r = srv
        .client
        .post(format!("{}/v1/jobs/{done}/merge", srv.base))
        .header("content-type", "text/plain")
        .body("max_gap_frames=2")
        .send()
        .expect("request");
    assert_eq!(r.status(), 415);
}
