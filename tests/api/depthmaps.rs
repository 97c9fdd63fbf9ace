//! Depth maps over HTTP equal `ckm depthmap` byte for byte; bad input gets the documented problems.

use reqwest::blocking::multipart;
use serde_json::Value;

use crate::common::{ckm_ok as run_cli, demo_dir};
use crate::fixtures::uuid_like;
use crate::server::{client, post_tar, problem_detail, wait_done, Server};
use crate::wire::raw_request_headers_only;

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
        ("nsr", "-1", 422, "nsr: NSR must be ≥ 0"),
        ("nsr", "auto*0", 422, "nsr: scale must be > 0"),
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
