//! Fixtures shared by the integration tests: the `ckm` binary, the demo profile, frames of simulated stacks,
//! the shot-noise-only instrument, and the 30-bead calibration most localisation tests start from. A test
//! file takes what it needs with `mod common;` (a test folder with `#[path = "../common/mod.rs"]`).
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

use ckm::calibrate::{calibrate, CalibrateParams, ZAxis};
use ckm::instrument::setup::Setup;
use ckm::instrument::simulate::{simulate_calibration, CalibrationSim, Simulated};
use ckm::profile::Profile;

/// The `ckm` binary of this build.
pub const BIN: &str = env!("CARGO_BIN_EXE_ckm");

/// Run the `ckm` binary with `args`; its exit status and output.
pub fn ckm(args: &[&str]) -> Output {
    Command::new(BIN).args(args).output().expect("run ckm")
}

/// Run the `ckm` binary with `args` and fail the test, showing its stderr, unless it succeeds.
pub fn ckm_ok(args: &[&str]) {
    let out = ckm(args);
    assert!(
        out.status.success(),
        "ckm {args:?} failed: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// The demo calibration profile in the repository (`calib/demo`: 2 × 128 × 128 px, 41 planes from −6 to
/// +6 µm).
pub fn demo_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("calib/demo")
}

/// The demo calibration profile, loaded.
pub fn demo_profile() -> Profile {
    Profile::load(&demo_dir()).expect("demo profile")
}

/// The frames of a simulated stack (ADU) as `f32`.
pub fn frames(s: &Simulated) -> Vec<ndarray::Array2<f32>> {
    s.frames.iter().map(|f| f.mapv(|v| v as f32)).collect()
}

/// The thesis instrument with shot noise only (quantum efficiency 1, no read noise).
pub fn shot_noise_setup() -> Setup {
    let mut s = Setup::demo();
    s.camera.quantum_efficiency = 1.0;
    s.camera.read_noise_e = 0.0;
    s
}

/// The calibration stack of the localisation tests: 30 beads at 10⁶ photons, background 5 e⁻/px, two
/// 256 × 256 px channels, −8 … +8 µm in 100 nm steps (161 planes), layout seed 11, noise-free.
pub fn bead_stack_sim() -> CalibrationSim {
    CalibrationSim {
        channel_px: (256, 256),
        beads: 30,
        z_start_nm: -8000.0,
        z_step_nm: 100.0,
        z_count: 161,
        photons: 1e6,
        background: 5.0,
        min_separation_px: 40.0,
        margin_px: 26.0,
        seed: 11,
        noise_seed: None,
    }
}

/// The profile `ckm calibrate` makes (default parameters) from [`bead_stack_sim`] on the demo instrument.
///
/// Several test binaries start from it and it is their most expensive fixture, so it is computed once per
/// build of the sources: the first binary saves it under the target's test directory, keyed by a hash of
/// every file in `src/` and of this file, and the others load it (the way `ckm localize` loads a
/// profile). Any change to the library or to the fixture's parameters gives a new key.
pub fn bead_profile() -> Profile {
    let dir = Path::new(env!("CARGO_TARGET_TMPDIR"))
        .join(format!("bead-profile-{:016x}", sources_hash()));
    if let Ok(p) = Profile::load(&dir) {
        return p;
    }
    let p = bead_stack_sim();
    let stack = simulate_calibration(&Setup::demo(), &p, None, &|_| {}).expect("simulate");
    let prof = calibrated(&p, &stack);
    // Saved atomically; a binary that loses the race to save keeps its own copy.
    let _ = prof.save(&dir, false);
    prof
}

/// FNV-1a hash of the paths and contents of every file under `src/` and of this fixture file.
fn sources_hash() -> u64 {
    fn walk(dir: &Path, out: &mut Vec<PathBuf>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, out);
            } else {
                out.push(p);
            }
        }
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR"));
    let mut files = Vec::new();
    walk(&root.join("src"), &mut files);
    files.push(root.join("tests/common/mod.rs"));
    files.sort();
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    let mut eat = |bytes: &[u8]| {
        for &b in bytes {
            h ^= u64::from(b);
            h = h.wrapping_mul(0x0100_0000_01b3);
        }
    };
    for f in &files {
        eat(f
            .strip_prefix(root)
            .unwrap_or(f)
            .to_string_lossy()
            .as_bytes());
        eat(&std::fs::read(f).unwrap_or_default());
    }
    h
}

/// The profile `ckm calibrate` makes (default parameters, demo instrument) from the stack `s` simulated with `p`.
pub fn calibrated(p: &CalibrationSim, s: &Simulated) -> Profile {
    calibrate(
        &Setup::demo(),
        &frames(s),
        &ZAxis::Uniform {
            start_nm: p.z_start_nm,
            step_nm: p.z_step_nm,
        },
        &CalibrateParams::default(),
        (None, None),
        &|_, _, _| {},
    )
    .expect("calibrate")
}
