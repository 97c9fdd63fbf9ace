//! Regression tests on data CKM did not simulate: the independent validation set (frames from a separate
//! implementation of the same physics, with ground truth; `../shared/validation/`, see its README).
//!
//! The instrument is read from each file's JSON sidecar (no constant here describes the data), CKM is run as
//! a user runs it (`ckm calibrate`, `ckm localize`, `ckm score`, `ckm precision`, `ckm crlb`), and the
//! figures are compared with the targets CKM must hold on independent data. Where the data folder is absent
//! the tests say so and pass, unless `CKM_REQUIRE_VALIDATION=1` (CI sets it), which makes absence a failure.
//! `CKM_VALIDATION_DIR` points at another copy of the set.
//!
//! The limits are floors a few points below what CKM measures on this set (BENCHMARKS.md lists the figures),
//! so that a regression in any stage fails; the CRLB-efficient ideal on these movies is about 82 % Jaccard
//! (`ckm score --ideal-setup`) and 1.0 × the CRLB. Every test prints its measured figures
//! (`cargo test --test validation -- --nocapture`).

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use serde_json::Value;

/// The validation folder, or `None` (with a note on stderr) when it is absent and not required.
fn data_dir() -> Option<PathBuf> {
    let dir = std::env::var_os("CKM_VALIDATION_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/validation"));
    if dir.join("README.md").is_file() {
        return Some(dir);
    }
    let required = std::env::var("CKM_REQUIRE_VALIDATION").is_ok_and(|v| v == "1");
    assert!(
        !required,
        "validation data not found at {} (CKM_REQUIRE_VALIDATION=1)",
        dir.display()
    );
    eprintln!("validation data not found at {}: skipped", dir.display());
    None
}

