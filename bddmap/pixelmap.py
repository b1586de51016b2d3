"""Ground-plane pixel map by inverse perspective mapping (IPM), newest frame on top.

Paper appendix A.2: "with ego poses per frame, constant intrinsic matrix and
optimized extrinsic matrix, we construct the ground plane pixel map with IPM;
for overlapping area, pixels are overwritten by the most recent frame."

Convention:
    The mosaic lives on a global north-up grid of the world frame with pixel
    (col, row) centred at world ``((col + 0.5) r, -(row + 0.5) r)``; tiles of
    ``tile x tile`` pixels are allocated when a frame first touches them, so
    memory grows with the area driven over, not with the bounding box.  The
    written files crop that grid to the written extent and store
    ``world_from_pixelmap`` (data_spec/frames.md) in ``pixelmap.json``.

Per frame i, one homography maps the image to the grid:
``grid_from_image = grid_from_world @ world_from_ego(pose_i) @ inv(image_from_ego_ground)``.
Only the near ground is used: rows below the horizon (with a margin), ground
points within ``max_range`` ahead and ``max_lateral`` to each side, and never
the ego hood band at the bottom of the frame.
"""

from __future__ import annotations

import queue
import threading
from dataclasses import asdict, dataclass
from typing import Callable, Iterable, Iterator

import cv2
import numpy as np

from .geometry import PixelmapGrid, image_from_ego_ground, transform_points, unproject_to_ground, world_from_ego

SOURCE_NONE = 65535


@dataclass(frozen=True)
class PixelmapConfig:
    resolution: float = 0.05  # metres per map pixel
    max_range: float = 22.0  # use ground up to this far ahead of the camera (m)
    max_lateral: float = 12.0  # ... and this far to each side (m)
    min_range: float = 0.0  # ... and no nearer than this (m)
    horizon_margin_deg: float = 3.0  # rows at least this angle below the horizon
    tile: int = 512  # tile size in map pixels
    hood_rows: int | None = None  # rows of ego hood at the bottom; None = detect per clip
    frame_step: int = 1  # use every n-th frame
    refine: bool = False  # refine the poses by registering frames against each other (bddmap/refine.py)

    def to_json(self) -> dict:
        return asdict(self)


