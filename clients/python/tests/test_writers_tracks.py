"""ThunderSTORM CSV and Picasso HDF5 writers (read back by locan and Picasso), and link_tracks."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from conftest import MOVIE_FRAMES, optional_import
from test_service import assert_same_table

from ckm_client import (
    COLUMNS,
    from_json_table,
    from_thunderstorm_csv,
    link_tracks,
    picasso_locs,
    to_picasso_hdf5,
    to_thunderstorm_csv,
)

PIXEL_NM = 162.5  # the simulated instrument's pixel (setup.json)


@pytest.fixture(scope="module")
def table(cli_table):
    return from_json_table(cli_table["json"])


def test_thunderstorm_csv_round_trip_and_header(table, cli_table, tmp_path):
    p = tmp_path / "t.csv"
    to_thunderstorm_csv(table, p)
    text = p.read_text()
    # Same header line as the server's / CLI's CSV, frames written 1-based.
    assert text.splitlines()[0] == cli_table["csv"].decode().splitlines()[0]
    assert_same_table(from_thunderstorm_csv(p), table)
    raw = pd.read_csv(p)
    assert (raw["frame"].to_numpy() == table["frame"].to_numpy() + 1).all()
    # Non-finite values are spelled as Java / ThunderSTORM read them.
    t2 = table.head(3).copy()
    t2.loc[0, "chi2"] = np.inf
    t2.loc[1, "chi2"] = -np.inf
    t2.loc[2, "chi2"] = np.nan
    to_thunderstorm_csv(t2, p)
    body = p.read_text()
    assert ",Infinity," in body and ",-Infinity," in body and ",NaN," in body
    back = from_thunderstorm_csv(p)
    assert back["chi2"].iloc[0] == np.inf and back["chi2"].iloc[1] == -np.inf and np.isnan(back["chi2"].iloc[2])


def test_locan_reads_the_csv(table, tmp_path):
    locan = optional_import("locan")
    p = tmp_path / "t.csv"
    to_thunderstorm_csv(table, p)
    ld = locan.load_thunderstorm_file(p)
    d = ld.data  # locan keeps positions and intensities as float32: equal to the float32 rounding
    assert len(d) == len(table)
    np.testing.assert_allclose(d["position_x"].to_numpy(), table["x"].to_numpy(), rtol=1e-7)
    np.testing.assert_allclose(d["position_y"].to_numpy(), table["y"].to_numpy(), rtol=1e-7)
    np.testing.assert_allclose(d["position_z"].to_numpy(), table["z"].to_numpy(), rtol=1e-7)
    np.testing.assert_array_equal(d["frame"].to_numpy(), table["frame"].to_numpy() + 1)
    np.testing.assert_allclose(d["intensity"].to_numpy(), table["intensity"].to_numpy(), rtol=1e-7)
    # locan's ThunderSTORM reader also reads the server's own CSV.
    assert ld.coordinate_keys == ["position_x", "position_y", "position_z"]


def test_picasso_hdf5_layout(table, tmp_path):
    h5py = optional_import("h5py")
    yaml = optional_import("yaml")
    p = tmp_path / "locs.hdf5"
    side = to_picasso_hdf5(table, p, PIXEL_NM, width_px=128, height_px=128, n_frames=MOVIE_FRAMES)
    assert side == str(tmp_path / "locs.yaml")
    with h5py.File(p, "r") as f:
        locs = f["locs"][...]
    # Picasso's documented localisation dtype: frame uint32, x, y, photons, sx, sy, bg, lpx, lpy float32;
    # 3D: z (nm) and lpz (nm).
    for name, kind in [("frame", "u4"), ("x", "f4"), ("y", "f4"), ("photons", "f4"), ("sx", "f4"),
                       ("sy", "f4"), ("bg", "f4"), ("lpx", "f4"), ("lpy", "f4"), ("z", "f4"), ("lpz", "f4")]:
        assert locs.dtype[name] == np.dtype("<" + kind), name
    assert len(locs) == len(table)
    np.testing.assert_array_equal(locs["frame"], table["frame"].to_numpy())
    np.testing.assert_allclose(locs["x"], table["x"] / PIXEL_NM - 0.5, rtol=1e-6)
    np.testing.assert_allclose(locs["y"], table["y"] / PIXEL_NM - 0.5, rtol=1e-6)
    np.testing.assert_allclose(locs["z"], table["z"], rtol=1e-6)
    np.testing.assert_allclose(locs["lpx"], table["uncertainty_x"] / PIXEL_NM, rtol=1e-6)
    np.testing.assert_allclose(locs["photons"], table["intensity"], rtol=1e-6)
    docs = list(yaml.safe_load_all(open(side)))
    assert docs[0]["Width"] == 128 and docs[0]["Height"] == 128 and docs[0]["Frames"] == MOVIE_FRAMES
    assert docs[1]["Pixelsize"] == PIXEL_NM
    # Rows with a non-finite position are dropped (Picasso drops them on load too).
    t2 = table.copy()
    t2.loc[0, "z"] = np.nan
    assert len(picasso_locs(t2, PIXEL_NM)) == len(table) - 1


def test_picasso_reads_the_hdf5(table, tmp_path):
    pio = optional_import("picasso.io")
    p = tmp_path / "locs.hdf5"
    to_picasso_hdf5(table, p, PIXEL_NM, width_px=128, height_px=128, n_frames=MOVIE_FRAMES)
    locs, info = pio.load_locs(str(p))
    locs = pd.DataFrame(locs) if not isinstance(locs, pd.DataFrame) else locs
    assert len(locs) == len(table), "Picasso dropped localisations (its sanity checks failed)"
    np.testing.assert_array_equal(locs["frame"].to_numpy(), table["frame"].to_numpy())
    np.testing.assert_allclose(locs["x"].to_numpy(), table["x"] / PIXEL_NM - 0.5, rtol=1e-6)
    np.testing.assert_allclose(locs["z"].to_numpy(), table["z"], rtol=1e-6)
    assert any(d.get("Pixelsize") == PIXEL_NM for d in info)


def synthetic_tracks():
    """Three particles at constant velocity (nm/frame) far apart, one of them missing in frame 4."""
    rows = []
    vel = {0: (30.0, -20.0, 50.0), 1: (-10.0, 40.0, -25.0), 2: (0.0, 15.0, 5.0)}
    start = {0: (1000.0, 1000.0, -500.0), 1: (8000.0, 2000.0, 0.0), 2: (4000.0, 9000.0, 1000.0)}
    for f in range(10):
        for p in range(3):
            if p == 2 and f == 4:
                continue
            x0, y0, z0 = start[p]
            u, v, w = vel[p]
            rows.append({"frame": f, "x": x0 + u * f, "y": y0 + v * f, "z": z0 + w * f, "truth": p})
    return pd.DataFrame(rows), vel


def test_link_tracks_velocities():
    optional_import("trackpy")
    df, vel = synthetic_tracks()
    tr = link_tracks(df, max_disp_nm=(200.0, 100.0), memory=1)
    assert tr["particle"].nunique() == 3
    # Each linked track is one true particle.
    assert (tr.groupby("particle")["truth"].nunique() == 1).all()
    for _, g in tr.groupby("particle"):
        u, v, w = vel[int(g["truth"].iloc[0])]
        np.testing.assert_allclose(g["u"], u, atol=1e-9)
        np.testing.assert_allclose(g["v"], v, atol=1e-9)
        np.testing.assert_allclose(g["w"], w, atol=1e-9)
    assert tr.attrs["velocity_unit"] == "nm/frame"
    # Per second with a 10 ms frame interval.
    tr_s = link_tracks(df, max_disp_nm=(200.0, 100.0), memory=1, frame_interval_s=0.01)
    g = tr_s[tr_s["truth"] == 0]
    np.testing.assert_allclose(g["u"], 3000.0, rtol=1e-9)
    # Without memory the gap splits particle 2 in two.
    assert link_tracks(df, max_disp_nm=(200.0, 100.0), memory=0)["particle"].nunique() == 4
    # A search range too small to link anything: every point its own track with NaN velocity.
    lone = link_tracks(df, max_disp_nm=1.0)
    assert lone["particle"].nunique() == len(df) and lone["u"].isna().all()


def test_link_tracks_accelerating_matches_numpy_gradient():
    optional_import("trackpy")
    t = np.array([0, 1, 2, 4, 5, 7, 8])  # uneven steps (memory bridges gaps)
    x = 1000.0 + 3.0 * t**2
    df = pd.DataFrame({"frame": t, "x": x, "y": np.full(len(t), 500.0), "z": np.zeros(len(t))})
    tr = link_tracks(df, max_disp_nm=200.0, memory=2)
    assert tr["particle"].nunique() == 1
    np.testing.assert_allclose(tr["u"], np.gradient(x, t.astype(float)), rtol=1e-12)
    # Second-order differences are exact for a parabola inside the track.
    np.testing.assert_allclose(tr["u"].to_numpy()[1:-1], 6.0 * t[1:-1], rtol=1e-12)


def test_trackpy_links_a_server_table_directly(table):
    trackpy = optional_import("trackpy")
    trackpy.quiet()
    linked = trackpy.link(table, search_range=(500.0, 300.0, 300.0), pos_columns=["z", "y", "x"])
    assert len(linked) == len(table) and "particle" in linked.columns
    assert set(COLUMNS) <= set(linked.columns)
    tr = link_tracks(table, max_disp_nm=(500.0, 300.0))
    assert len(tr) == len(table) and {"u", "v", "w", "particle"} <= set(tr.columns)
