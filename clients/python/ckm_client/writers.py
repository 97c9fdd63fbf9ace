"""Writers for other SMLM software: ThunderSTORM CSV (Fiji, locan, …) and Picasso HDF5 + YAML."""

from __future__ import annotations

import csv
import os
from typing import Any, Dict, Mapping, Optional, Union

import numpy as np
import pandas as pd

from .table import COLUMNS, CSV_HEADERS

PathLike = Union[str, "os.PathLike[str]"]

#: Picasso's ``/locs`` fields written by :func:`to_picasso_hdf5` with their dtypes (Picasso's own: frame
#: uint32, everything else float32). x, y, sx, sy, lpx, lpy are in camera pixels; z and lpz in nm.
PICASSO_DTYPE = np.dtype(
    [
        ("frame", "<u4"),
        ("x", "<f4"),
        ("y", "<f4"),
        ("z", "<f4"),
        ("photons", "<f4"),
        ("sx", "<f4"),
        ("sy", "<f4"),
        ("bg", "<f4"),
        ("lpx", "<f4"),
        ("lpy", "<f4"),
        ("lpz", "<f4"),
        ("ellipticity", "<f4"),
        ("disparity", "<f4"),
        ("status", "<u4"),
    ]
)


def _csv_cell(v: float) -> str:
    """A float as ThunderSTORM / Java reads it: shortest round-trip decimal, NaN, Infinity, -Infinity."""
    if np.isnan(v):
        return "NaN"
    if np.isinf(v):
        return "Infinity" if v > 0 else "-Infinity"
    return repr(float(v))


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def to_thunderstorm_csv(df: pd.DataFrame, path: PathLike) -> None:
    """Write a localisation table as ThunderSTORM CSV (docs/conventions.md headers, frames **1-based**).

    ``df`` is a table as returned by :meth:`Job.localizations` (frames 0-based); columns not in the CKM
    table follow under their own names. Written to ``path + ".tmp"`` and renamed into place.
    """
    missing = [c for c in ("frame", "x", "y") if c not in df.columns]
    if missing:
        raise ValueError(f"table lacks column(s) {missing}")
    if "id" not in df.columns:
        df = df.assign(id=np.arange(1, len(df) + 1))
    cols = [c for c in COLUMNS if c in df.columns] + [c for c in df.columns if c not in COLUMNS]
    arrays = []
    for c in cols:
        a = df[c].to_numpy()
        if c == "frame":
            a = a.astype(np.int64) + 1
        arrays.append((c in ("id", "frame", "status"), a))
    tmp = os.fspath(path) + ".tmp"
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        f.write(",".join('"' + CSV_HEADERS.get(c, str(c)) + '"' for c in cols) + "\n")
        w = csv.writer(f, quoting=csv.QUOTE_MINIMAL, lineterminator="\n")
        for i in range(len(df)):
            w.writerow(
                [
                    str(int(a[i])) if is_int else (_csv_cell(float(a[i])) if _is_number(a[i]) else str(a[i]))
                    for is_int, a in arrays
                ]
            )
    os.replace(tmp, path)


