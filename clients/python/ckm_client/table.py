"""The CKM localisation table as a pandas DataFrame (docs/conventions.md).

One row per localisation; columns (units): ``id`` (1-based row id), ``frame`` (**0-based**, as Picasso and
trackpy count), ``x, y, z`` (nm, object side; x, y in the reference channel, z in the calibration stack's
axial frame), ``sigma1, sigma2`` (nm), ``intensity`` (photoelectrons, both channels), ``offset, bkgstd``
(photoelectrons per pixel), ``chi2``, ``uncertainty_xy, uncertainty_z, uncertainty_x, uncertainty_y`` (nm),
``disparity`` (nm) and ``status`` (0 = converged, see ``df.attrs["metadata"]["status_codes"]``).
Non-finite values are NaN.
"""

from __future__ import annotations

import io
from typing import Any, Dict, Iterable, List, Mapping

import numpy as np
import pandas as pd

#: Column names of the localisation table, in order (docs/conventions.md).
COLUMNS: List[str] = [
    "id",
    "frame",
    "x",
    "y",
    "z",
    "sigma1",
    "sigma2",
    "intensity",
    "offset",
    "bkgstd",
    "chi2",
    "uncertainty_xy",
    "uncertainty_z",
    "uncertainty_x",
    "uncertainty_y",
    "disparity",
    "status",
]

#: Unit of each column ("" = dimensionless).
UNITS: Dict[str, str] = {
    "id": "",
    "frame": "",
    "x": "nm",
    "y": "nm",
    "z": "nm",
    "sigma1": "nm",
    "sigma2": "nm",
    "intensity": "photon",
    "offset": "photon",
    "bkgstd": "photon",
    "chi2": "",
    "uncertainty_xy": "nm",
    "uncertainty_z": "nm",
    "uncertainty_x": "nm",
    "uncertainty_y": "nm",
    "disparity": "nm",
    "status": "",
}

#: ThunderSTORM CSV header text of each column (``"x [nm]"`` …).
CSV_HEADERS: Dict[str, str] = {c: (f"{c} [{u}]" if u else c) for c, u in UNITS.items()}

_INT_COLUMNS = ("id", "frame", "status")


def _typed(df: pd.DataFrame) -> pd.DataFrame:
    """Integer dtypes for id/frame/status, float64 for the rest; columns in COLUMNS order first."""
    for c in COLUMNS:
        if c not in df.columns:
            raise ValueError(f"localisation table has no column {c!r} (columns: {list(df.columns)})")
    for c in df.columns:
        if c in _INT_COLUMNS:
            df[c] = df[c].astype(np.int64)
        else:
            df[c] = df[c].astype(np.float64)
    extra = [c for c in df.columns if c not in COLUMNS]
    return df[COLUMNS + extra]


def empty_table() -> pd.DataFrame:
    """An empty localisation table with the right columns and dtypes."""
    return _typed(pd.DataFrame({c: [] for c in COLUMNS}))


def from_json_table(obj: Mapping[str, Any]) -> pd.DataFrame:
    """DataFrame from the server's JSON table ``{columns, units, rows, metadata}`` (frames already 0-based).

    JSON ``null`` (the server's encoding of a non-finite value) becomes NaN; ``metadata`` and ``units`` go
    to ``df.attrs``.
    """
    cols = list(obj["columns"])
    rows = obj.get("rows") or []
    if rows:
        arr = np.array([[np.nan if v is None else v for v in r] for r in rows], dtype=np.float64)
        df = pd.DataFrame(arr, columns=cols)
    else:
        df = pd.DataFrame({c: [] for c in cols})
    df = _typed(df)
    df.attrs["units"] = dict(obj.get("units") or UNITS)
    df.attrs["metadata"] = dict(obj.get("metadata") or {})
    return df


def from_ndjson(lines: Iterable[Mapping[str, Any]]) -> pd.DataFrame:
    """DataFrame from NDJSON objects (one localisation each, frames 0-based, ``null`` = NaN)."""
    recs = list(lines)
    if not recs:
        return empty_table()
    df = pd.DataFrame.from_records(
        [{k: (np.nan if v is None else v) for k, v in r.items()} for r in recs]
    )
    return _typed(df)


def from_thunderstorm_csv(data: Any) -> pd.DataFrame:
    """DataFrame from a ThunderSTORM CSV (path, bytes or text stream); frames converted from 1- to 0-based.

    Reads CKM's ``NaN``/``Infinity``/``-Infinity`` spellings; headers are mapped back to the column names
    (``"x [nm]"`` → ``x``); extra columns are kept under their header text.
    """
    if isinstance(data, (bytes, bytearray)):
        data = io.BytesIO(data)
    # pandas' parser reads NaN, Infinity and -Infinity (CKM's spellings) as float NaN/±inf.
    df = pd.read_csv(data)
    back = {h: c for c, h in CSV_HEADERS.items()}
    df = df.rename(columns=lambda h: back.get(str(h).strip(), str(h).strip()))
    df = _typed(df)
    df["frame"] = df["frame"] - 1
    return df