# --------------------------------------------------------------------------- mosaic
class TiledMosaic:
    """A sparse BGR + source-index raster on the global grid of resolution ``r``.

    ``write(patch, valid, row0, col0, index)`` overwrites the pixels where ``valid``.
    """

    def __init__(self, resolution: float, tile: int = 512):
        self.resolution = float(resolution)
        self.tile = int(tile)
        self.tiles: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self.extent = None  # (row_min, row_max, col_min, col_max) written, inclusive
        self.frames_written = 0

    def grid_from_world(self) -> np.ndarray:
        r = self.resolution
        return np.array([[1 / r, 0.0, -0.5], [0.0, -1 / r, -0.5], [0.0, 0.0, 1.0]])

    def _tile(self, key):
        t = self.tiles.get(key)
        if t is None:
            T = self.tile
            t = (np.zeros((T, T, 3), np.uint8), np.full((T, T), SOURCE_NONE, np.uint16))
            self.tiles[key] = t
        return t

    def write(self, patch: np.ndarray, valid: np.ndarray, row0: int, col0: int, index: int) -> int:
        """Write ``patch`` (h, w, 3) where ``valid`` (h, w) at grid (row0, col0); returns pixels written."""
        if index >= SOURCE_NONE:
            raise ValueError(f"frame index {index} does not fit uint16 source map")
        valid = np.ascontiguousarray(valid, dtype=bool)
        rows, cols = np.nonzero(valid.any(axis=1))[0], np.nonzero(valid.any(axis=0))[0]
        if len(rows) == 0:
            return 0
        r_lo, r_hi = int(row0 + rows[0]), int(row0 + rows[-1])
        c_lo, c_hi = int(col0 + cols[0]), int(col0 + cols[-1])
        T = self.tile
        n = 0
        for tr in range(r_lo // T, r_hi // T + 1):
            for tc in range(c_lo // T, c_hi // T + 1):
                # overlap of this tile with the patch, in grid coordinates
                gr0, gr1 = max(tr * T, r_lo), min((tr + 1) * T - 1, r_hi)
                gc0, gc1 = max(tc * T, c_lo), min((tc + 1) * T - 1, c_hi)
                pr, pc = slice(gr0 - row0, gr1 - row0 + 1), slice(gc0 - col0, gc1 - col0 + 1)
                m = valid[pr, pc]
                if not m.any():
                    continue
                img, src = self._tile((tr, tc))
                tr_, tc_ = slice(gr0 - tr * T, gr1 - tr * T + 1), slice(gc0 - tc * T, gc1 - tc * T + 1)
                # OpenCV's masked copy and np.putmask are ~8x faster than boolean indexing
                cv2.copyTo(patch[pr, pc], m.view(np.uint8), img[tr_, tc_])
                np.putmask(src[tr_, tc_], m, index)
                n += int(np.count_nonzero(m))
        if self.extent is None:
            self.extent = (r_lo, r_hi, c_lo, c_hi)
        else:
            e = self.extent
            self.extent = (min(e[0], r_lo), max(e[1], r_hi), min(e[2], c_lo), max(e[3], c_hi))
        self.frames_written += 1
        return n

    def grid(self) -> PixelmapGrid:
        """The written extent as a PixelmapGrid (world_from_pixelmap of the output files)."""
        if self.extent is None:
            raise ValueError("nothing written")
        r0, r1, c0, c1 = self.extent
        r = self.resolution
        return PixelmapGrid(
            x0=float((c0 + 0.5) * r), y0=float(-(r0 + 0.5) * r), resolution=r, width=int(c1 - c0 + 1), height=int(r1 - r0 + 1)
        )

    def strips(self) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """Yield (bgr, source) horizontal strips of the written extent, top to bottom."""
        r0, r1, c0, c1 = self.extent
        T = self.tile
        width = c1 - c0 + 1
        for tr in range(r0 // T, r1 // T + 1):
            gr0, gr1 = max(tr * T, r0), min((tr + 1) * T - 1, r1)
            h = gr1 - gr0 + 1
            bgr = np.zeros((h, width, 3), np.uint8)
            src = np.full((h, width), SOURCE_NONE, np.uint16)
            for tc in range(c0 // T, c1 // T + 1):
                t = self.tiles.get((tr, tc))
                if t is None:
                    continue
                gc0, gc1 = max(tc * T, c0), min((tc + 1) * T - 1, c1)
                ts = (slice(gr0 - tr * T, gr1 - tr * T + 1), slice(gc0 - tc * T, gc1 - tc * T + 1))
                bgr[:, gc0 - c0 : gc1 - c0 + 1] = t[0][ts]
                src[:, gc0 - c0 : gc1 - c0 + 1] = t[1][ts]
            yield bgr, src

    def to_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """The whole written extent in memory (for small maps and tests)."""
        parts = list(self.strips())
        return np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])

    @property
    def nbytes(self) -> int:
        return len(self.tiles) * self.tile * self.tile * 5


# --------------------------------------------------------------------------- IPM
@dataclass(frozen=True)
class IpmFootprint:
    """The part of every frame that is projected: image rows [v0, v1] and the ego
    ground polygon (clip of the image footprint by the range box)."""

    v0: int
    v1: int
    ego_polygon: np.ndarray  # (n, 2) ego ground points, counter-clockwise
    ego_from_image: np.ndarray  # 3x3 homography image -> ego ground


def ipm_footprint(K, cam_from_ego, width: int, height: int, hood_rows: int, cfg: PixelmapConfig) -> IpmFootprint:
    """Rows and ground polygon used for IPM for one camera (constant per clip)."""
    H = image_from_ego_ground(K, cam_from_ego)
    ego_from_image = np.linalg.inv(H)
    v1 = height - 1 - int(hood_rows)
    if v1 < 1:
        raise ValueError("the hood band covers the whole frame")
    # horizon: the image row of a ground point at infinity straight ahead, per column
    far = np.array([[1e7, y, 0.0] for y in (-1e6, 0.0, 1e6)])
    R = np.asarray(cam_from_ego)[:3, :3]
    pc = far @ R.T
    v_horizon = float(np.max((K @ pc.T)[1] / (K @ pc.T)[2]))
    v_margin = v_horizon + K[1, 1] * np.tan(np.radians(cfg.horizon_margin_deg))
    # the far edge of the range box, projected
    ys = np.linspace(-cfg.max_lateral, cfg.max_lateral, 9)
    edge = transform_points(H, np.c_[np.full_like(ys, cfg.max_range), ys])
    v_range = float(np.nanmin(edge[:, 1]))
    v0 = int(np.clip(np.ceil(max(v_margin, v_range, 0.0)), 0, v1 - 1))
    # image footprint (rows v0..v1) on the ground, clipped by the range box
    corners = np.array([[-0.5, v0], [width - 0.5, v0], [width - 0.5, v1 + 0.5], [-0.5, v1 + 0.5]])
    quad, valid = unproject_to_ground(K, cam_from_ego, corners)
    if not valid.all():
        raise ValueError("IPM rows reach the horizon; lower max_range or check the calibration")
    from shapely.geometry import Polygon, box

    poly = Polygon(quad).buffer(0).intersection(box(cfg.min_range, -cfg.max_lateral, cfg.max_range, cfg.max_lateral))
    if poly.is_empty or poly.area < 1.0:
        raise ValueError("the IPM footprint is empty")
    poly = poly.convex_hull
    pts = np.asarray(poly.exterior.coords)[:-1]
    return IpmFootprint(v0=v0, v1=v1, ego_polygon=pts, ego_from_image=ego_from_image)


def warp_frame(frame: np.ndarray, pose, fp: IpmFootprint, grid_from_world: np.ndarray):
    """Warp one frame onto the grid.  Returns (patch (h,w,3), valid (h,w), row0, col0) or None."""
    W_e = world_from_ego(np.asarray(pose, dtype=float))
    grid_from_ego = grid_from_world @ W_e
    poly_g = transform_points(grid_from_ego, fp.ego_polygon)
    c0, r0 = np.floor(poly_g.min(axis=0)).astype(int)
    c1, r1 = np.ceil(poly_g.max(axis=0)).astype(int)
    w, h = c1 - c0 + 1, r1 - r0 + 1
    shift_local = np.array([[1.0, 0, -c0], [0, 1.0, -r0], [0, 0, 1.0]])
    shift_crop = np.array([[1.0, 0, 0], [0, 1.0, fp.v0], [0, 0, 1.0]])
    M = shift_local @ grid_from_ego @ fp.ego_from_image @ shift_crop
    crop = frame[fp.v0 : fp.v1 + 1]
    patch = cv2.warpPerspective(crop, M, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    valid = np.zeros((h, w), np.uint8)
    cv2.fillPoly(valid, [np.round((poly_g - [c0, r0]) * 16).astype(np.int32)], 1, lineType=cv2.LINE_8, shift=4)
    return patch, valid.astype(bool), int(r0), int(c0)


# --------------------------------------------------------------------------- driver
def _prefetch(frames: Iterable, depth: int = 8) -> Iterator:
    """Decode in a background thread (OpenCV releases the GIL) so decode and warp overlap."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    done = object()
    err: list[BaseException] = []

    def work():
        try:
            for item in frames:
                q.put(item)
        except BaseException as e:  # re-raised in the consumer
            err.append(e)
        finally:
            q.put(done)

    t = threading.Thread(target=work, daemon=True)
    t.start()
    while True:
        item = q.get()
        if item is done:
            break
        yield item
    t.join()
    if err:
        raise err[0]


def build_mosaic(
    frames: Iterable[tuple[int, np.ndarray]],
    poses: np.ndarray,
    K: np.ndarray,
    cam_from_ego: np.ndarray,
    hood_rows: int,
    cfg: PixelmapConfig,
    on_frame: Callable[[int], None] | None = None,
    prefetch: bool = True,
) -> TiledMosaic:
    """IPM every (index, frame) onto a TiledMosaic in the given order (newest last wins).

    ``poses`` (N, 3) world_from_ego per frame index; K, cam_from_ego per data_spec/frames.md.
    """
    mosaic = TiledMosaic(cfg.resolution, cfg.tile)
    G = mosaic.grid_from_world()
    fp = None
    it = _prefetch(frames) if prefetch else iter(frames)
    for index, frame in it:
        if fp is None:
            fp = ipm_footprint(K, cam_from_ego, frame.shape[1], frame.shape[0], hood_rows, cfg)
        if np.all(np.isfinite(poses[index])):
            patch, valid, r0, c0 = warp_frame(frame, poses[index], fp, G)
            mosaic.write(patch, valid, r0, c0, index)
        if on_frame is not None:
            on_frame(index)
    return mosaic


def write_mosaic(mosaic: TiledMosaic, png_path, source_path) -> PixelmapGrid:
    """Stream the mosaic to ``pixelmap.png`` (BGR) and ``pixelmap_source.png`` (uint16), atomically."""
    from .io import atomic_path
    from .pngstream import PngStreamWriter

    grid = mosaic.grid()
    with atomic_path(png_path) as tmp_img, atomic_path(source_path) as tmp_src:
        with open(tmp_img, "wb") as fi, open(tmp_src, "wb") as fs:
            wi = PngStreamWriter(fi, grid.width, grid.height, 3, np.uint8)
            ws = PngStreamWriter(fs, grid.width, grid.height, 1, np.uint16)
            for bgr, src in mosaic.strips():
                wi.write(bgr)
                ws.write(src)
            wi.close()
            ws.close()
    return grid


# --------------------------------------------------------------------------- the stage
STAGE = "pixelmap"


@dataclass(frozen=True)
class StageResult:
    clip: object
    meta: dict
    skipped: bool


def hood_rows_for_clip(video, calibration, frame_count: int, moving=None, margin_frac: float = 0.01) -> int:
    """Rows of ego hood at the bottom of the clip's frames (never written into the map).

    Uses the calibration's estimate (``hood_v``) when it has one, else estimates it
    from ~16 frames spread over the moving part of the clip
    (``bddmap.calibration.estimate_hood``); a margin of ``margin_frac`` of the
    height is added so the hood's soft edge never leaks into the map.
    """
    import cv2

    from .calibration import estimate_hood
    from .video import VideoReader

    H = calibration.height_px
    hood_v = calibration.hood_v
    if hood_v is None:
        idx = np.arange(frame_count)
        if moving is not None and np.count_nonzero(moving) >= 16:
            idx = idx[np.asarray(moving, bool)]
        pick = idx[np.linspace(0, len(idx) - 1, min(16, len(idx))).astype(int)]
        with VideoReader(video, frame_count=frame_count) as v:
            grey = [cv2.cvtColor(v.read(int(i)), cv2.COLOR_BGR2GRAY) for i in sorted(set(pick.tolist()))]
        hood_v = estimate_hood(grey)
    if hood_v is None:
        return 0
    return int(min(H - 2, H - hood_v + int(np.ceil(margin_frac * H))))


def run_stage(clip, config: PixelmapConfig = PixelmapConfig(), force: bool = False, quiet: bool = True) -> StageResult:
    """The pixel-map stage of a calibrated clip folder: writes ``pixelmap.png``,
    ``pixelmap_source.png`` and ``pixelmap.json`` (written last: it carries the
    provenance of all three).  Skips when up to date."""
    import time

    from .calibration import load_calibration
    from .clipdir import file_fingerprint
    from .ingest import load_manifest, source_paths
    from .progress import progress
    from .schemas import validate
    from .trajectory import load_trajectory
    from .video import VideoReader

    manifest = load_manifest(clip)
    video, _ = source_paths(clip, manifest)
    stage_cfg = {"pixelmap": config.to_json()}
    inputs = {"video": video, "trajectory": clip.path("trajectory"), "calibration": clip.path("calibration")}
    if not force and clip.is_up_to_date("pixelmap_meta", STAGE, stage_cfg, inputs, outputs=("pixelmap", "pixelmap_source")):
        return StageResult(clip, clip.load_json("pixelmap_meta"), skipped=True)
    t0 = time.perf_counter()
    traj = load_trajectory(clip)
    cal = load_calibration(clip)
    n = int(manifest["frame_count"])
    hood = config.hood_rows if config.hood_rows is not None else hood_rows_for_clip(video, cal, n, traj.moving)
    poses = traj.poses
    refined = None
    if config.refine:  # bddmap/refine.py; trajectory.json is left as it is
        from .refine import refine_clip_poses

        refined = refine_clip_poses(video, n, poses, cal.K, cal.camera_from_ego, hood)
        poses = refined.poses
    # frames the car stood still at add nothing but overwrite with the same view: keep them
    # (the newest frame wins, as the paper does) but never beyond the trajectory.
    bar = progress(total=(n + config.frame_step - 1) // config.frame_step, desc="pixelmap", quiet=quiet, unit="frame")
    with VideoReader(video, frame_count=n) as v:
        mosaic = build_mosaic(
            v.iter_frames(0, n, config.frame_step), poses, cal.K, cal.camera_from_ego, hood, config,
            on_frame=lambda i: bar.update(1),
        )
    bar.close()
    if mosaic.extent is None:
        from .errors import InputError

        raise InputError("no frame could be projected onto the ground", video)
    grid = write_mosaic(mosaic, clip.path("pixelmap"), clip.path("pixelmap_source"))
    meta = {
        "format": "bddmap.pixelmap",
        "version": 1,
        "clip_id": manifest["clip_id"],
        "image": "pixelmap.png",
        "source_image": "pixelmap_source.png",
        "width": grid.width,
        "height": grid.height,
        "resolution": grid.resolution,
        "world_from_pixelmap": grid.world_from_pixelmap().tolist(),
        "geo_origin": traj.origin.to_json(),
        "frames_written": mosaic.frames_written,
        "source_none": SOURCE_NONE,
        "hood_rows": int(hood),
        "max_range": config.max_range,
        "tiles": {"size": mosaic.tile, "count": len(mosaic.tiles)},
    }
    if refined is not None:
        meta["refined_poses"] = refined.to_json()
    record = clip.make_record(STAGE, stage_cfg, inputs)
    record["outputs"] = {k: file_fingerprint(clip.path(k)) for k in ("pixelmap", "pixelmap_source")}
    validate("pixelmap", {**meta, "produced_by": record}, clip.path("pixelmap_meta"))
    clip.save_json("pixelmap_meta", meta, record)
    seconds = time.perf_counter() - t0
    clip.save_report(STAGE, {"seconds": round(seconds, 3), "frames": mosaic.frames_written, "tiles": len(mosaic.tiles),
                             "tile_megabytes": round(mosaic.nbytes / 2**20, 1), "hood_rows": int(hood)})
    return StageResult(clip, {**meta, "produced_by": record}, skipped=False)
