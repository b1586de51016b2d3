"""The typed products of the clip stages, and their JSON forms (``data_spec/formats.md``).

``Trajectory`` (``trajectory.json``), ``Calibration`` with its ``KeyFrameEstimate`` s
(``calibration.json``) and ``PixelmapInfo`` (``pixelmap.json``, checked) are what one
stage hands the next; they live here, below every stage, so that the clip folder
(``bddmap.core.clipdir.ClipDir``) can load and save them and the stages only compute.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .geometry import GeoOrigin, PixelmapGrid, camera_from_ego, image_from_camera, image_from_ego_ground, origin_from_json, origin_to_json

TRAJECTORY_FORMAT = "bddmap.trajectory"
CALIBRATION_FORMAT = "bddmap.calibration"
FORMAT_VERSION = 1


# =========================================================================== trajectory.json
@dataclass(frozen=True, eq=False)
class Trajectory:
    """One pose per video frame.

    ``t`` (N,) s after the first frame; ``x``, ``y`` (N,) world m; ``yaw`` (N,) rad CCW
    from east; ``speed`` (N,) m/s; ``moving`` (N,) bool.  ``report`` holds the
    validation figures; ``origin`` places the world frame on Earth.
    """

    fps: float
    start_ms: float
    origin: GeoOrigin
    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    moving: np.ndarray
    report: dict = field(default_factory=dict)
    fixes: dict = field(default_factory=dict)

    @property
    def frame_count(self) -> int:
        return int(self.t.shape[0])

    @property
    def poses(self) -> np.ndarray:
        """(N, 3) ``world_from_ego`` poses (x, y, yaw)."""
        return np.stack([self.x, self.y, self.yaw], axis=1)

    def to_json(self, clip_id: str) -> dict:
        n = self.frame_count
        return {
            "format": TRAJECTORY_FORMAT,
            "version": FORMAT_VERSION,
            "clip_id": clip_id,
            "frame": "world",
            "geo_origin": origin_to_json(self.origin),
            "fps": float(self.fps),
            "frame_count": n,
            "start_ms": float(self.start_ms),
            "frames": {
                "index": list(range(n)),
                "t": np.round(self.t, 6).tolist(),
                "x": np.round(self.x, 4).tolist(),
                "y": np.round(self.y, 4).tolist(),
                "yaw": np.round(self.yaw, 6).tolist(),
                "speed": np.round(self.speed, 4).tolist(),
                "moving": [bool(m) for m in self.moving],
            },
            "fixes": {k: (np.round(v, 4).tolist() if v.dtype.kind == "f" else v.tolist()) for k, v in self.fixes.items()},
            "report": self.report,
        }

    @classmethod
    def from_json(cls, d: dict) -> "Trajectory":
        f = d["frames"]
        return cls(
            fps=float(d["fps"]),
            start_ms=float(d["start_ms"]),
            origin=origin_from_json(d["geo_origin"]),
            t=np.asarray(f["t"], dtype=float),
            x=np.asarray(f["x"], dtype=float),
            y=np.asarray(f["y"], dtype=float),
            yaw=np.asarray(f["yaw"], dtype=float),
            speed=np.asarray(f["speed"], dtype=float),
            moving=np.asarray(f["moving"], dtype=bool),
            report=dict(d.get("report", {})),
            fixes={k: np.asarray(v) for k, v in d.get("fixes", {}).items()},
        )


# =========================================================================== calibration.json
@dataclass(frozen=True)
class KeyFrameEstimate:
    """Per key frame: the lines used and the paper procedure's result."""

    index: int
    left: np.ndarray  # image line (3,)
    right: np.ndarray
    yaw: float  # rad
    pitch: float  # rad
    rounds: int
    confidence: float
    lateral: float  # car's offset from the lane centre, lane widths (image estimate)
    heading: float = 0.0  # car's heading relative to the lane (rad, CCW), from its lateral drift
    inlier: bool = True
    residuals: dict = field(default_factory=dict)
    road_edge: bool = False  # one of the two lines is the road's edge (a curb, a shoulder), not paint


