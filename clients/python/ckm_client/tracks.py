"""Particle tracking (PTV) on localisation tables: trackpy linking plus per-point velocities."""

from __future__ import annotations

from typing import Optional, Sequence, Union

import numpy as np
import pandas as pd


def _velocity(t: np.ndarray, f: np.ndarray, same_prev: np.ndarray, same_next: np.ndarray) -> np.ndarray:
    """d f / d t per point of sorted tracks: second-order central differences inside a track (uneven steps
    allowed), one-sided at its ends, NaN for a track of one point."""
    n = len(f)
    out = np.full(n, np.nan)
    if n == 0:
        return out
    tp = np.r_[np.nan, t[:-1]]
    tn = np.r_[t[1:], np.nan]
    fp = np.r_[np.nan, f[:-1]]
    fn = np.r_[f[1:], np.nan]
    h1 = t - tp
    h2 = tn - t
    inner = same_prev & same_next
    with np.errstate(invalid="ignore", divide="ignore"):
        c = (h1**2 * fn - h2**2 * fp + (h2**2 - h1**2) * f) / (h1 * h2 * (h1 + h2))
        back = (f - fp) / h1
        fwd = (fn - f) / h2
    out[inner] = c[inner]
    start = same_next & ~same_prev
    end = same_prev & ~same_next
    out[start] = fwd[start]
    out[end] = back[end]
    return out


def link_tracks(
    df: pd.DataFrame,
    max_disp_nm: Union[float, Sequence[float]],
    memory: int = 0,
    frame_interval_s: Optional[float] = None,
    **trackpy_kw,
) -> pd.DataFrame:
    """Link localisations into tracks with ``trackpy.link`` and add per-point velocities.

    ``max_disp_nm``: largest displacement between linked points (nm), a number or ``(dz, dxy)`` for a
    different axial search range. ``memory``: frames a particle may vanish for. Returns a copy sorted by
    ``particle``, ``frame`` with columns ``particle`` (track id) and ``u, v, w`` (dx/dt, dy/dt, dz/dt):
    nm per frame, or nm per second when ``frame_interval_s`` is given. Extra keywords go to trackpy.link.
    """
    import trackpy

    pos = ["z", "y", "x"] if "z" in df.columns else ["y", "x"]
    if np.ndim(max_disp_nm) == 0:
        search = float(max_disp_nm)
    else:
        r = [float(v) for v in max_disp_nm]
        if len(r) != 2:
            raise ValueError("max_disp_nm must be a number or (dz, dxy)")
        search = (r[0], r[1], r[1]) if len(pos) == 3 else (r[1], r[1])
    if frame_interval_s is not None and not (np.isfinite(frame_interval_s) and frame_interval_s > 0):
        raise ValueError(f"frame_interval_s must be finite and > 0, got {frame_interval_s}")
    good = np.all(np.isfinite(df[pos].to_numpy(float)), axis=1)
    d = df[good].copy()
    trackpy.quiet()
    linked = trackpy.link(d, search_range=search, memory=int(memory), pos_columns=pos, t_column="frame", **trackpy_kw)
    linked = linked.sort_values(["particle", "frame"], kind="stable").reset_index(drop=True)
    part = linked["particle"].to_numpy()
    same_prev = np.r_[False, part[1:] == part[:-1]]
    same_next = np.r_[part[:-1] == part[1:], False]
    t = linked["frame"].to_numpy(float)
    if frame_interval_s is not None:
        t = t * float(frame_interval_s)
    for axis, name in (("x", "u"), ("y", "v"), ("z", "w")):
        if axis in linked.columns:
            linked[name] = _velocity(t, linked[axis].to_numpy(float), same_prev, same_next)
    linked.attrs = dict(df.attrs)
    linked.attrs["velocity_unit"] = "nm/s" if frame_interval_s is not None else "nm/frame"
    return linked
