"""HTTP client for ``ckm serve`` (API contract: ``api/openapi.yaml``)."""

from __future__ import annotations

import io
import json
import os
import tempfile
import time
import uuid
from typing import IO, Any, Dict, Iterator, List, Mapping, Optional, Tuple, Union

import numpy as np
import pandas as pd
import requests
import tifffile

from .table import from_json_table, from_ndjson

#: Frames as accepted by :meth:`Client.localize` and :meth:`Client.calibrate`: a path to a TIFF file, the
#: TIFF file's bytes, or a numpy array ``(frames, height, width)`` / ``(height, width)`` in camera ADU.
Frames = Union[str, "os.PathLike[str]", bytes, np.ndarray]

_TERMINAL = ("done", "failed", "cancelled")
# Arrays up to this size are encoded to TIFF in memory, larger ones through a temporary file (bytes).
_SPOOL_BYTES = 64 << 20


class CkmError(Exception):
    """An error answered by the server (``application/problem+json``) or a failed/cancelled job.

    ``status`` is the HTTP status (``None`` for a job that failed), ``type``/``title``/``detail`` the
    problem's fields and ``problem`` the whole decoded body.
    """

    def __init__(
        self,
        detail: str,
        status: Optional[int] = None,
        type: str = "about:blank",
        title: str = "",
        problem: Optional[Dict[str, Any]] = None,
    ) -> None:
        self.status = status
        self.type = type
        self.title = title
        self.detail = detail
        self.problem: Dict[str, Any] = dict(problem or {})
        head = f"{status} {title}".strip() if status is not None else (title or "CKM error")
        super().__init__(f"{head}: {detail}")

    @classmethod
    def from_response(cls, r: requests.Response) -> "CkmError":
        """Build from an error response; a problem+json body is decoded, any other body kept as detail."""
        ctype = r.headers.get("content-type", "")
        problem: Dict[str, Any] = {}
        if "json" in ctype:
            try:
                body = r.json()
                if isinstance(body, dict):
                    problem = body
            except ValueError:
                problem = {}
        detail = str(problem.get("detail") or r.text.strip() or r.reason or "")
        return cls(
            detail=detail,
            status=int(problem.get("status", r.status_code)),
            type=str(problem.get("type", "about:blank")),
            title=str(problem.get("title", r.reason or "")),
            problem=problem,
        )


class _MultipartBody:
    """A ``multipart/form-data`` body streamed from text fields and one file (never whole in memory).

    Has ``len()`` so requests sends a Content-Length, and ``read(n)`` so the file goes out in chunks.
    """

    def __init__(self, fields: List[Tuple[str, str]], file_field: str, file_name: str, fh: IO[bytes]):
        self.boundary = uuid.uuid4().hex
        b = self.boundary
        head = b""
        for name, value in fields:
            head += (
                f'--{b}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n'.encode()
                + value.encode("utf-8")
                + b"\r\n"
            )
        head += (
            f'--{b}\r\nContent-Disposition: form-data; name="{file_field}"; filename="{file_name}"\r\n'
            "Content-Type: image/tiff\r\n\r\n"
        ).encode()
        tail = f"\r\n--{b}--\r\n".encode()
        fh.seek(0, os.SEEK_END)
        size = fh.tell()
        fh.seek(0)
        self._parts: List[Union[bytes, IO[bytes]]] = [head, fh, tail]
        self._len = len(head) + size + len(tail)
        self._i = 0
        self._off = 0

    @property
    def content_type(self) -> str:
        """The Content-Type header value with the boundary."""
        return f"multipart/form-data; boundary={self.boundary}"

    def __len__(self) -> int:
        return self._len

    def __iter__(self) -> Iterator[bytes]:
        while True:
            chunk = self.read(1 << 20)
            if not chunk:
                return
            yield chunk

    def read(self, n: int = -1) -> bytes:
        """Up to ``n`` bytes of the body (all that is left for ``n < 0``)."""
        out = bytearray()
        while self._i < len(self._parts) and (n < 0 or len(out) < n):
            p = self._parts[self._i]
            want = -1 if n < 0 else n - len(out)
            if isinstance(p, bytes):
                end = len(p) if want < 0 else min(len(p), self._off + want)
                out += p[self._off : end]
                self._off = end
                done = self._off >= len(p)
            else:
                got = p.read() if want < 0 else p.read(want)
                out += got
                done = not got or want < 0
            if done:
                self._i += 1
                self._off = 0
        return bytes(out)


