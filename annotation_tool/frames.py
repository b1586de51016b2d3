"""Which camera frame saw a point of the map, and where that point is in the frame.

``FrameLocator`` goes map pixel -> world -> the frames that saw it (``FrameHit``), and
world -> frame pixel, from the clip folder's pixel map, its source map, the trajectory
and the calibration; it also reads the frames from the clip's video.
"""

from __future__ import annotations

import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bddmap.core.clipdir import ClipDir
from bddmap.core.errors import InputError
from bddmap.core.geometry import PixelmapGrid, project_ego_points, transform_points, world_from_ego
from bddmap.core.video import VideoReader
from bddmap.pixelmap.ipm import PixelmapConfig, ipm_footprint
from bddmap.pixelmap.stage import map_poses, read_source

__all__ = ["FrameHit", "FrameLocator"]

#: ``pixelmap_source.png``'s value of a pixel no frame wrote.
SOURCE_NONE = 65535


@dataclass(frozen=True)
class FrameHit:
    """The answer to "which camera frame shows this ground point".

    ``frame``: the frame to show (None: no frame saw the point); ``frames``: every frame
    that saw it, by time (the viewer's previous / next); ``reason``: ``source`` (the
    frame that wrote the map pixel, ``pixelmap_source.png``), ``footprint`` (the
    nearest frame whose IPM footprint contains the point), ``view`` (the nearest frame
    whose camera sees the point on the ground within ``view_range``) or ``none``.
    """

    world: tuple[float, float]
    pixel: tuple[int, int] | None  # pixel-map (u, v), None outside the map
    frame: int | None
    frames: tuple[int, ...]
    reason: str
    source: int | None  # pixelmap_source at the pixel (None: no frame wrote it)


