"""BDD100K "info" JSON: the phone's GPS (``locations``) and IMU of one clip.

A real file (``data_spec/schemas/bdd_info.schema.json``) looks like::

    {"rideID": "06d501fdd8a8...", "filename": "a9ffc960-33eb-....mov",
     "startTime": 1490222251368, "endTime": 1490222291400, "timelapse": false,
     "locations": [{"timestamp": 1490222251000, "latitude": 40.70, "longitude": -73.79,
                    "speed": 0.0, "course": 241.9, "accuracy": 10.0}, ...],   # ~1 Hz
     "gyro": [{"timestamp": ..., "x": ..., "y": ..., "z": ...}, ...],        # ~50 Hz
     "accelerometer": [...]}

Quirks handled here: extra keys; ``gps`` present or not (used only when
``locations`` is missing or empty); ``locations`` empty; 20 s clips; ``NaN``
literals and numeric strings in the optional fields; iOS's "invalid" markers
(negative speed, course or accuracy).  The file is read as it is: no fix is
dropped or reordered here (duplicates and backward timestamps are the
trajectory stage's business, ``bddmap.trajectory.stage``).

Convention:
    Times are milliseconds since the Unix epoch (the file's clock).  ``lat``/``lon``
    in degrees (WGS84), ``speed`` m/s, ``course`` degrees clockwise from north,
    ``accuracy`` metres (horizontal).  Unknown values are NaN.
    The BDD clip id is ``rideID[:8] + "-" + filename[:8]`` (the video's stem).
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.errors import InputError
from ..core.io import read_json
from ..core.schemas import validate_file

__all__ = ["BDD_ID", "BddInfo", "check_info_matches", "find_info", "info_candidates", "read_info"]

#: A BDD100K clip id, for example ``06d501fd-a9ffc960``.
BDD_ID = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{8}$")


@dataclass(frozen=True, eq=False)
class BddInfo:
    """The content of one info JSON.

    Arrays (N,) of the fixes in file order: ``t_ms``, ``lat``, ``lon``, ``speed``,
    ``course``, ``accuracy`` (NaN = unknown or marked invalid by the phone).
    ``gyro`` and ``accel`` are (M, 4) arrays of (t_ms, x, y, z) or None.
    ``fix_source`` names the list the fixes came from (``locations`` or ``gps``).
    """

    path: Path
    ride_id: str | None
    filename: str | None
    start_ms: float | None
    end_ms: float | None
    timelapse: bool | None
    t_ms: np.ndarray
    lat: np.ndarray
    lon: np.ndarray
    speed: np.ndarray
    course: np.ndarray
    accuracy: np.ndarray
    gyro: np.ndarray | None = None
    accel: np.ndarray | None = None
    fix_source: str = "locations"

    @property
    def clip_id(self) -> str | None:
        """``rideID[:8]-filename[:8]`` when both are known."""
        if not self.ride_id or not self.filename:
            return None
        return f"{self.ride_id[:8]}-{Path(self.filename).name[:8]}"

    @property
    def n_fixes(self) -> int:
        return int(self.t_ms.shape[0])

    @property
    def duration_s(self) -> float | None:
        """``(endTime - startTime) / 1000`` when both are present."""
        if self.start_ms is None or self.end_ms is None:
            return None
        return (self.end_ms - self.start_ms) / 1000.0

    def reference_ms(self) -> float | None:
        """The time of the video's first frame: ``startTime``, else the earliest sample."""
        if self.start_ms is not None:
            return self.start_ms
        times = [self.t_ms[np.isfinite(self.t_ms)]]
        times += [a[:, 0][np.isfinite(a[:, 0])] for a in (self.gyro, self.accel) if a is not None]
        allt = np.concatenate(times)
        return float(allt.min()) if allt.size else None


# --------------------------------------------------------------------------- reading
def _num(v, negative_invalid: bool = False) -> float:
    """A tolerant number: numbers and numeric strings; anything else -> NaN."""
    if isinstance(v, bool) or v is None:
        return math.nan
    if isinstance(v, (int, float)):
        x = float(v)
    elif isinstance(v, str):
        try:
            x = float(v.strip())
        except ValueError:
            return math.nan
    else:
        return math.nan
    if not math.isfinite(x) or (negative_invalid and x < 0):
        return math.nan
    return x