def _as_stack(a: np.ndarray) -> np.ndarray:
    """Validate a frame array: 2-D (one frame) or 3-D ``(frames, height, width)``; a supported dtype."""
    a = np.asarray(a)
    if a.ndim == 2:
        a = a[np.newaxis]
    if a.ndim != 3:
        raise ValueError(f"frames must be (frames, height, width) or (height, width), got shape {a.shape}")
    if a.shape[0] == 0 or a.shape[1] == 0 or a.shape[2] == 0:
        raise ValueError(f"frames array is empty (shape {a.shape})")
    if a.dtype not in (np.uint8, np.uint16, np.int16, np.uint32, np.float32):
        if np.issubdtype(a.dtype, np.integer) and a.size and a.min() >= 0 and a.max() <= 65535:
            a = a.astype(np.uint16)
        elif np.issubdtype(a.dtype, np.floating):
            a = a.astype(np.float32)
        else:
            raise ValueError(f"unsupported frame dtype {a.dtype} (use uint16, uint8, int16, uint32 or float32)")
    return a


def _write_tiff(a: np.ndarray, fh: IO[bytes]) -> None:
    """Write frames as a multi-page grey-scale TIFF (one page per frame) with tifffile."""
    tifffile.imwrite(fh, _as_stack(a), photometric="minisblack")


def _open_frames(frames: Frames) -> Tuple[IO[bytes], str]:
    """A readable binary file holding TIFF bytes for ``frames`` and a file name for the upload."""
    if isinstance(frames, np.ndarray):
        a = _as_stack(frames)
        fh: IO[bytes] = io.BytesIO() if a.nbytes <= _SPOOL_BYTES else tempfile.NamedTemporaryFile(suffix=".tif")
        _write_tiff(a, fh)
        fh.seek(0)
        return fh, "frames.tif"
    if isinstance(frames, (bytes, bytearray)):
        return io.BytesIO(bytes(frames)), "frames.tif"
    if isinstance(frames, (str, os.PathLike)):
        path = os.fspath(frames)
        return open(path, "rb"), os.path.basename(path) or "frames.tif"
    raise TypeError(f"frames must be a numpy array, TIFF bytes or a path, not {type(frames).__name__}")


def _setup_text(setup: Union[None, str, "os.PathLike[str]", Mapping[str, Any]]) -> Optional[str]:
    """setup.json text from a dict, a JSON string or a path to setup.json."""
    if setup is None:
        return None
    if isinstance(setup, Mapping):
        return json.dumps(setup)
    if isinstance(setup, os.PathLike) or (isinstance(setup, str) and not setup.lstrip().startswith("{")):
        with open(os.fspath(setup), encoding="utf-8") as f:
            return f.read()
    return str(setup)


def _form_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (tuple, list)) and len(v) == 2:
        a, b = v
        return f"{'' if a is None else int(a)}:{'' if b is None else int(b)}"
    return str(v)


class _Resource:
    """A server-side resource with ``id``, ``state`` (queued/running/done/failed) and ``summary``, refreshed from
    ``GET {_PATH}/{id}``; subclasses set ``_PATH`` and ``_LABEL``."""

    _PATH = ""
    _LABEL = ""

    def __init__(self, client: "Client", info: Mapping[str, Any]) -> None:
        self._client = client
        self.info: Dict[str, Any] = dict(info)

    @property
    def id(self) -> str:
        """Server id (UUID)."""
        return str(self.info["id"])

    @property
    def state(self) -> str:
        """queued, running, done or failed (as of the last refresh)."""
        return str(self.info.get("state", ""))

    @property
    def summary(self) -> Dict[str, Any]:
        """The summary once done, else ``{}``."""
        return dict(self.info.get("summary") or {})

    def refresh(self):
        """Fetch the current state."""
        self.info = self._client._json("GET", f"{self._PATH}/{self.id}")
        return self

    def wait(self, timeout_s: Optional[float] = None, poll_s: float = 0.2):
        """Poll until done; raises :class:`CkmError` if it failed or ``timeout_s`` passed."""
        t0 = time.monotonic()
        while self.refresh().state not in _TERMINAL:
            if timeout_s is not None and time.monotonic() - t0 > timeout_s:
                raise CkmError(f"{self._LABEL} {self.id} not done after {timeout_s} s", title="timeout")
            time.sleep(poll_s)
        if self.state != "done":
            raise CkmError(
                f"{self._LABEL} {self.id} {self.state}: {self.info.get('error', '')}",
                title=f"{self._LABEL} {self.state}",
                problem=self.info,
            )
        return self