class FrameLocator:
    """Map pixel -> world -> the camera frames that saw it, and world -> frame pixel.

    Built from a clip folder by ``FrameLocator.from_clip``: ``pixelmap.json`` (grid),
    ``pixelmap_source.png``, ``trajectory.json`` (poses), ``calibration.json`` (K,
    ``camera_from_ego``) and the pixel-map stage's config (range, hood rows), which
    gives every frame's IPM footprint exactly as the mosaic used it.
    """

    def __init__(self, grid: PixelmapGrid, source: np.ndarray | None, poses: np.ndarray, t: np.ndarray, K: np.ndarray,
                 camera_from_ego: np.ndarray, image_size: tuple[int, int], footprint: np.ndarray | None,
                 hood_rows: int = 0, frame_step: int = 1, start_ms: float | None = None, video: Path | None = None,
                 frame_count: int | None = None, view_range: float = 40.0):
        self.grid = grid
        self.source = source
        self.poses = np.asarray(poses, float)
        self.t = np.asarray(t, float)
        self.K = np.asarray(K, float)
        self.camera_from_ego = np.asarray(camera_from_ego, float)
        self.image_size = (int(image_size[0]), int(image_size[1]))
        self.footprint = None if footprint is None else _counter_clockwise(np.asarray(footprint, float))
        self.hood_rows = int(hood_rows)
        self.frame_step = max(1, int(frame_step))
        self.start_ms = start_ms
        self.video = None if video is None else Path(video)
        self.frame_count = int(frame_count if frame_count is not None else len(self.poses))
        self.view_range = float(view_range)
        self._reader = None
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_clip(cls, clip_dir, view_range: float = 40.0) -> "FrameLocator":
        clip = ClipDir(Path(clip_dir))
        pm = clip.load_pixelmap(require_image=False)
        traj = clip.load_trajectory()
        cal = clip.load_calibration()
        source = None
        if clip.exists("pixelmap_source"):
            source = read_source(clip, pm.grid)
        cfg_json = ((pm.meta.get("produced_by") or {}).get("config") or {}).get("pixelmap") or {}
        known = PixelmapConfig.__dataclass_fields__
        cfg = PixelmapConfig(**{k: v for k, v in cfg_json.items() if k in known})
        hood = int(pm.meta.get("hood_rows", cfg.hood_rows or 0))
        try:
            fp = ipm_footprint(cal.K, cal.camera_from_ego, cal.width, cal.height_px, hood, cfg).ego_polygon
        except ValueError:
            fp = None
        video, frame_count = None, len(traj.t)
        try:
            manifest = clip.load_manifest()
            video, _ = clip.source_paths(manifest)
            frame_count = int(manifest["frame_count"])
        except InputError:
            pass
        poses, _ = map_poses(clip, traj.poses, pm.meta)  # the refined poses where --refine drew the map
        return cls(pm.grid, source, poses, traj.t, cal.K, cal.camera_from_ego, (cal.width, cal.height_px), fp,
                   hood_rows=hood, frame_step=cfg.frame_step, start_ms=None if traj.origin is None else traj.start_ms, video=video,
                   frame_count=frame_count, view_range=view_range)

    # ------------------------------------------------------------------ map side
    def pixel_of(self, xy) -> tuple[int, int] | None:
        """Pixel-map pixel (u, v) whose cell contains world ``xy``; None outside the map."""
        u, v = transform_points(self.grid.pixelmap_from_world(), np.asarray(xy, float)[None])[0]
        u, v = int(np.floor(u + 0.5)), int(np.floor(v + 0.5))
        if 0 <= u < self.grid.width and 0 <= v < self.grid.height:
            return u, v
        return None

    def source_at(self, xy) -> int | None:
        """The frame that wrote the map pixel at world ``xy`` (None: no frame or no source map)."""
        px = self.pixel_of(xy)
        if px is None or self.source is None:
            return None
        s = int(self.source[px[1], px[0]])
        return None if s == SOURCE_NONE or s >= len(self.poses) else s

    def _ego(self, xy) -> np.ndarray:
        """(N, 2) ego (x, y) of world ``xy`` in every frame (NaN where the pose is not finite)."""
        p = self.poses
        dx, dy = xy[0] - p[:, 0], xy[1] - p[:, 1]
        c, s = np.cos(p[:, 2]), np.sin(p[:, 2])
        return np.stack([c * dx + s * dy, -s * dx + c * dy], axis=1)

    def _used(self) -> np.ndarray:
        n = len(self.poses)
        used = np.isfinite(self.poses).all(axis=1)
        used &= (np.arange(n) % self.frame_step) == 0
        return used

    def footprint_frames(self, xy, margin: float | None = None) -> np.ndarray:
        """Frames (ascending) whose IPM footprint (the ground the mosaic took from them)
        contains world ``xy``, the polygon grown by ``margin`` metres (default half a map
        pixel: the mosaic's rasterized footprint includes pixels its edge crosses)."""
        if self.footprint is None:
            return np.zeros(0, int)
        margin = 0.5 * self.grid.resolution if margin is None else float(margin)
        e = self._ego(np.asarray(xy, float))
        a = self.footprint
        d = np.roll(a, -1, axis=0) - a
        # (N, E) signed distances to the edges' lines; counter-clockwise convex polygon:
        # inside <=> all >= 0
        dist = (d[None, :, 0] * (e[:, None, 1] - a[None, :, 1]) - d[None, :, 1] * (e[:, None, 0] - a[None, :, 0])) \
            / np.hypot(d[:, 0], d[:, 1])[None, :]
        inside = np.all(dist >= -margin, axis=1) & self._used()
        return np.nonzero(inside)[0]

    def view_frames(self, xy) -> np.ndarray:
        """Frames (ascending) whose camera sees world ``xy`` on the ground: inside the image,
        above the hood, in front and within ``view_range`` metres."""
        e = self._ego(np.asarray(xy, float))
        pts = np.c_[e, np.zeros(len(e))]
        uv, depth = project_ego_points(self.K, self.camera_from_ego, pts)
        W, H = self.image_size
        with np.errstate(invalid="ignore"):
            ok = (depth > 0.5) & (np.hypot(e[:, 0], e[:, 1]) <= self.view_range)
            ok &= (uv[:, 0] >= -0.5) & (uv[:, 0] <= W - 0.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] <= H - 0.5 - self.hood_rows)
        return np.nonzero(ok & np.isfinite(self.poses).all(axis=1))[0]

    def _nearest(self, frames: np.ndarray, xy) -> int:
        e = self._ego(np.asarray(xy, float))[frames]
        return int(frames[int(np.argmin(np.hypot(e[:, 0], e[:, 1])))])

    def lookup(self, xy) -> FrameHit:
        """Which frame to show for world ``xy`` and which frames saw it (see ``FrameHit``)."""
        xy = (float(xy[0]), float(xy[1]))
        px = self.pixel_of(xy)
        src = self.source_at(xy)
        frames = self.footprint_frames(xy)
        if src is not None:
            if src not in frames:
                frames = np.union1d(frames, [src])
            return FrameHit(xy, px, src, tuple(int(f) for f in frames), "source", src)
        if len(frames):
            return FrameHit(xy, px, self._nearest(frames, xy), tuple(int(f) for f in frames), "footprint", None)
        frames = self.view_frames(xy)
        if len(frames):
            return FrameHit(xy, px, self._nearest(frames, xy), tuple(int(f) for f in frames), "view", None)
        return FrameHit(xy, px, None, (), "none", None)

    # ------------------------------------------------------------------ frame side
    def project(self, frame: int, xy) -> tuple[float, float, float]:
        """World ground point ``xy`` in frame ``frame``: (u, v) image pixel (OpenCV centres)
        and the depth in metres (u, v NaN behind the camera)."""
        e = transform_points(np.linalg.inv(world_from_ego(self.poses[int(frame)])), np.asarray(xy, float)[None])[0]
        uv, depth = project_ego_points(self.K, self.camera_from_ego, np.array([[e[0], e[1], 0.0]]))
        return float(uv[0, 0]), float(uv[0, 1]), float(depth[0])

    def in_image(self, u: float, v: float, margin: float = 3.0) -> bool:
        """(u, v) on the frame, or at most ``margin`` pixels past its edge (the map's
        rasterized footprints reach slightly past the image, ``BORDER_REPLICATE``)."""
        W, H = self.image_size
        m = float(margin)
        return bool(np.isfinite(u) and np.isfinite(v) and -0.5 - m <= u <= W - 0.5 + m and -0.5 - m <= v <= H - 0.5 + m)

    def frame_time(self, frame: int) -> float:
        """Seconds since the first frame."""
        return float(self.t[int(frame)])

    def frame_utc(self, frame: int) -> str | None:
        """UTC time of the frame (from the info JSON's ``startTime``), ISO 8601 to the millisecond."""
        if self.start_ms is None:
            return None
        ms = self.start_ms + 1000.0 * self.frame_time(frame)
        return time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(ms / 1000.0)) + f".{int(round(ms)) % 1000:03d} UTC"

    def distance(self, frame: int, xy) -> float:
        """Ground distance (m) from the frame's ego origin to ``xy``."""
        e = self._ego(np.asarray(xy, float))[int(frame)]
        return float(np.hypot(e[0], e[1]))

    def read_frame(self, frame: int) -> np.ndarray:
        """Frame ``frame`` of the clip's video, BGR (H, W, 3); the last 8 are cached."""
        frame = int(frame)
        with self._lock:
            if frame in self._cache:
                self._cache.move_to_end(frame)
                return self._cache[frame]
            if self.video is None:
                raise InputError("the clip has no video (clip.json missing)")
            if not self.video.is_file():
                raise InputError("video not found (clip.json's path)", self.video)
            if self._reader is None:
                self._reader = VideoReader(self.video, frame_count=self.frame_count)
            img = self._reader.read(frame)
            self._cache[frame] = img
            while len(self._cache) > 8:
                self._cache.popitem(last=False)
            return img

    def close(self) -> None:
        with self._lock:
            if self._reader is not None:
                self._reader.close()
                self._reader = None
            self._cache.clear()


def _counter_clockwise(poly: np.ndarray) -> np.ndarray:
    x, y = poly[:, 0], poly[:, 1]
    area2 = float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))
    return poly[::-1].copy() if area2 < 0 else poly