def _fix_arrays(items: list[dict]) -> dict[str, np.ndarray]:
    cols = {k: [] for k in ("t_ms", "lat", "lon", "speed", "course", "accuracy")}
    for it in items:
        cols["t_ms"].append(_num(it.get("timestamp")))
        cols["lat"].append(_num(it.get("latitude")))
        cols["lon"].append(_num(it.get("longitude")))
        # iOS marks unknown speed/course/accuracy with -1.
        cols["speed"].append(_num(it.get("speed"), negative_invalid=True))
        cols["course"].append(_num(it.get("course"), negative_invalid=True))
        cols["accuracy"].append(_num(it.get("accuracy"), negative_invalid=True))
    return {k: np.asarray(v, dtype=float) for k, v in cols.items()}


def _imu(items) -> np.ndarray | None:
    """IMU samples -> (M, 4) of (t_ms, x, y, z); items that are not objects are skipped."""
    rows = [
        [_num(it.get("timestamp")), _num(it.get("x")), _num(it.get("y")), _num(it.get("z"))]
        for it in items or ()
        if isinstance(it, dict)
    ]
    return np.asarray(rows, dtype=float).reshape(-1, 4) if rows else None


def read_info(path: str | os.PathLike) -> BddInfo:
    """Read and validate an info JSON; ``InputError`` with the JSON path when malformed."""
    path = Path(path)
    obj = read_json(path, what="info JSON", allow_nan=True)
    validate_file("bdd_info", obj, path)
    source = "locations"
    items = obj.get("locations") or []
    if not items and obj.get("gps"):
        source, items = "gps", obj["gps"]
    cols = _fix_arrays(items)

    def opt_ms(key):
        v = obj.get(key)
        return None if v is None or not math.isfinite(float(v)) else float(v)

    return BddInfo(
        path=path,
        ride_id=obj.get("rideID"),
        filename=obj.get("filename"),
        start_ms=opt_ms("startTime"),
        end_ms=opt_ms("endTime"),
        timelapse=obj.get("timelapse"),
        gyro=_imu(obj.get("gyro")),
        accel=_imu(obj.get("accelerometer")),
        fix_source=source,
        **cols,
    )


# --------------------------------------------------------------------------- finding
def info_candidates(video_path: str | os.PathLike) -> list[Path]:
    """Where an info JSON for a video may be, in the order they are tried.

    For ``D/<id>.mov``: ``D/<id>.json``, ``D/info/<id>.json``, ``D/../info/<id>.json``
    and, when ``D`` lies under a ``videos`` folder (``videos/train/<id>.mov``, the
    BDD100K layout), the same relative place under ``info`` and ``info/100k``.
    """
    video = Path(video_path).absolute()
    stem, d = video.stem, video.parent
    name = f"{stem}.json"
    out = [d / name, d / "info" / name, d.parent / "info" / name]
    parts = d.parts
    if "videos" in parts:
        k = len(parts) - 1 - parts[::-1].index("videos")
        root, rest = Path(*parts[:k]), Path(*parts[k + 1 :])
        out += [root / "info" / rest / name, root / "info" / "100k" / rest / name]
    seen, uniq = set(), []
    for p in out:
        key = os.path.normpath(p)
        if key not in seen:
            seen.add(key)
            uniq.append(p)
    return uniq


def find_info(video_path: str | os.PathLike, explicit: str | os.PathLike | None = None) -> Path:
    """The info JSON of a video: ``explicit`` when given, else the first candidate
    (``info_candidates``) that exists; ``InputError`` when there is none."""
    if explicit is not None:
        p = Path(explicit)
        if not p.is_file():
            raise InputError("info JSON not found" if not p.exists() else "info JSON expected, found a folder", p)
        return p
    cands = info_candidates(video_path)
    for p in cands:
        if p.is_file():
            return p
    looked = ", ".join(str(p) for p in cands[:3])
    raise InputError(f"no info JSON found for the video (looked for {looked}, ...); pass --info, or --no-gps to map "
                     "the video alone", video_path)


def check_info_matches(
    info: BddInfo,
    video_id: str,
    video_duration_s: float,
    max_duration_mismatch_s: float = 3.0,
) -> None:
    """``InputError`` when the info evidently belongs to another clip.

    * the video's stem is a BDD id and differs from ``rideID[:8]-filename[:8]``;
    * ``endTime - startTime`` differs from the video's duration by more than
      ``max_duration_mismatch_s`` (a 20 s info for a 40 s video, ...).
    """
    cid = info.clip_id
    if BDD_ID.match(video_id) and cid is not None and cid != video_id:
        raise InputError(f"info JSON belongs to clip {cid}, not to the video {video_id}", info.path)
    dur = info.duration_s
    if dur is not None and video_duration_s > 0 and abs(dur - video_duration_s) > max_duration_mismatch_s:
        raise InputError(
            f"info JSON covers {dur:.1f} s (startTime..endTime) but the video lasts "
            f"{video_duration_s:.1f} s: is it the info of another clip?",
            info.path,
        )