class Calibration(_Resource):
    """A calibration on the server: ``id``, ``state`` (queued/running/done/failed), ``summary`` (as ``ckm
    calibrate --json``) when done."""

    _PATH = "/v1/calibrations"
    _LABEL = "calibration"

    def plot_png(self, name: str) -> bytes:
        """PNG bytes of one of the profile's plots (``GET /v1/calibrations/{id}/plots/{name}.png``)."""
        return self._client._request("GET", f"/v1/calibrations/{self.id}/plots/{name}.png").content

    def delete(self) -> None:
        """Delete the calibration and its profile on the server."""
        self._client._request("DELETE", f"/v1/calibrations/{self.id}")

    def __repr__(self) -> str:
        return f"Calibration(id={self.id!r}, state={self.state!r})"


class Job:
    """A localisation job (or a closed session's table) on the server."""

    def __init__(self, client: "Client", info: Mapping[str, Any]) -> None:
        self._client = client
        self.info: Dict[str, Any] = dict(info)

    @property
    def id(self) -> str:
        """Server id (UUID)."""
        return str(self.info["id"])

    @property
    def state(self) -> str:
        """queued, running, done, failed or cancelled (as of the last refresh)."""
        return str(self.info.get("state", ""))

    def refresh(self) -> "Job":
        """Fetch the current state and progress (``frames_done``, ``frames_total``, ``localizations``)."""
        self.info = self._client._json("GET", f"/v1/jobs/{self.id}")
        return self

    def wait(self, progress: bool = False, timeout_s: Optional[float] = None, poll_s: float = 0.2) -> "Job":
        """Poll until the job ends, with a tqdm progress bar over frames when ``progress``.

        Returns ``self`` when done; raises :class:`CkmError` if it failed, was cancelled or ``timeout_s``
        passed.
        """
        from tqdm.auto import tqdm

        t0 = time.monotonic()
        self.refresh()
        bar = tqdm(total=int(self.info.get("frames_total") or 0), unit="frame", disable=not progress, desc="ckm")
        try:
            while True:
                done = int(self.info.get("frames_done") or 0)
                bar.total = int(self.info.get("frames_total") or bar.total or 0)
                bar.update(done - bar.n)
                bar.set_postfix(locs=int(self.info.get("localizations") or 0), refresh=False)
                if self.state in _TERMINAL:
                    break
                if timeout_s is not None and time.monotonic() - t0 > timeout_s:
                    raise CkmError(f"job {self.id} not done after {timeout_s} s", title="timeout")
                time.sleep(poll_s)
                self.refresh()
        finally:
            bar.close()
        if self.state != "done":
            raise CkmError(
                f"job {self.id} {self.state}: {self.info.get('error', '')}",
                title=f"job {self.state}",
                problem=self.info,
            )
        return self

    def csv(self, frames: Optional[Tuple[Optional[int], Optional[int]]] = None) -> bytes:
        """The server's ThunderSTORM CSV (frames **1-based**); ``frames`` = 0-based inclusive (first, last)."""
        params = {"format": "csv"}
        if frames is not None:
            params["frames"] = _frames_query(frames)
        return self._client._request("GET", f"/v1/jobs/{self.id}/localizations", params=params).content

    def localizations(self, frames: Optional[Tuple[Optional[int], Optional[int]]] = None) -> pd.DataFrame:
        """The localisation table as a DataFrame (``ckm_client.table``: frames 0-based, x, y, z in nm).

        ``frames``: 0-based inclusive (first, last) range, either may be None. ``df.attrs["metadata"]``
        holds the server's table metadata (counts, parameters, setup, status codes).
        """
        params = {"format": "json"}
        if frames is not None:
            params["frames"] = _frames_query(frames)
        return from_json_table(self._client._json("GET", f"/v1/jobs/{self.id}/localizations", params=params))

    def drift(self, **options: Any) -> pd.DataFrame:
        """The job's table drift-corrected in 3D on the server (``ckm drift``), as a new DataFrame.

        Same rows in the same order with x, y, z = measured − drift(frame) (nm). ``options`` are the
        server's names: ``method`` ("auto", "rcc", "fiducial"), ``segment_frames``, ``max_shift_nm``,
        ``max_precision_xy_nm``, ``max_precision_z_nm``, ``fiducial_min_presence``,
        ``fiducial_max_distance_nm``. ``df.attrs["drift"]`` holds the report (``precision_nm`` per axis,
        ``choices``, ``warnings``) and ``df.attrs["trajectory"]`` a DataFrame ``frame`` (0-based), ``dx``,
        ``dy``, ``dz`` (nm, relative to frame 0). Raises :class:`CkmError` (422) when the data are too
        sparse for a trustworthy estimate. The job's own table is not changed.
        """
        doc = self._client._json("POST", f"/v1/jobs/{self.id}/drift", params={"format": "json"}, json=dict(options))
        df = from_json_table(doc)
        report = dict(df.attrs["metadata"].get("drift") or {})
        tr = report.pop("trajectory_nm", None) or {"dx": [], "dy": [], "dz": []}
        df.attrs["drift"] = report
        df.attrs["trajectory"] = pd.DataFrame(
            {"frame": np.arange(len(tr["dx"]), dtype=np.int64), "dx": tr["dx"], "dy": tr["dy"], "dz": tr["dz"]}
        )
        return df

    def merge(self, max_distance_nm: Optional[float] = None, max_gap_frames: int = 1) -> pd.DataFrame:
        """The job's table with each blinking event's localisations merged on the server (``ckm merge``).

        One row per event: precision-weighted mean x, y, z (nm), summed intensity, first frame, reduced
        uncertainties, plus columns ``n_frames`` and ``n_locs``. ``max_distance_nm`` None = the gate from the
        uncertainty columns; ``max_gap_frames`` dark frames are allowed inside an event. Merge a
        drift-corrected table. ``df.attrs["merge"]`` holds the report.
        """
        body: Dict[str, Any] = {"max_gap_frames": int(max_gap_frames)}
        if max_distance_nm is not None:
            body["max_distance_nm"] = float(max_distance_nm)
        doc = self._client._json("POST", f"/v1/jobs/{self.id}/merge", params={"format": "json"}, json=body)
        df = from_json_table(doc)
        df.attrs["merge"] = dict(df.attrs["metadata"].get("merge") or {})
        return df

    def render_png(
        self, pixel_nm: float = 10.0, z_min_nm: Optional[float] = None, z_max_nm: Optional[float] = None
    ) -> bytes:
        """PNG bytes of the super-resolution image coloured by z (``pixel_nm`` output pixel size)."""
        params: Dict[str, Any] = {"pixel_nm": pixel_nm}
        if z_min_nm is not None:
            params["z_min_nm"] = z_min_nm
        if z_max_nm is not None:
            params["z_max_nm"] = z_max_nm
        return self._client._request("GET", f"/v1/jobs/{self.id}/render.png", params=params).content

    def render(
        self, pixel_nm: float = 10.0, z_min_nm: Optional[float] = None, z_max_nm: Optional[float] = None
    ) -> np.ndarray:
        """The rendered image as a uint8 array ``(height, width, channels)`` (rows = y, columns = x)."""
        from PIL import Image

        with Image.open(io.BytesIO(self.render_png(pixel_nm, z_min_nm, z_max_nm))) as im:
            return np.asarray(im.convert("RGBA") if im.mode not in ("RGB", "RGBA", "L") else im).copy()

    def cancel(self) -> None:
        """Cancel a queued or running job (or delete a finished one and its result)."""
        self._client._request("DELETE", f"/v1/jobs/{self.id}")

    def __repr__(self) -> str:
        return f"Job(id={self.id!r}, state={self.state!r})"


