//! Test data: the simulated bead stack and movie (written once per test process), the forms that submit
//! them, the demo profile's files and tarballs of them, and comparisons of result rows.

use std::path::PathBuf;
use std::sync::OnceLock;

use ckm::instrument::setup::Setup;
use ckm::instrument::simulate::{simulate_calibration, simulate_movie, CalibrationSim, MovieSim};
use reqwest::blocking::multipart;
use serde_json::Value;

use crate::common::demo_dir;

/// Simulated inputs, written once per test process.
pub(crate) struct Fixtures {
    pub(crate) dir: tempfile::TempDir,
    pub(crate) stack: Vec<u8>,
    pub(crate) movie: Vec<u8>,
    pub(crate) movie_frames: Vec<ndarray::Array2<u16>>,
    pub(crate) setup_json: String,
}

impl Fixtures {
    pub(crate) fn stack_path(&self) -> PathBuf {
        self.dir.path().join("stack.tif")
    }
    pub(crate) fn movie_path(&self) -> PathBuf {
        self.dir.path().join("movie.tif")
    }
}

/// The fixtures: a 61-plane bead stack (−6 … +6 µm, 200 nm steps) and a 10-frame movie of the demo
/// instrument, 2 × 128 × 128 px, simulated on first use.
pub(crate) fn fixtures() -> &'static Fixtures {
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

/// The form of `POST /v1/calibrations` for the fixture stack.
pub(crate) fn calibration_form(f: &Fixtures) -> multipart::Form {
    multipart::Form::new()
        .part(
            "stack",
            multipart::Part::bytes(f.stack.clone()).file_name("stack.tif"),
        )
        .text("setup", f.setup_json.clone())
        .text("z_start_nm", "-6000")
        .text("z_step_nm", "200")
}

/// The form of `POST /v1/jobs` for the fixture movie with calibration `cal`.
pub(crate) fn job_form(f: &Fixtures, cal: &str) -> multipart::Form {
    multipart::Form::new()
        .text("calibration_id", cal.to_string())
        .part(
            "frames",
            multipart::Part::bytes(f.movie.clone()).file_name("movie.tif"),
        )
}

/// The rows of a JSON table as numbers (NaN for nulls).
pub(crate) fn json_rows(v: &Value) -> Vec<Vec<f64>> {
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

/// Equal tables of rows, NaN equal to NaN.
pub(crate) fn same_rows(a: &[Vec<f64>], b: &[Vec<f64>]) -> bool {
    a.len() == b.len()
        && a.iter().zip(b).all(|(x, y)| {
            x.len() == y.len()
                && x.iter()
                    .zip(y)
                    .all(|(p, q)| p == q || (p.is_nan() && q.is_nan()))
        })
}

/// A well-formed id that names nothing.
pub(crate) fn uuid_like() -> String {
    "0b7e7c52-3f1a-4d2e-9c7b-1a2b3c4d5e6f".to_string()
}

/// The files of a profile directory.
pub(crate) const DEMO_FILES: [&str; 7] = [
    "profile.json",
    "psf_focus_1.tif",
    "psf_focus_2.tif",
    "psf_stack_1.tif",
    "psf_stack_2.tif",
    "plane_maps.json",
    "fiducials.csv",
];

/// The demo profile's files as (name, bytes).
pub(crate) fn demo_files() -> Vec<(String, Vec<u8>)> {
    DEMO_FILES
        .iter()
        .map(|n| (n.to_string(), std::fs::read(demo_dir().join(n)).unwrap()))
        .collect()
}

/// A tar of regular files; names are written into the header verbatim (so unsafe names can be tested).
pub(crate) fn raw_tar(entries: &[(String, Vec<u8>)]) -> Vec<u8> {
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

/// `files` with `prefix` before each name.
pub(crate) fn with_prefix(prefix: &str, files: &[(String, Vec<u8>)]) -> Vec<(String, Vec<u8>)> {
    files
        .iter()
        .map(|(n, d)| (format!("{prefix}{n}"), d.clone()))
        .collect()
}
