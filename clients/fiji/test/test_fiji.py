"""The "CKM Localize" ImageJ plugin, run headless from a macro against the real server: the Results table
must hold the server's CSV (same ThunderSTORM headings, rows and values) and the render must open."""

from __future__ import annotations

import csv
import io
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest
from ckm_server_fixtures import MOVIE_FRAMES, run_ckm

HERE = Path(__file__).resolve().parent
FIJI = HERE.parent
IJ_JAR = os.environ.get("IJ_JAR", "/usr/share/java/ij.jar")


@pytest.fixture(scope="module")
def plugin_jar() -> Path:
    """CKM_Client.jar: env CKM_FIJI_JAR, else built now with clients/fiji/build.sh."""
    if os.environ.get("CKM_FIJI_JAR"):
        return Path(os.environ["CKM_FIJI_JAR"])
    if not Path(IJ_JAR).is_file():
        pytest.fail(f"ij.jar not found at {IJ_JAR} (apt-get install imagej, or set IJ_JAR)")
    p = subprocess.run([str(FIJI / "build.sh"), IJ_JAR], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    return Path(p.stdout.strip().splitlines()[-1])


def run_macro(jar: Path, arg: str) -> subprocess.CompletedProcess:
    """ImageJ headless: java -Djava.awt.headless=true -cp ij.jar:CKM_Client.jar HeadlessRunner.java …"""
    return subprocess.run(
        ["java", "-Djava.awt.headless=true", "-cp", f"{IJ_JAR}{os.pathsep}{jar}", str(HERE / "HeadlessRunner.java"),
         str(jar), str(HERE / "ckm_localize.ijm"), arg],
        capture_output=True, text=True, timeout=300,
    )


def read_out(path: Path):
    info, rows = {}, []
    for line in path.read_text().splitlines():
        parts = line.split("\t")
        if parts[0] == "row":
            rows.append([float(v) for v in parts[1:] if v != ""])
        else:
            info[parts[0]] = [v for v in parts[1:] if v != ""]
    return info, np.array(rows)


def server_csv(cli_table):
    text = cli_table["csv"].decode()
    return parse_csv(text)


def parse_csv(text: str):
    r = list(csv.reader(io.StringIO(text)))
    return r[0], np.array([[float(v) for v in row] for row in r[1:]])


@pytest.mark.parametrize("mode", ["image", "file"])
def test_results_table_matches_server_csv(plugin_jar, server, calibration, data, cli_table, tmp_path, mode):
    out = tmp_path / "out.tsv"
    p = run_macro(plugin_jar, f"{server.url}|{calibration.id}|{data['movie']}|{out}|{mode}")
    assert p.returncode == 0 and "CKM_FIJI_MACRO_DONE" in p.stdout, p.stdout + p.stderr
    assert 'installed command "CKM Localize"' in p.stdout
    info, rows = read_out(out)
    head, want = server_csv(cli_table)
    # ImageJ's row-number column " " first, then exactly the server's ThunderSTORM headings.
    assert info["headings"][1:] == head if info["headings"][0] == " " else info["headings"] == head
    assert int(info["rows"][0]) == len(want) >= 8
    assert rows.shape == want.shape
    # Values printed by the macro with 9 decimals.
    np.testing.assert_allclose(rows, want, rtol=1e-12, atol=6e-10)
    if mode == "image":
        assert int(info["frames"][0]) == MOVIE_FRAMES
    # The rendered PNG opened as an RGB image of the server's render size (50 nm pixels).
    title, w, h, depth = info["render"]
    assert title.startswith("CKM render ") and depth == "24"
    png = tmp_path / "cli.png"
    run_ckm("render", str(cli_table["csv_path"]), "--out", str(png), "--pixel-nm", "50")
    from PIL import Image

    with Image.open(png) as im:
        assert (int(w), int(h)) == im.size


def test_spline_mle_method_reaches_the_server(plugin_jar, server, calibration, data, cli_table, cli_table_mle, tmp_path):
    """method=spline-mle in the macro options: the Results table equals `ckm localize --method spline-mle`."""
    out = tmp_path / "out.tsv"
    p = run_macro(plugin_jar, f"{server.url}|{calibration.id}|{data['movie']}|{out}|image|spline-mle")
    assert p.returncode == 0 and "CKM_FIJI_MACRO_DONE" in p.stdout, p.stdout + p.stderr
    assert "(spline-mle)" in p.stdout
    info, rows = read_out(out)
    head, want = parse_csv(cli_table_mle["csv"].decode())
    assert int(info["rows"][0]) == len(want) >= 8
    assert rows.shape == want.shape
    np.testing.assert_allclose(rows, want, rtol=1e-12, atol=6e-10)
    # The method really changed the fit: the Gaussian table differs in value.
    _, gauss = server_csv(cli_table)
    assert gauss.shape != want.shape or not np.allclose(gauss, want), "spline-mle gave the Gaussian table"
    # A bad method is refused by the plugin before anything is sent.
    p = run_macro(plugin_jar, f"{server.url}|{calibration.id}|{data['movie']}|{tmp_path / 'x.tsv'}|file|simplex")
    assert "CKM Localize: error: " in p.stdout + p.stderr and "method must be gaussian or spline-mle" in p.stdout + p.stderr


def test_server_error_reaches_the_macro(plugin_jar, server, data, tmp_path):
    out = tmp_path / "out.tsv"
    bogus = "00000000-0000-4000-8000-000000000000"
    p = run_macro(plugin_jar, f"{server.url}|{bogus}|{data['movie']}|{out}|file")
    text = p.stdout + p.stderr
    # The problem+json detail is logged and the macro is aborted (no table written, no completion marker).
    assert "CKM Localize: error: 404" in text and f"no calibration {bogus}" in text, text
    assert "CKM_FIJI_MACRO_DONE" not in text
    assert not out.exists() or "rows" not in out.read_text()