def _frames_query(frames: Tuple[Optional[int], Optional[int]]) -> str:
    """0-based inclusive (first, last) → the server's 1-based ``A:B``."""
    a, b = frames
    return f"{'' if a is None else int(a) + 1}:{'' if b is None else int(b) + 1}"


class Session:
    """A live session: push frames as they are acquired, get their localisations back at once."""

    def __init__(self, client: "Client", info: Mapping[str, Any]) -> None:
        self._client = client
        self.info: Dict[str, Any] = dict(info)
        self.job: Optional[Job] = None

    @property
    def id(self) -> str:
        """Server id (UUID)."""
        return str(self.info["id"])

    @property
    def frame_shape(self) -> Tuple[int, int]:
        """(height, width) of the camera frames the calibration expects (px)."""
        return int(self.info["frame_height"]), int(self.info["frame_width"])

    def push(self, frames: np.ndarray) -> pd.DataFrame:
        """Localise one frame ``(height, width)`` or a batch ``(n, height, width)`` (ADU).

        uint16 frames go as raw little-endian u16, others as a TIFF (tifffile). Returns the batch's
        localisations (frame numbers 0-based, continuing across pushes).
        """
        a = _as_stack(frames)
        path = f"/v1/sessions/{self.id}/frames"
        headers = {"accept": "application/x-ndjson"}
        if a.dtype == np.uint16:
            n, h, w = a.shape
            body = np.ascontiguousarray(a, dtype="<u2").tobytes()
            headers["content-type"] = "application/octet-stream"
            r = self._client._request(
                "POST", path, params={"width": w, "height": h, "count": n}, data=body, headers=headers
            )
        else:
            buf = io.BytesIO()
            _write_tiff(a, buf)
            headers["content-type"] = "image/tiff"
            r = self._client._request("POST", path, data=buf.getvalue(), headers=headers)
        return from_ndjson(json.loads(line) for line in r.text.splitlines() if line.strip())

    def localizations(self, since_frame: int = 0) -> pd.DataFrame:
        """All localisations of the open session from 0-based frame ``since_frame`` on."""
        obj = self._client._json(
            "GET", f"/v1/sessions/{self.id}/localizations", params={"since_frame": int(since_frame)}
        )
        return from_json_table(obj)

    def refresh(self) -> "Session":
        """Fetch the session's state (``frames``, ``localizations``)."""
        self.info.update(self._client._json("GET", f"/v1/sessions/{self.id}"))
        return self

    def close(self) -> Job:
        """Close the session; its table stays on the server as a job (returned)."""
        if self.job is None:
            r = self._client._json("DELETE", f"/v1/sessions/{self.id}")
            self.job = self._client.job(str(r["job_id"]))
        return self.job

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Session(id={self.id!r})"


