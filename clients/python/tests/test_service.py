"""calibrate → localise → fetch against the real server, compared with ``ckm localize`` on the same input."""

from __future__ import annotations

import io

import numpy as np
import pandas as pd
import pytest
import tifffile
from conftest import MOVIE_FRAMES, Server, run_ckm

from ckm_client import COLUMNS, CkmError, Client, from_json_table, from_thunderstorm_csv


def assert_same_table(got: pd.DataFrame, want: pd.DataFrame) -> None:
    """Same columns, same number of rows, every value identical (NaN equal to NaN)."""
    assert list(got.columns[: len(COLUMNS)]) == COLUMNS
    assert len(got) == len(want), f"{len(got)} rows, want {len(want)}"
    for c in COLUMNS:
        a = got[c].to_numpy(float)
        b = want[c].to_numpy(float)
        same = (a == b) | (np.isnan(a) & np.isnan(b))
        assert same.all(), f"column {c} differs: {a[~same]} vs {b[~same]}"


def test_calibration_summary(calibration, client):
    assert calibration.state == "done"
    s = calibration.summary
    assert s["beads_used"] >= 4, s
    # The calibrated z range covers the simulated movie's depths (-5000..5000 nm) within the stack's range.
    lo, hi = s["usable_z_range_nm"]
    assert -6100 < lo < -4000 and 4000 < hi < 6100, (lo, hi)
    assert any(c.id == calibration.id for c in client.calibrations())


def test_job_from_array_equals_cli(client, calibration, data, cli_table):
    frames = tifffile.imread(data["movie"])
    assert frames.shape == (MOVIE_FRAMES, 128, 256) and frames.dtype == np.uint16
    job = client.localize(frames, calibration)
    assert job.state == "queued" and job.info["frames_total"] == MOVIE_FRAMES
    job.wait(progress=True, timeout_s=300)
    assert job.info["frames_done"] == MOVIE_FRAMES
    df = job.localizations()
    want = from_json_table(cli_table["json"])
    assert len(want) >= 8, f"too few localisations ({len(want)}) for a meaningful comparison"
    assert job.info["localizations"] == len(want)
    assert_same_table(df, want)
    # dtypes and conventions: frame 0-based ints, x, y, z in nm inside the 128 × 162.5 nm channel.
    assert df["frame"].dtype == np.int64 and df["frame"].min() >= 0 and df["frame"].max() < MOVIE_FRAMES
    assert (df["id"].to_numpy() == np.arange(1, len(df) + 1)).all()
    assert df["x"].between(0, 128 * 162.5).all() and df["y"].between(0, 128 * 162.5).all()
    assert df["z"].between(-6500, 6500).all()
    assert df.attrs["units"]["x"] == "nm"
    assert df.attrs["metadata"]["counts"]["localizations"] == len(df)
    # The raw CSV is byte-identical to the CLI's, and parses to the same table (1-based → 0-based frames).
    assert job.csv() == cli_table["csv"]
    assert_same_table(from_thunderstorm_csv(job.csv()), want)
    assert_same_table(from_thunderstorm_csv(cli_table["csv_path"]), want)


def test_job_from_path_with_options_and_frame_filter(client, calibration, data, cli_table):
    job = client.localize(data["movie"], calibration.id, lateral="weighted", threshold_sigma=6.0).wait()
    df = job.localizations()
    assert_same_table(df, from_json_table(cli_table["json"]))
    part = job.localizations(frames=(2, 5))
    assert_same_table(part, df[df["frame"].between(2, 5)].reset_index(drop=True))
    assert len(part) < len(df)
    # frame_range (1-based inclusive, as ckm localize --frames) limits the work.
    job2 = client.localize(data["movie"], calibration, frame_range="3:6").wait()
    assert job2.info["frames_total"] == 4
    d2 = job2.localizations()
    assert d2["frame"].between(2, 5).all() and len(d2) > 0


