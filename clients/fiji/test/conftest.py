"""The Fiji suite reuses the Python suite's fixtures (real ckm serve, simulated data, calibration)."""

import importlib.util
import sys
from pathlib import Path

_path = Path(__file__).resolve().parents[2] / "python" / "tests" / "conftest.py"
_spec = importlib.util.spec_from_file_location("ckm_server_fixtures", _path)
_mod = importlib.util.module_from_spec(_spec)
sys.modules["ckm_server_fixtures"] = _mod
_spec.loader.exec_module(_mod)

from ckm_server_fixtures import (  # noqa: E402,F401  (fixtures are found by name)
    calibration,
    cli_table,
    cli_table_mle,
    client,
    data,
    server,
)