class Depthmap(_Resource):
    """A depth map on the server (``POST /v1/depthmaps``): the outputs of ``ckm depthmap`` for one frame.

    ``depth()`` (nm, calibration z), ``intensity()`` (photons) and ``confidence()`` (0…1) are float32 arrays
    ``(height, width)`` of the first channel's region, decoded from the server's TIFFs (the bytes ``ckm
    depthmap`` writes); ``summary`` is its ``summary.json``. The accessors wait for the run to finish.
    """

    _PATH = "/v1/depthmaps"
    _LABEL = "depth map"

    def file(self, name: str) -> bytes:
        """The bytes of one output: ``depth.tif``, ``intensity.tif``, ``confidence.tif``, ``preview.png`` or
        ``summary.json`` (waits until done)."""
        if self.state != "done":
            self.wait()
        return self._client._request("GET", f"/v1/depthmaps/{self.id}/{name}").content

    def _tif(self, name: str) -> np.ndarray:
        return np.asarray(tifffile.imread(io.BytesIO(self.file(name))), dtype=np.float32)

    def depth(self) -> np.ndarray:
        """Depth per pixel (nm, calibration z), float32 ``(height, width)``."""
        return self._tif("depth.tif")

    def intensity(self) -> np.ndarray:
        """Extended-depth-of-field intensity (photons per pixel, channel-1 scale), float32 ``(height, width)``."""
        return self._tif("intensity.tif")

    def confidence(self) -> np.ndarray:
        """Confidence of the depth (0…1), float32 ``(height, width)``; low where the scene has no texture."""
        return self._tif("confidence.tif")

    def preview(self) -> np.ndarray:
        """The preview (intensity tinted by depth, with a colour bar) as a uint8 RGB array."""
        from PIL import Image

        with Image.open(io.BytesIO(self.file("preview.png"))) as im:
            return np.asarray(im.convert("RGB")).copy()

    def delete(self) -> None:
        """Delete the depth map and its files on the server."""
        self._client._request("DELETE", f"/v1/depthmaps/{self.id}")

    def __repr__(self) -> str:
        return f"Depthmap(id={self.id!r}, state={self.state!r})"


