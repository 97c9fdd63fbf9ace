"""Fixtures: the real ``ckm`` binary (env CKM_BIN, else target/debug/ckm) serving on a free loopback port,
and small simulated inputs made with ``ckm simulate`` (the parameters of tests/api/fixtures.rs)."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import time
from pathlib import Path
from typing import Dict, Iterator, List

import pytest
import requests

REPO = Path(__file__).resolve().parents[3]
STACK_Z_START_NM = -6000.0
STACK_Z_STEP_NM = 200.0
MOVIE_FRAMES = 12


def ckm_bin() -> str:
    """Path of the ckm binary under test."""
    b = os.environ.get("CKM_BIN") or str(REPO / "target" / "debug" / "ckm")
    if not Path(b).is_file():
        pytest.fail(f"ckm binary not found at {b} (build it with cargo build, or set CKM_BIN)")
    return b


def run_ckm(*args: str) -> str:
    """Run the CLI; fail the test with its stderr if it fails; returns stdout."""
    p = subprocess.run([ckm_bin(), *args], capture_output=True, text=True, timeout=300)
    if p.returncode != 0:
        pytest.fail(f"ckm {' '.join(args)} failed ({p.returncode}): {p.stderr}")
    return p.stdout


def require_optional() -> bool:
    """CI sets CKM_CLIENTS_REQUIRE_ALL=1: then a missing optional package is a failure, not a skip."""
    return os.environ.get("CKM_CLIENTS_REQUIRE_ALL") == "1"


def optional_import(name: str):
    """Import ``name`` or skip (fail under CKM_CLIENTS_REQUIRE_ALL=1)."""
    if require_optional():
        return __import__(name, fromlist=["_"])
    return pytest.importorskip(name)


@pytest.fixture(scope="session")
def data(tmp_path_factory) -> Dict[str, Path]:
    """stack.tif / setup.json (bead z-stack) and movie.tif, simulated once per test run."""
    d = tmp_path_factory.mktemp("sim")
    run_ckm(
        "simulate", "calibration", "--out", str(d / "cal"), "--channel-px", "128x128", "--beads", "8",
        "--min-separation-px", "40", "--margin-px", "24", f"--z-start-nm={STACK_Z_START_NM}",
        f"--z-step-nm={STACK_Z_STEP_NM}", "--z-count", "61", "--photons", "1e6",
    )
    run_ckm(
        "simulate", "movie", "--out", str(d / "mov"), "--channel-px", "128x128", "--frames", str(MOVIE_FRAMES),
        "--density-per-um2", "0.005", "--margin-px", "20", "--z-min-nm=-5000", "--z-max-nm=5000",
    )
    return {
        "stack": d / "cal" / "stack.tif",
        "setup": d / "cal" / "setup.json",
        "movie": d / "mov" / "movie.tif",
        "dir": d,
    }


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """A ``ckm serve`` child process on 127.0.0.1 (terminated by :meth:`stop`)."""

    def __init__(self, data_dir: Path, extra: List[str]) -> None:
        self.data_dir = data_dir
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = open(data_dir.parent / f"serve-{self.port}.log", "wb")
        self.proc = subprocess.Popen(
            [ckm_bin(), "serve", "--addr", f"127.0.0.1:{self.port}", "--data", str(data_dir), *extra],
            stdout=self.log, stderr=subprocess.STDOUT, env={**os.environ, "RUST_LOG": "warn"},
        )
        t0 = time.monotonic()
        while time.monotonic() - t0 < 30:
            if self.proc.poll() is not None:
                raise RuntimeError(f"ckm serve exited with {self.proc.returncode}")
            try:
                if requests.get(self.url + "/healthz", timeout=2).status_code == 200:
                    return
            except requests.RequestException:
                pass
            time.sleep(0.05)
        self.stop()
        raise RuntimeError("ckm serve did not become ready in 30 s")

    def profile_dir(self, cal_id: str) -> Path:
        """Where the server keeps a calibration's profile (for running ``ckm localize`` on it)."""
        return self.data_dir / "calibrations" / cal_id

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()


@pytest.fixture(scope="session")
def server(tmp_path_factory) -> Iterator[Server]:
    """One server for the whole run (2 workers)."""
    s = Server(tmp_path_factory.mktemp("serve") / "data", ["--workers", "2"])
    yield s
    s.stop()


@pytest.fixture(scope="session")
def client(server):
    from ckm_client import Client

    return Client(server.url)


@pytest.fixture(scope="session")
def calibration(client, data):
    """A done calibration of the simulated stack (uploaded from its path, setup from its file)."""
    return client.calibrate(
        data["stack"], setup=data["setup"], z_start_nm=STACK_Z_START_NM, z_step_nm=STACK_Z_STEP_NM, timeout_s=300
    )


@pytest.fixture(scope="session")
def cli_table(server, calibration, data) -> Dict[str, object]:
    """``ckm localize`` of the same movie with the server's profile: the CSV text and the JSON table."""
    out = data["dir"] / "cli"
    out.mkdir(exist_ok=True)
    prof = str(server.profile_dir(calibration.id))
    run_ckm("localize", str(data["movie"]), "--calibration", prof, "--out", str(out / "locs.csv"))
    run_ckm("localize", str(data["movie"]), "--calibration", prof, "--out", str(out / "locs.json"))
    return {
        "csv_path": out / "locs.csv",
        "csv": (out / "locs.csv").read_bytes(),
        "json": json.loads((out / "locs.json").read_text()),
    }


@pytest.fixture(scope="session")
def cli_table_mle(server, calibration, data) -> Dict[str, object]:
    """``ckm localize --method spline-mle`` of the movie with the server's profile (CSV and JSON table)."""
    out = data["dir"] / "cli-mle"
    out.mkdir(exist_ok=True)
    prof = str(server.profile_dir(calibration.id))
    for name in ("locs.csv", "locs.json"):
        run_ckm("localize", str(data["movie"]), "--calibration", prof, "--method", "spline-mle", "--out", str(out / name))
    return {
        "csv_path": out / "locs.csv",
        "csv": (out / "locs.csv").read_bytes(),
        "json": json.loads((out / "locs.json").read_text()),
    }


DEMO_CALIBRATION = REPO / "calib" / "demo"


@pytest.fixture(scope="session")
def demo_calibration(client):
    """calib/demo imported into the server (POST /v1/calibrations:import of a tar of its files)."""
    return client.import_calibration(DEMO_CALIBRATION)


@pytest.fixture(scope="session")
def scene(data) -> Dict[str, Path]:
    """A small tilted textured scene (ckm simulate scene, the demo instrument) and its truth images."""
    d = data["dir"] / "scene"
    run_ckm("simulate", "scene", "--out", str(d), "--tilt-nm", "4000", "--bump-nm", "0", "--layer-nm", "200")
    return {"frame": d / "frame.tif", "depth_truth": d / "depth_truth.tif", "texture": d / "texture_truth.tif", "dir": d}