def test_render_equals_cli(client, calibration, data, cli_table, tmp_path):
    from PIL import Image

    job = client.localize(data["movie"], calibration).wait()
    img = job.render(pixel_nm=50)
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] in (3, 4)
    assert job.render_png(pixel_nm=50)[:8] == b"\x89PNG\r\n\x1a\n"
    # The same pixels as `ckm render` of the CLI's table.
    out = tmp_path / "cli.png"
    run_ckm("render", str(cli_table["csv_path"]), "--out", str(out), "--pixel-nm", "50")
    with Image.open(out) as im:
        want = np.asarray(im)
    assert img.shape == want.shape and (img == want).all()
    assert img[..., :3].max() > 0, "the render is black"
    assert job.render(pixel_nm=100).shape[0] < img.shape[0]


def test_session_push_equals_cli(client, calibration, data, cli_table):
    frames = tifffile.imread(data["movie"])
    want = from_json_table(cli_table["json"])
    with client.session(calibration) as s:
        assert s.frame_shape == (128, 256)
        a = s.push(frames[:4])  # raw little-endian u16
        b = s.push(frames[4:5][0])  # one 2-D frame
        c = s.push(frames[5:].astype(np.float32))  # TIFF (float32) via tifffile
        live = pd.concat([a, b, c], ignore_index=True)
        assert_same_table(live, want)
        assert a["frame"].max() <= 3 and (c["frame"] >= 5).all()
        since = s.localizations(since_frame=5)
        assert_same_table(since, c.reset_index(drop=True))
    job = s.job
    assert job is not None
    assert_same_table(job.refresh().localizations(), want)


def test_errors_carry_problem_json(client, calibration, data):
    with pytest.raises(CkmError) as e:
        client.calibration("00000000-0000-4000-8000-000000000000")
    assert e.value.status == 404 and e.value.type == "/problems/not-found"
    assert e.value.problem["status"] == 404 and "no calibration" in e.value.detail.lower()
    with pytest.raises(CkmError) as e:
        client.job("not-a-uuid")
    assert e.value.status == 400
    # Wrong frame size: 422 with the sizes in the detail.
    with pytest.raises(CkmError) as e:
        client.localize(np.zeros((3, 64, 64), np.uint16), calibration)
    assert e.value.status == 422 and "64" in e.value.detail
    # A corrupt TIFF.
    with pytest.raises(CkmError) as e:
        client.localize(b"II*\x00garbage", calibration)
    assert 400 <= e.value.status < 500 and e.value.detail
    # An unknown option.
    with pytest.raises(CkmError) as e:
        client.localize(data["movie"], calibration, colour="blue")
    assert e.value.status == 400 and "colour" in e.value.detail
    with pytest.raises(CkmError) as e:
        client.session(calibration).push(np.zeros((1, 10, 10), np.uint16))
    assert e.value.status == 422
    # A job that cannot be fetched yet / a bad argument never reaches the server.
    with pytest.raises(ValueError):
        client.localize(np.zeros((2, 3, 4, 5), np.uint16), calibration)
    # Nobody listening: a CkmError too, not a raw requests exception.
    with pytest.raises(CkmError):
        Client("http://127.0.0.1:9", timeout_s=2).health()


def test_bearer_token(tmp_path, data):
    tok = tmp_path / "token"
    tok.write_text("s3cret-token\n")
    s = Server(tmp_path / "data", ["--token-file", str(tok), "--workers", "1"])
    try:
        assert Client(s.url).health()  # /healthz needs no token
        with pytest.raises(CkmError) as e:
            Client(s.url).calibrations()
        assert e.value.status == 401
        with pytest.raises(CkmError) as e:
            Client(s.url, token="wrong").calibrations()
        assert e.value.status == 401
        assert Client(s.url, token="s3cret-token").calibrations() == []
    finally:
        s.stop()


def test_numpy_upload_is_a_multipage_tiff():
    from ckm_client.client import _write_tiff

    a = np.arange(3 * 5 * 7, dtype=np.uint16).reshape(3, 5, 7)
    buf = io.BytesIO()
    _write_tiff(a, buf)
    with tifffile.TiffFile(io.BytesIO(buf.getvalue())) as t:
        assert len(t.pages) == 3
        assert (t.asarray() == a).all()