def design_frame(doc: Mapping[str, Any]) -> pd.DataFrame:
    """The DataFrame of a ``ckm design --json`` / ``POST /v1/design`` document (see :meth:`Client.design`)."""
    nan = float("nan")

    def num(v: Any) -> float:
        return nan if v is None else float(v)

    rows = []
    for g in doc.get("grid", []):
        m = g.get("mean_crlb_nm") or {}
        lo, hi = g.get("usable_range_nm") or (None, None)
        rows.append(
            {
                "alpha_waves": float(g["alpha_waves"]),
                "separation_nm": float(g["separation_nm"]),
                "sigma_x_nm": num(m.get("x")),
                "sigma_y_nm": num(m.get("y")),
                "sigma_z_nm": num(m.get("z")),
                "responsivity": num(g.get("responsivity")),
                "usable_z_min_nm": num(lo),
                "usable_z_max_nm": num(hi),
            }
        )
    cols = ["alpha_waves", "separation_nm", "sigma_x_nm", "sigma_y_nm", "sigma_z_nm", "responsivity",
            "usable_z_min_nm", "usable_z_max_nm"]
    df = pd.DataFrame(rows, columns=cols)
    opt = doc.get("optimum")
    df["optimum"] = False
    if opt is not None:
        df["optimum"] = (df["alpha_waves"] == float(opt["alpha_waves"])) & (
            df["separation_nm"] == float(opt["separation_nm"])
        )
    # Pareto front of mean σxy against mean σz (lower is better in both).
    sxy = np.sqrt((df["sigma_x_nm"] ** 2 + df["sigma_y_nm"] ** 2) / 2.0)
    pareto = np.zeros(len(df), dtype=bool)
    order = np.lexsort((sxy.to_numpy(), df["sigma_z_nm"].to_numpy()))
    best = np.inf
    for i in order:
        z, xy = df["sigma_z_nm"].iat[i], sxy.iat[i]
        if np.isfinite(z) and np.isfinite(xy) and xy < best:
            pareto[i] = True
            best = xy
    df["pareto"] = pareto
    df.attrs["conditions"] = doc.get("conditions", {})
    df.attrs["optimum"] = opt
    return df


