//! `POST /v1/design` answers the document of `ckm design --json` for the same grid and conditions, and bad
//! requests get the documented problems.

use serde_json::{json, Value};

use crate::server::{assert_problem, client, Server};

#[test]
fn design_route_equals_the_cli_and_rejects_bad_requests() {
    let s = Server::start(&["--workers", "1"]);
    let c = client();
    let body = json!({
        "alpha_waves": [2.0, 3.0],
        "separation_nm": [4000.0, 8000.0],
        "z_min_nm": -4000.0, "z_max_nm": 4000.0, "z_step_nm": 2000.0,
        "photons": 4000.0, "background": 5.0, "poisson_only": true,
    });
    let r = c.post(s.url("/v1/design")).json(&body).send().unwrap();
    assert_eq!(r.status().as_u16(), 200);
    let got: Value = r.json().unwrap();
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_ckm"))
        .args([
            "design",
            "--alpha-waves",
            "2,3",
            "--separation-nm",
            "4000,8000",
            "--z-min-nm=-4000",
            "--z-max-nm",
            "4000",
            "--z-step-nm",
            "2000",
            "--poisson-only",
            "--json",
        ])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let want: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(got, want);
    let keys: Vec<&String> = got.as_object().unwrap().keys().collect();
    assert_eq!(keys, ["conditions", "grid", "optimum"]);
    assert_eq!(got["grid"].as_array().unwrap().len(), 4);
    assert!(got["optimum"]["mean_crlb_nm"]["z"].as_f64().unwrap() > 0.0);

    let post = |b: Value| c.post(s.url("/v1/design")).json(&b).send().unwrap();
    assert_problem(post(json!({"separation_nm": [-1.0]})), 422, "negative δ");
    assert_problem(post(json!({"aperture": "round"})), 422, "unknown aperture");
    assert_problem(
        post(json!({"alpha_waves": vec![1.0; 30], "separation_nm": vec![0.0; 30]})),
        422,
        "too many designs",
    );
    assert_problem(
        post(json!({"z_min_nm": 0.0, "z_max_nm": 5000.0, "z_step_nm": 1.0})),
        422,
        "too many depths",
    );
    assert_problem(post(json!({"alpha": [3.0]})), 400, "unknown key");
    let r = c.post(s.url("/v1/design")).body("{}").send().unwrap();
    assert_problem(r, 415, "no JSON content type");
}
