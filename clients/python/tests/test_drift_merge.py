"""``job.merge()`` / ``job.drift()`` against the real server, compared with ``ckm merge`` / ``ckm drift`` on the
same table. The fixture movie has only a few localisations: enough to merge, too few for a drift estimate,
which must be a clear 422 (the CLI refuses the same table)."""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest
from conftest import ckm_bin, run_ckm

from ckm_client import CkmError, from_json_table


@pytest.fixture(scope="module")
def done_job(client, calibration, data):
    return client.localize(data["movie"], calibration).wait(timeout_s=300)


def test_merge_equals_cli(done_job, cli_table, data):
    df = done_job.merge(max_gap_frames=1)
    out = data["dir"] / "cli-merged.json"
    run_ckm("merge", str(cli_table["csv_path"]), "--out", str(out), "--max-gap-frames", "1")
    want = from_json_table(json.loads(out.read_text()))
    assert len(df) == len(want) and 0 < len(df) <= len(done_job.localizations())
    for c in ["frame", "x", "y", "z", "intensity", "uncertainty_x", "uncertainty_z", "n_frames", "n_locs"]:
        a, b = df[c].to_numpy(float), want[c].to_numpy(float)
        assert ((a == b) | (np.isnan(a) & np.isnan(b))).all(), f"column {c}: {a} vs {b}"
    assert df["n_locs"].sum() == len(done_job.localizations())
    assert df.attrs["merge"]["events"] == len(df)


def test_drift_on_too_few_localisations_is_a_clear_error(done_job, cli_table, data):
    with pytest.raises(CkmError) as e:
        done_job.drift()
    assert e.value.status == 422, e.value
    assert "drift" in e.value.detail, e.value.detail
    p = subprocess.run(
        [ckm_bin(), "drift", str(cli_table["csv_path"]), "--out", str(data["dir"] / "cli-drift.csv")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode != 0, p.stdout


def test_drift_rejects_bad_options(done_job):
    with pytest.raises(CkmError) as e:
        done_job.drift(method="magic")
    assert e.value.status == 422 and "method" in e.value.detail
    with pytest.raises(CkmError) as e:
        done_job.drift(segment_frame=10)
    assert e.value.status == 400 and "unknown field" in e.value.detail