class Client:
    """A CKM server at ``url`` (e.g. ``http://127.0.0.1:8571``), with an optional bearer ``token``."""

    def __init__(self, url: str = "http://127.0.0.1:8571", token: Optional[str] = None, timeout_s: float = 600.0):
        self.url = url.rstrip("/")
        self.timeout_s = timeout_s
        self._http = requests.Session()
        if token:
            self._http.headers["Authorization"] = f"Bearer {token.strip()}"

    # -- plumbing -------------------------------------------------------------------------------------
    def _request(self, method: str, path: str, **kw: Any) -> requests.Response:
        kw.setdefault("timeout", self.timeout_s)
        try:
            r = self._http.request(method, self.url + path, **kw)
        except requests.RequestException as e:
            raise CkmError(f"{method} {self.url + path}: {e}", title="connection failed") from e
        if r.status_code >= 400:
            raise CkmError.from_response(r)
        return r

    def _json(self, method: str, path: str, **kw: Any) -> Dict[str, Any]:
        r = self._request(method, path, **kw)
        try:
            return r.json()
        except ValueError as e:
            raise CkmError(f"{method} {path}: the server's answer is not JSON", status=r.status_code) from e

    def _post_multipart(self, path: str, fields: List[Tuple[str, str]], file_field: str, frames: Frames) -> Dict[str, Any]:
        fh, name = _open_frames(frames)
        try:
            body = _MultipartBody(fields, file_field, name, fh)
            return self._json("POST", path, data=body, headers={"content-type": body.content_type})
        finally:
            fh.close()

    # -- API ------------------------------------------------------------------------------------------
    def health(self) -> bool:
        """True when ``/healthz`` answers ok."""
        return self._json("GET", "/healthz").get("status") == "ok"

    def calibrate(
        self,
        stack: Frames,
        setup: Union[None, str, "os.PathLike[str]", Mapping[str, Any]],
        z_start_nm: float,
        z_step_nm: float,
        wait: bool = True,
        timeout_s: Optional[float] = None,
    ) -> Calibration:
        """Calibrate from a bead z-stack (frame k at depth ``z_start_nm + k·z_step_nm``, nm).

        ``setup``: setup.json as a dict, JSON text or path; None: the server's built-in instrument.
        Waits until done unless ``wait=False``; raises :class:`CkmError` if the calibration fails.
        """
        fields = [("z_start_nm", repr(float(z_start_nm))), ("z_step_nm", repr(float(z_step_nm)))]
        text = _setup_text(setup)
        if text is not None:
            fields.append(("setup", text))
        r = self._post_multipart("/v1/calibrations", fields, "stack", stack)
        cal = Calibration(self, r)
        return cal.wait(timeout_s=timeout_s) if wait else cal

    def calibration(self, id: str) -> Calibration:
        """An existing calibration by id."""
        return Calibration(self, self._json("GET", f"/v1/calibrations/{id}"))

    def calibrations(self) -> List[Calibration]:
        """All calibrations, newest first."""
        return [Calibration(self, c) for c in self._json("GET", "/v1/calibrations")["calibrations"]]

    def localize(self, frames: Frames, calibration: Union[Calibration, str], **options: Any) -> Job:
        """Submit a localisation job for a movie (path, TIFF bytes or ``(n, h, w)`` array in ADU).

        ``options`` as for ``ckm localize``: ``method`` (``"gaussian"``, the thesis pipeline, or
        ``"spline-mle"``, the joint biplane Poisson MLE with the calibrated spline PSFs, as ``--method``),
        ``z_relative_to_focus`` (bool), ``threshold_sigma`` (default 6 for gaussian, 5 for spline-mle),
        ``joint_detection`` (bool: also detect from both channels' summed evidence; default on for spline-mle),
        ``residual_detection`` (bool, spline-mle: search the residual of the fitted emitters for fainter ones;
        default on),
        ``pair_max_px``, ``lateral`` (weighted/average/reference), ``frame_range`` (1-based inclusive
        ``"A:B"`` or a tuple). Returns the
        queued :class:`Job`; call ``job.wait()``.
        """
        cal_id = calibration.id if isinstance(calibration, Calibration) else str(calibration)
        fields = [("calibration_id", cal_id)] + [(k, _form_value(v)) for k, v in options.items() if v is not None]
        return Job(self, self._post_multipart("/v1/jobs", fields, "frames", frames))

    def job(self, id: str) -> Job:
        """An existing job by id."""
        return Job(self, self._json("GET", f"/v1/jobs/{id}"))

    def jobs(self) -> List[Job]:
        """All jobs, newest first."""
        return [Job(self, j) for j in self._json("GET", "/v1/jobs")["jobs"]]

    def session(self, calibration: Union[Calibration, str], **options: Any) -> Session:
        """Open a live session (options: ``method`` (``"gaussian"`` | ``"spline-mle"``),
        ``z_relative_to_focus``, ``threshold_sigma``, ``joint_detection``, ``residual_detection``, ``pair_max_px``,
        ``lateral``)."""
        cal_id = calibration.id if isinstance(calibration, Calibration) else str(calibration)
        body = {"calibration_id": cal_id, "options": {k: v for k, v in options.items() if v is not None}}
        return Session(self, self._json("POST", "/v1/sessions", json=body))

    def depthmap(
        self, frame: Frames, calibration: Union[Calibration, str], wait: bool = False, **params: Any
    ) -> Depthmap:
        """Submit a depth map of one biplane frame (path, TIFF bytes or ``(height, width)`` array in ADU).

        ``params`` as for ``ckm depthmap``: ``z_min_nm``, ``z_max_nm``, ``z_step_nm`` (nm, calibration z),
        ``sigma_px``, ``nsr`` (a number, ``"auto"`` or ``"auto*C"``), ``guided_radius_px``, ``guided_eps``,
        ``intensity`` (``"fused"`` | ``"in-focus"``), ``adaptive_smoothing`` (bool, default true: noise-adaptive
        smoothing of ``depth.tif``), ``aligned_sigma_px`` (px, default 10, 0 = off: σ of the prior-aligned
        second aggregation pass), ``page`` (1-based page of a multi-page TIFF). Returns the queued
        :class:`Depthmap` (done if ``wait``).
        """
        if isinstance(frame, np.ndarray) and np.asarray(frame).ndim != 2:
            raise ValueError(f"a depth map needs one frame (height, width), got shape {np.shape(frame)}")
        cal_id = calibration.id if isinstance(calibration, Calibration) else str(calibration)
        fields = [("calibration_id", cal_id)] + [(k, _form_value(v)) for k, v in params.items() if v is not None]
        d = Depthmap(self, self._post_multipart("/v1/depthmaps", fields, "frame", frame))
        return d.wait() if wait else d

    def design(
        self,
        alpha_waves: Any = None,
        separation_nm: Any = None,
        setup: Union[None, str, "os.PathLike[str]", Mapping[str, Any]] = None,
        **conditions: Any,
    ) -> pd.DataFrame:
        """The instrument-design sweep of ``ckm design`` (``POST /v1/design``) as a DataFrame.

        ``alpha_waves`` (cubic mask strengths, waves) and ``separation_nm`` (distances between the two focal
        planes, nm) are lists or arrays; ``setup`` a dict, JSON text or path to setup.json (default the built-in
        instrument); ``conditions`` as for ``ckm design``: ``z_min_nm``, ``z_max_nm``, ``z_step_nm``,
        ``photons``, ``background``, ``aperture`` (``"clear"`` | ``"shifted"``), ``aperture_shift``,
        ``aperture_shift_angle_deg``, ``sigma_z_limit_nm``, ``roi_px``, ``poisson_only``.

        One row per (α, δ) design, columns ``alpha_waves``, ``separation_nm``, ``sigma_x_nm``, ``sigma_y_nm``,
        ``sigma_z_nm`` (mean CRLB over the depth range, nm), ``responsivity`` (nm of disparity per nm of z),
        ``usable_z_min_nm``, ``usable_z_max_nm``, ``optimum`` (the design of least mean σz) and ``pareto``
        (on the front of mean σxy = √((σx² + σy²)/2) against mean σz). ``df.attrs`` holds the server's
        ``conditions`` and ``optimum``.
        """
        body: Dict[str, Any] = {k: v for k, v in conditions.items() if v is not None}
        if alpha_waves is not None:
            body["alpha_waves"] = [float(a) for a in np.atleast_1d(alpha_waves)]
        if separation_nm is not None:
            body["separation_nm"] = [float(d) for d in np.atleast_1d(separation_nm)]
        text = _setup_text(setup)
        if text is not None:
            body["setup"] = json.loads(text)
        doc = self._json("POST", "/v1/design", json=body)
        return design_frame(doc)

    def import_calibration(self, directory: Union[str, "os.PathLike[str]"]) -> Calibration:
        """Upload an existing profile directory (e.g. ``calib/demo``) as a tarball; returns the done calibration."""
        import tarfile

        root = os.fspath(directory)
        buf = io.BytesIO()
        with tarfile.open(fileobj=buf, mode="w") as tar:
            for name in sorted(os.listdir(root)):
                path = os.path.join(root, name)
                if os.path.isfile(path):
                    tar.add(path, arcname=name)
        r = self._json(
            "POST", "/v1/calibrations:import", data=buf.getvalue(), headers={"content-type": "application/x-tar"}
        )
        return Calibration(self, r)

    def depthmap_by_id(self, id: str) -> Depthmap:
        """An existing depth map by id."""
        return Depthmap(self, self._json("GET", f"/v1/depthmaps/{id}"))

    def __repr__(self) -> str:
        return f"Client({self.url!r})"
