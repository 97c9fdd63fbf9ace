"""Python client for the CKM 3D localisation service (``ckm serve``).

>>> from ckm_client import Client
>>> c = Client("http://127.0.0.1:8571")
>>> cal = c.calibrate("stack.tif", setup="setup.json", z_start_nm=-6000, z_step_nm=200)
>>> df = c.localize(movie_array, cal).wait(progress=True).localizations()   # x, y, z in nm, frame 0-based
>>> df = c.localize("movie.tif", cal, method="spline-mle").wait().localizations()
>>> dm = c.depthmap("scene.tif", cal, z_step_nm=100).wait()
>>> depth_nm, conf = dm.depth(), dm.confidence()                  # float32 (height, width)

Units and columns follow docs/conventions.md in the CKM repository (see :mod:`ckm_client.table`).
"""

from .client import Calibration, CkmError, Client, Depthmap, Job, Session
from .table import COLUMNS, CSV_HEADERS, UNITS, from_json_table, from_thunderstorm_csv
from .tracks import link_tracks
from .writers import picasso_locs, to_picasso_hdf5, to_thunderstorm_csv

__all__ = [
    "Calibration",
    "CkmError",
    "Client",
    "Depthmap",
    "Job",
    "Session",
    "COLUMNS",
    "CSV_HEADERS",
    "UNITS",
    "from_json_table",
    "from_thunderstorm_csv",
    "link_tracks",
    "picasso_locs",
    "to_picasso_hdf5",
    "to_thunderstorm_csv",
]
__version__ = "0.1.0"
