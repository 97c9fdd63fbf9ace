"""``Client.design`` (``POST /v1/design``) against the real server, compared with ``ckm design --json``."""

from __future__ import annotations

import json

import numpy as np
import pytest
from conftest import run_ckm

from ckm_client import CkmError
from ckm_client.client import design_frame

GRID = {"z_min_nm": -4000, "z_max_nm": 4000, "z_step_nm": 2000, "poisson_only": True}


def test_design_frame_equals_the_cli(client):
    df = client.design([2, 3], [4000, 8000, 12000], **GRID)
    out = run_ckm(
        "design", "--alpha-waves", "2,3", "--separation-nm", "4000,8000,12000", "--z-min-nm=-4000",
        "--z-max-nm", "4000", "--z-step-nm", "2000", "--poisson-only", "--json",
    )
    doc = json.loads(out)
    want = design_frame(doc)
    assert list(df.columns) == list(want.columns)
    assert len(df) == 6
    for c in df.columns:
        a, b = df[c].to_numpy(), want[c].to_numpy()
        if a.dtype == bool:
            assert (a == b).all(), c
        else:
            assert np.array_equal(a.astype(float), b.astype(float), equal_nan=True), c
    # α-major order, one optimum, on the Pareto front, with the least mean σz.
    assert list(df["alpha_waves"]) == [2, 2, 2, 3, 3, 3]
    assert df["optimum"].sum() == 1
    best = df[df["optimum"]].iloc[0]
    assert best["pareto"] and best["sigma_z_nm"] == df["sigma_z_nm"].min()
    assert df.attrs["optimum"]["alpha_waves"] == best["alpha_waves"]
    assert df.attrs["conditions"]["z_step_nm"] == 2000
    # Responsivity grows with the separation at fixed α (disparity ∝ δ/α).
    for _, g in df.groupby("alpha_waves"):
        assert np.all(np.diff(g["responsivity"].to_numpy()) > 0)


def test_design_rejects_bad_values(client):
    with pytest.raises(CkmError) as e:
        client.design([3], [-1000])
    assert e.value.status == 422