@dataclass(frozen=True)
class Calibration:
    """A clip's camera: K, mount yaw/pitch/roll (rad), height (m) and how they were found."""

    width: int
    height_px: int
    focal: float
    yaw: float
    pitch: float
    roll: float
    camera_height: float
    key_frames: tuple[KeyFrameEstimate, ...] = ()
    spread: dict = field(default_factory=dict)
    residuals: dict = field(default_factory=dict)
    method: dict = field(default_factory=dict)
    candidates: dict = field(default_factory=dict)
    hood_v: int | None = None
    quality: dict = field(default_factory=dict)  # checks of the result (``gps_to_visual_speed``); {} in older files

    @property
    def yaw_deg(self) -> float:
        return math.degrees(self.yaw)

    @property
    def pitch_deg(self) -> float:
        return math.degrees(self.pitch)

    @property
    def K(self) -> np.ndarray:
        return image_from_camera(self.focal, self.width, self.height_px)

    @property
    def camera_from_ego(self) -> np.ndarray:
        return camera_from_ego(self.yaw, self.pitch, self.roll, self.camera_height)

    @property
    def image_from_ego_ground(self) -> np.ndarray:
        return image_from_ego_ground(self.K, self.camera_from_ego)

    def to_json(self, clip_id: str | None = None) -> dict:
        d = {
            "format": CALIBRATION_FORMAT,
            "version": FORMAT_VERSION,
            "clip_id": clip_id,
            "image_size": [int(self.width), int(self.height_px)],
            "K": np.round(self.K, 6).tolist(),
            "focal": round(float(self.focal), 6),
            "distortion": None,
            "yaw": round(float(self.yaw), 8),
            "pitch": round(float(self.pitch), 8),
            "roll": round(float(self.roll), 8),
            "yaw_deg": round(math.degrees(self.yaw), 6),
            "pitch_deg": round(math.degrees(self.pitch), 6),
            "roll_deg": round(math.degrees(self.roll), 6),
            "camera_height": round(float(self.camera_height), 8),
            "camera_from_ego": np.round(self.camera_from_ego, 8).tolist(),
            "horizon_v": round(float((self.height_px - 1) / 2.0 - self.focal * math.tan(self.pitch)), 3),
            "hood_v": None if self.hood_v is None else int(self.hood_v),
            "hood_rows": 0 if self.hood_v is None else int(self.height_px - self.hood_v),
            "key_frames": [int(k.index) for k in self.key_frames if k.inlier],
            "key_frame_estimates": [
                {
                    "index": int(k.index),
                    "inlier": bool(k.inlier),
                    "yaw_deg": round(math.degrees(k.yaw), 5),
                    "pitch_deg": round(math.degrees(k.pitch), 5),
                    "rounds": int(k.rounds),
                    "confidence": round(float(k.confidence), 4),
                    "lateral_offset": round(float(k.lateral), 4),
                    "heading_deg": round(math.degrees(k.heading), 5),
                    "left_line": np.round(k.left, 8).tolist(),
                    "right_line": np.round(k.right, 8).tolist(),
                    **{key: round(float(v), 5) for key, v in k.residuals.items()},
                    **({"road_edge": True} if k.road_edge else {}),
                }
                for k in self.key_frames
            ],
            "spread": self.spread,
            "residuals": self.residuals,
            "method": self.method,
            "candidates": self.candidates,
        }
        if self.quality:
            d["quality"] = self.quality
        if clip_id is None:
            d.pop("clip_id")
        return d

    @classmethod
    def from_json(cls, d: dict) -> "Calibration":
        kfs = []
        for k in d.get("key_frame_estimates", []):
            res = {key: k[key] for key in ("parallel_deg", "axis_deg", "width_h1", "centre_offset_h1") if key in k}
            kfs.append(
                KeyFrameEstimate(
                    index=int(k["index"]), left=np.asarray(k["left_line"], float), right=np.asarray(k["right_line"], float),
                    yaw=math.radians(k["yaw_deg"]), pitch=math.radians(k["pitch_deg"]), rounds=int(k.get("rounds", 0)),
                    confidence=float(k.get("confidence", 1.0)), lateral=float(k.get("lateral_offset", 0.0)),
                    heading=math.radians(k.get("heading_deg", 0.0)),
                    inlier=bool(k["inlier"]), residuals=res, road_edge=bool(k.get("road_edge", False)),
                )
            )
        return cls(
            width=int(d["image_size"][0]), height_px=int(d["image_size"][1]), focal=float(d["focal"]),
            yaw=float(d["yaw"]), pitch=float(d["pitch"]), roll=float(d["roll"]), camera_height=float(d["camera_height"]),
            key_frames=tuple(kfs), spread=dict(d.get("spread", {})), residuals=dict(d.get("residuals", {})),
            method=dict(d.get("method", {})), candidates=dict(d.get("candidates", {})), hood_v=d.get("hood_v"),
            quality=dict(d.get("quality", {})),
        )


# =========================================================================== pixelmap.json
@dataclass(frozen=True)
class PixelmapInfo:
    """``pixelmap.json`` of a clip, checked: its grid, clip id, geo origin and file paths."""

    grid: PixelmapGrid
    clip_id: str
    geo_origin: GeoOrigin
    meta_path: Path
    image_path: Path
    meta: dict
