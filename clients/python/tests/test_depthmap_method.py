"""Depth maps (``Client.depthmap``) and the localisation ``method`` option against the real server, each
compared with the CLI (``ckm depthmap``, ``ckm localize --method spline-mle``) on the same input."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
import tifffile
from conftest import DEMO_CALIBRATION, run_ckm
from test_service import assert_same_table

from ckm_client import CkmError, from_json_table, from_thunderstorm_csv

SWEEP = {"z_min_nm": -3000, "z_max_nm": 3000, "z_step_nm": 500, "sigma_px": 4, "nsr": 2e-3}


@pytest.fixture(scope="module")
def cli_depthmap(scene, tmp_path_factory):
    """``ckm depthmap`` of the scene frame with calib/demo and SWEEP: the output directory."""
    out = tmp_path_factory.mktemp("depthmap-cli")
    args = [f"--{k.replace('_', '-')}={v}" for k, v in SWEEP.items()]
    run_ckm("depthmap", str(scene["frame"]), "--calibration", str(DEMO_CALIBRATION), "--out", str(out), *args)
    return out


def test_depthmap_arrays_equal_the_cli_tiffs(client, demo_calibration, scene, cli_depthmap):
    assert demo_calibration.state == "done"
    dm = client.depthmap(scene["frame"], demo_calibration, **SWEEP)
    assert dm.state == "queued"
    dm.wait(timeout_s=300)
    for name, arr in (("depth", dm.depth()), ("intensity", dm.intensity()), ("confidence", dm.confidence())):
        want = tifffile.imread(cli_depthmap / f"{name}.tif")
        assert arr.dtype == np.float32 and arr.shape == want.shape == (128, 128), name
        assert np.array_equal(arr, want, equal_nan=True), f"{name} differs from ckm depthmap"
    # The raw bytes too, and the summary apart from the wall time.
    assert dm.file("preview.png") == (cli_depthmap / "preview.png").read_bytes()
    want = json.loads((cli_depthmap / "summary.json").read_text())
    got = dict(dm.summary)
    assert got.pop("seconds") > 0
    want.pop("seconds")
    assert got == want
    assert len(got["depths_nm"]) == 13 and got["depths_nm"][0] == -3000
    # Sanity against the simulator's truth: confident, textured pixels within a few hundred nm.
    truth = tifffile.imread(scene["depth_truth"])
    tex = tifffile.imread(scene["texture"])
    d, c = dm.depth(), dm.confidence()
    m = np.zeros_like(c, bool)
    m[16:-16, 16:-16] = True
    m &= (c >= 0.5) & (tex >= 0.999)
    assert m.sum() > 0.3 * 96 * 96
    rms = float(np.sqrt(np.mean((d[m] - truth[m]) ** 2)))
    assert rms < 400, rms
    img = dm.preview()
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] == 3


def test_depthmap_from_array_and_errors(client, demo_calibration, scene, cli_depthmap):
    frame = tifffile.imread(scene["frame"])
    assert frame.dtype == np.float32 and frame.shape == (128, 256)
    dm = client.depthmap(frame, demo_calibration.id, wait=True, **SWEEP)
    assert np.array_equal(dm.depth(), tifffile.imread(cli_depthmap / "depth.tif"), equal_nan=True)
    same = client.depthmap_by_id(dm.id)
    assert same.state == "done" and same.summary["size_px"] == [128, 128]
    dm.delete()
    with pytest.raises(CkmError) as e:
        dm.refresh()
    assert e.value.status == 404
    # Wrong frame size, depth range outside the calibration, a bad parameter, an unknown calibration.
    with pytest.raises(CkmError) as e:
        client.depthmap(np.zeros((64, 64), np.uint16), demo_calibration)
    assert e.value.status == 422 and "256×128" in e.value.detail
    with pytest.raises(CkmError) as e:
        client.depthmap(frame, demo_calibration, z_min_nm=-20000)
    assert e.value.status == 422 and "outside the calibrated planes" in e.value.detail
    with pytest.raises(CkmError) as e:
        client.depthmap(frame, demo_calibration, nsr="sometimes")
    assert e.value.status == 400 and "nsr" in e.value.detail
    with pytest.raises(CkmError) as e:
        client.depthmap(frame, "00000000-0000-4000-8000-000000000000")
    assert e.value.status == 404
    with pytest.raises(ValueError):
        client.depthmap(np.zeros((2, 128, 256), np.uint16), demo_calibration)


def test_spline_mle_job_and_session_equal_the_cli(client, calibration, data, cli_table, cli_table_mle):
    want = from_json_table(cli_table_mle["json"])
    assert len(want) >= 8, f"too few localisations ({len(want)})"
    job = client.localize(data["movie"], calibration, method="spline-mle").wait(timeout_s=300)
    assert job.info["params"]["localize"]["method"] == "spline-mle"
    assert_same_table(job.localizations(), want)
    assert job.csv() == cli_table_mle["csv"]
    assert_same_table(from_thunderstorm_csv(job.csv()), want)
    # It is a different estimator: the Gaussian table is not the same.
    gauss = from_json_table(cli_table["json"])
    assert len(gauss) != len(want) or not np.allclose(gauss["z"].to_numpy(float), want["z"].to_numpy(float))
    # Sessions accept it too.
    frames = tifffile.imread(data["movie"])
    with client.session(calibration, method="spline-mle") as s:
        live = pd.concat([s.push(frames[:6]), s.push(frames[6:])], ignore_index=True)
    assert_same_table(live, want)
    with pytest.raises(CkmError) as e:
        client.localize(data["movie"], calibration, method="simplex")
    assert e.value.status == 400 and "spline-mle" in e.value.detail