def picasso_locs(df: pd.DataFrame, pixel_size_nm: float) -> np.ndarray:
    """The table as a Picasso ``locs`` record array (:data:`PICASSO_DTYPE`), rows with non-finite x, y or z
    dropped (Picasso drops them on load too).

    Picasso puts pixel centres at integer coordinates, CKM at (c + ½)·p (docs/conventions.md), so
    ``x_px = x_nm / p − ½``. Frames stay 0-based; photons, bg in photoelectrons; lpx = uncertainty_x / p,
    lpy = uncertainty_y / p, lpz = uncertainty_z (nm); ellipticity = 1 − min(σ1, σ2) / max(σ1, σ2).
    """
    p = float(pixel_size_nm)
    if not np.isfinite(p) or p <= 0:
        raise ValueError(f"pixel_size_nm must be finite and > 0, got {pixel_size_nm}")
    keep = np.isfinite(df["x"].to_numpy(float)) & np.isfinite(df["y"].to_numpy(float))
    if "z" in df.columns:
        keep &= np.isfinite(df["z"].to_numpy(float))
    d = df[keep]
    n = len(d)

    def col(name: str, default: float = np.nan) -> np.ndarray:
        return d[name].to_numpy(float) if name in d.columns else np.full(n, default)

    s1, s2 = col("sigma1"), col("sigma2")
    with np.errstate(invalid="ignore", divide="ignore"):
        ell = 1.0 - np.minimum(s1, s2) / np.maximum(s1, s2)
    out = np.zeros(n, dtype=PICASSO_DTYPE)
    out["frame"] = d["frame"].to_numpy(np.int64)
    out["x"] = col("x") / p - 0.5
    out["y"] = col("y") / p - 0.5
    out["z"] = col("z", 0.0)
    out["photons"] = col("intensity")
    out["sx"] = s1 / p
    out["sy"] = s2 / p
    out["bg"] = col("offset")
    out["lpx"] = col("uncertainty_x") / p
    out["lpy"] = col("uncertainty_y") / p
    out["lpz"] = col("uncertainty_z")
    out["ellipticity"] = ell
    out["disparity"] = col("disparity")
    out["status"] = col("status", 0.0).astype(np.uint32)
    return out


def to_picasso_hdf5(
    df: pd.DataFrame,
    path: PathLike,
    pixel_size_nm: float,
    width_px: Optional[int] = None,
    height_px: Optional[int] = None,
    n_frames: Optional[int] = None,
    info: Optional[Mapping[str, Any]] = None,
) -> str:
    """Write ``path`` (HDF5, dataset ``/locs``, see :func:`picasso_locs`) and its YAML sidecar
    (``path`` with ``.yaml``) so that Picasso Render opens the table; returns the sidecar's path.

    ``width_px``/``height_px``: the reference channel's size in camera pixels (Picasso's "Width",
    "Height"); default the smallest that holds every localisation. ``n_frames``: default last frame + 1.
    ``info``: extra keys for the sidecar's localisation document.
    """
    import h5py
    import yaml

    locs = picasso_locs(df, pixel_size_nm)
    if width_px is None:
        width_px = int(np.ceil(locs["x"].max() + 1)) if len(locs) else 1
    if height_px is None:
        height_px = int(np.ceil(locs["y"].max() + 1)) if len(locs) else 1
    if n_frames is None:
        n_frames = int(locs["frame"].max()) + 1 if len(locs) else 0
    path = os.fspath(path)
    base, _ = os.path.splitext(path)
    yaml_path = base + ".yaml"
    movie: Dict[str, Any] = {
        "Byte Order": "<",
        "Data Type": "uint16",
        "File": str(df.attrs.get("metadata", {}).get("inputs", [""])[0] if df.attrs.get("metadata") else ""),
        "Frames": int(n_frames),
        "Height": int(height_px),
        "Width": int(width_px),
    }
    loc_info: Dict[str, Any] = {
        "Generated by": "CKM (ckm_client.to_picasso_hdf5)",
        "Pixelsize": float(pixel_size_nm),
        "Units": "x, y, sx, sy, lpx, lpy in camera pixels; z, lpz in nm; frames 0-based",
    }
    if info:
        loc_info.update({str(k): v for k, v in info.items()})
    tmp = path + ".tmp"
    with h5py.File(tmp, "w") as f:
        f.create_dataset("locs", data=locs)
    with open(yaml_path + ".tmp", "w", encoding="utf-8") as f:
        yaml.safe_dump_all([movie, loc_info], f, default_flow_style=False, sort_keys=False)
    os.replace(tmp, path)
    os.replace(yaml_path + ".tmp", yaml_path)
    return yaml_path
