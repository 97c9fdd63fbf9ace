//! Importing profiles (tarballs, gzip, multipart), the calibration plots, and unsafe archives refused.

use reqwest::blocking::multipart;
use serde_json::Value;

use crate::common::{ckm_ok as run_cli, demo_dir};
use crate::fixtures::{demo_files, fixtures, job_form, raw_tar, uuid_like, with_prefix};
use crate::server::{assert_problem, client, post_tar, wait_done, Server};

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
        "map_error",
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