/// Run `ckm` with `args`; panic with its stderr on failure; return stdout.
fn ckm(args: &[&str]) -> String {
    let out = Command::new(env!("CARGO_BIN_EXE_ckm"))
        .args(args)
        .output()
        .expect("run ckm");
    assert!(
        out.status.success(),
        "ckm {} failed:\n{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn json(text: &str) -> Value {
    serde_json::from_str(text).unwrap_or_else(|e| panic!("not JSON ({e}): {text}"))
}

fn num(v: &Value, key: &str) -> f64 {
    v.pointer(key)
        .and_then(Value::as_f64)
        .unwrap_or_else(|| panic!("no number at {key} in {v}"))
}

/// A CKM setup file built from a validation sidecar (optics, camera, biplane focus offsets).
fn setup_from_sidecar(sidecar: &Value) -> Value {
    let o = &sidecar["optics"];
    let c = &sidecar["camera"];
    let b = &sidecar["biplane"];
    serde_json::json!({
        "schema": "ckm-setup/1",
        "pixel_size_nm": o["pixel_nm"],
        "camera": {
            "offset_adu": c["offset_adu"],
            "sensitivity_e_per_adu": 1.0 / num(c, "/gain_adu_per_e"),
            "quantum_efficiency": c["qe"],
            "read_noise_e": c["read_noise_e_rms"],
        },
        "optics": {
            "numerical_aperture": o["NA"],
            "immersion_index": o["n"],
            "wavelength_nm": o["wavelength_nm"],
            "cubic_alpha_waves": o["alpha"],
            "cubic_angle_deg": o["mask_rotation_deg"],
        },
        "channels": [
            {"name": "minus", "region": "left", "focus_offset_nm": b["channel_minus_focus_nm"]},
            {"name": "plus", "region": "right", "focus_offset_nm": b["channel_plus_focus_nm"]},
        ],
    })
}

/// Shared state of the tests: a scratch directory, the setup, and the two calibrations (each made once).
struct Fixture {
    data: PathBuf,
    dir: tempfile::TempDir,
    setup: PathBuf,
}

impl Fixture {
    fn get() -> Option<&'static Fixture> {
        static F: OnceLock<Option<Fixture>> = OnceLock::new();
        F.get_or_init(|| {
            let data = data_dir()?;
            let dir = tempfile::tempdir().expect("temporary directory");
            let sidecar = json(
                &std::fs::read_to_string(data.join("calibration_sparse.json")).expect("sidecar"),
            );
            let setup = dir.path().join("setup.json");
            std::fs::write(&setup, setup_from_sidecar(&sidecar).to_string()).expect("write setup");
            Some(Fixture { data, dir, setup })
        })
        .as_ref()
    }

    fn path(&self, name: &str) -> String {
        self.dir.path().join(name).to_string_lossy().into_owned()
    }

    fn data(&self, name: &str) -> String {
        self.data.join(name).to_string_lossy().into_owned()
    }

    /// The profile calibrated from `calibration_NAME.tif` (once) and its `--json` summary.
    fn calibration(&self, name: &str) -> (String, &'static Value) {
        static SUMMARIES: OnceLock<std::sync::Mutex<Vec<(String, &'static Value)>>> =
            OnceLock::new();
        let cache = SUMMARIES.get_or_init(Default::default);
        let mut cache = cache.lock().unwrap_or_else(|e| e.into_inner());
        let out = self.path(&format!("cal_{name}"));
        if let Some((_, s)) = cache.iter().find(|(n, _)| n == name) {
            return (out, s);
        }
        let sidecar = json(
            &std::fs::read_to_string(self.data(&format!("calibration_{name}.json")))
                .expect("sidecar"),
        );
        let z = &sidecar["z_nm_per_frame"];
        let z0 = z[0].as_f64().expect("first depth");
        let dz = num(&sidecar, "/z_step_nm");
        let summary = ckm(&[
            "calibrate",
            &self.data(&format!("calibration_{name}.tif")),
            "--z-start-nm",
            &z0.to_string(),
            "--z-step-nm",
            &dz.to_string(),
            "--setup",
            &self.setup.to_string_lossy(),
            "--out",
            &out,
            "--json",
        ]);
        let s: &'static Value = Box::leak(Box::new(json(&summary)));
        cache.push((name.to_string(), s));
        (out, s)
    }
}

/// `ckm localize` of the data file `movie` with the profile `profile` by `method` into `locs`.
fn localise(f: &Fixture, movie: &str, profile: &str, method: &str, locs: &str) {
    ckm(&[
        "localize",
        &f.data(movie),
        "--calibration",
        profile,
        "--method",
        method,
        "--out",
        locs,
    ]);
}

/// Localise `movie` with `profile` by `method`, score against its ground truth; the score's JSON.
fn localise_and_score(f: &Fixture, movie: &str, cal: &str, method: &str) -> Value {
    let (profile, _) = f.calibration(cal);
    let locs = f.path(&format!("{movie}_{cal}_{method}.csv"));
    localise(f, &format!("movie_{movie}.tif"), &profile, method, &locs);
    json(&ckm(&[
        "score",
        &f.data(&format!("movie_{movie}_groundtruth.csv")),
        &locs,
        "--json",
    ]))
}

/// The `--json` summary of the calibration `calibration_NAME` (printed) and the number of beads in its truth.
fn calibration_and_beads(f: &Fixture, name: &str) -> (&'static Value, usize) {
    let (_, s) = f.calibration(name);
    eprintln!("calibration_{name} summary: {s}");
    let beads = std::fs::read_to_string(f.data(&format!("calibration_{name}_beads.csv")))
        .expect("beads")
        .lines()
        .count()
        - 1;
    (s, beads)
}

#[test]
fn calibration_sparse_uses_every_bead_and_maps_the_channels() {
    let Some(f) = Fixture::get() else { return };
    let (s, truth_beads) = calibration_and_beads(f, "sparse");
    let used = num(s, "/beads_used") as usize;
    assert!(used >= truth_beads, "{used} of {truth_beads} beads used");
    let loo = num(s, "/map_loo_residual_nm");
    let affine = num(s, "/affine_loo_residual_nm");
    // The relay's distortion is smooth: a smooth map must be chosen and beat the affine clearly.
    assert_ne!(s["map_model"], "affine", "{s}");
    assert!(
        loo <= 11.0 && loo < 0.6 * affine,
        "map LOO {loo:.1} nm (affine {affine:.1} nm)"
    );
}

/// Pooled per-axis precision (nm) of repeated frame pairs (`ckm precision --pair-by-frame`): the rms over
/// the depth bins weighted by their pairs.
fn pooled_precision(report: &Value) -> [f64; 3] {
    let bins = report["bins"].as_array().expect("bins");
    let mut acc = [0.0; 3];
    let mut n = 0.0;
    for b in bins {
        let w = num(b, "/n");
        for (a, key) in acc
            .iter_mut()
            .zip(["/sigma_x_nm", "/sigma_y_nm", "/sigma_z_nm"])
        {
            *a += w * num(b, key).powi(2);
        }
        n += w;
    }
    acc.map(|a| (a / n).sqrt())
}

/// The CRLB (nm, rms over the depths) of `photons` at background `bg` over `z0 … z1` for the setup.
fn crlb_rms(f: &Fixture, photons: f64, bg: f64, z: (f64, f64, f64)) -> [f64; 3] {
    let r = json(&ckm(&[
        "crlb",
        "--setup",
        &f.setup.to_string_lossy(),
        "--photons",
        &photons.to_string(),
        "--background",
        &bg.to_string(),
        "--z-min-nm",
        &z.0.to_string(),
        "--z-max-nm",
        &z.1.to_string(),
        "--z-step-nm",
        &z.2.to_string(),
        "--json",
    ]));
    ["sigma_x_nm", "sigma_y_nm", "sigma_z_nm"].map(|k| {
        let v: Vec<f64> = r[k]
            .as_array()
            .expect(k)
            .iter()
            .filter_map(Value::as_f64)
            .collect();
        (v.iter().map(|s| s * s).sum::<f64>() / v.len() as f64).sqrt()
    })
}

#[test]
fn repeat_beads_reach_the_bound() {
    let Some(f) = Fixture::get() else { return };
    let (profile, _) = f.calibration("sparse");
    let sidecar = json(&std::fs::read_to_string(f.data("repeat_beads.json")).expect("sidecar"));
    let depths: Vec<f64> = sidecar["depths_nm"]
        .as_array()
        .expect("depths")
        .iter()
        .filter_map(Value::as_f64)
        .collect();
    let step = depths[1] - depths[0];
    let truth = std::fs::read_to_string(f.data("repeat_beads_groundtruth.csv")).expect("truth");
    let photons: f64 = truth
        .lines()
        .nth(1)
        .and_then(|l| l.split(',').nth(4))
        .and_then(|v| v.parse().ok())
        .expect("photons column");
    let bound = crlb_rms(f, photons, 0.0, (depths[0], depths[depths.len() - 1], step));
    for (method, limit) in [("spline-mle", 1.35), ("gaussian", 2.0)] {
        let locs = f.path(&format!("repeat_{method}.csv"));
        localise(f, "repeat_beads.tif", &profile, method, &locs);
        let report = json(&ckm(&[
            "precision",
            &locs,
            "--pair-by-frame",
            "--z-bin-nm",
            &step.to_string(),
            "--json",
        ]));
        let sigma = pooled_precision(&report);
        let ratio: Vec<f64> = sigma.iter().zip(&bound).map(|(s, b)| s / b).collect();
        eprintln!(
            "repeat_beads {method}: σ {sigma:.1?} nm, CRLB {bound:.1?} nm, ratio {ratio:.2?}"
        );
        for (axis, r) in ["x", "y", "z"].iter().zip(&ratio) {
            assert!(
                *r <= limit,
                "{method} σ{axis} = {r:.2} × CRLB (limit {limit})"
            );
        }
    }
}

#[test]
fn movie_sparse_jaccard_with_either_calibration() {
    let Some(f) = Fixture::get() else { return };
    for cal in ["sparse", "crowded"] {
        for method in ["spline-mle", "gaussian"] {
            let s = localise_and_score(f, "sparse", cal, method);
            eprintln!(
                "movie_sparse, {cal} calibration, {method}: Jaccard {:.1} %, recall {:.1} %, precision {:.1} %, RMSE {:.1} / {:.1} nm",
                num(&s, "/jaccard"),
                num(&s, "/recall"),
                num(&s, "/precision"),
                num(&s, "/rmse_lateral_nm"),
                num(&s, "/rmse_axial_nm")
            );
            let floor = match (cal, method) {
                ("sparse", "spline-mle") => 60.0,
                ("crowded", "spline-mle") => 48.0,
                ("sparse", _) => 42.0,
                _ => 37.0,
            };
            assert!(
                num(&s, "/jaccard") >= floor,
                "{cal} calibration, {method}: Jaccard below {floor} %: {s}"
            );
        }
    }
}

#[test]
fn calibration_crowded_uses_the_usable_beads_and_maps_the_channels() {
    let Some(f) = Fixture::get() else { return };
    let (s, truth_beads) = calibration_and_beads(f, "crowded");
    let used = num(s, "/beads_used") as usize;
    // Windows on the PSF's bulk keep the beads whose neighbours overlap their halo (a bead at the edge may
    // go); the neighbours still bias the positions, which limits the map rather than its model.
    assert!(
        used + 3 >= truth_beads,
        "{used} of {truth_beads} beads used"
    );
    let loo = num(s, "/map_loo_residual_nm");
    let affine = num(s, "/affine_loo_residual_nm");
    assert!(
        loo <= 30.0 && loo <= affine,
        "map LOO {loo:.1} nm (affine {affine:.1} nm)"
    );
}
