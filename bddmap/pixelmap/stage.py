"""Ground-plane pixel map by inverse perspective mapping (IPM), newest frame on top.

Paper appendix A.2: "with ego poses per frame, constant intrinsic matrix and
optimized extrinsic matrix, we construct the ground plane pixel map with IPM;
for overlapping area, pixels are overwritten by the most recent frame."

The stage's modules: :mod:`.mosaic` (the tiled raster on the global grid, its
conventions and PNG writing), :mod:`.ipm` (per-frame footprint, warping, ownership
planning and :func:`~.ipm.build_mosaic`), :mod:`.prefetch` (decode ahead),
:mod:`.refine` (optional pose refinement); this module is the stage itself
(``run_stage``: hood rows, the one pass over the video, ``pixelmap.json``).

How the stage is fast (``run_stage``; figures from ``scripts/bench_pixelmap.py``):

1. **Ownership first** (``ipm.plan_ownership``): before any image is read, the frames'
   footprints claim map pixels from the newest frame to the oldest, which fills the
   source map exactly as "newest overwrites" would, and leaves each frame the exact
   list of pixels it owns (:class:`.mosaic.Owned`; a moving car's frame owns a thin band).
2. **Decode only what is used** (``VideoReader.iter_bands``): PyAV decodes in a
   background thread, started before the planning so both overlap; only the image
   rows of the footprint (and of the elements detector, when it shares the pass)
   are converted to BGR.
3. **Sample only owned pixels** (``ipm.sample_owned``): one ``cv2.remap`` per frame at
   the owned pixels, the same homography and bilinear sampling as
   ``cv2.warpPerspective`` of the footprint would use.
4. The elements detector consumes the same frames; its vectorisation runs in a
   thread while the PNGs are streamed out (zlib releases the GIL).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..calibration.hood import estimate_hood
from ..core.clipdir import file_fingerprint
from ..core.errors import InputError
from ..core.geometry import PixelmapGrid, origin_to_json
from ..core.io import read_image
from ..core.progress import progress
from ..core.stage import ClipStage, StageResult, run_clip_stage
from ..core.video import VideoReader
from .ipm import PixelmapConfig, build_mosaic, ipm_footprint
from .mosaic import SOURCE_NONE, TiledMosaic, write_mosaic
from .refine import refine_clip_poses

# --------------------------------------------------------------------------- the stage
STAGE = "pixelmap"


#: the pixel-map stage's files: ``pixelmap.json`` (written last) carries the record of all three
PIXELMAP = ClipStage(STAGE, "pixelmap_meta", outputs=("pixelmap", "pixelmap_source"))


@dataclass(frozen=True)
class _Built:
    """What the pixel-map pass made, before it is written."""

    mosaic: TiledMosaic
    hood: int
    trajectory: object
    refined: object


def hood_rows_for_clip(video, calibration, frame_count: int, moving=None, margin_frac: float = 0.01) -> int:
    """Rows of ego hood at the bottom of the clip's frames (never written into the map).

    Uses the calibration's estimate (``hood_v``) when it has one, else estimates it
    from ~16 frames spread over the moving part of the clip
    (``bddmap.calibration.hood.estimate_hood``); a margin of ``margin_frac`` of the
    height is added so the hood's soft edge never leaks into the map.
    """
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


#: what a pixel map shows: its written pixels this far (m) in from their edge (the last metre at the
#: edge is the blurred far border of a frame's view, or a curb just at the edge of it)
SHOWN_INSET_M = 1.0


def read_source(clip, grid) -> np.ndarray:
    """A clip folder's ``pixelmap_source.png`` (the frame that wrote each pixel), checked against the
    map's ``grid``: ``InputError`` unless it is a uint16 image of the grid's size."""
    src = read_image(clip.path("pixelmap_source"), unchanged=True)
    if src.dtype != np.uint16 or src.shape != (grid.height, grid.width):
        raise InputError(f"expected a {grid.width} x {grid.height} uint16 image", clip.path("pixelmap_source"))
    return src


class WrittenBlocks:
    """Which blocks of ``step`` x ``step`` pixels of a source raster (``pixelmap_source.png``, the
    frame that wrote each pixel; ``none`` where none did) a frame wrote, from its rows given strip
    by strip, top to bottom (as the pixel map is written, or the whole image at once).  Blocks start
    at the raster's first row and column; the last ones are padded with unwritten pixels."""

    def __init__(self, width: int, none: int = SOURCE_NONE, step: int = 4):
        self.width, self.none, self.step = int(width), int(none), int(step)
        self._carry: np.ndarray | None = None
        self._rows: list[np.ndarray] = []
        self._kernel = np.ones((self.step, self.step), np.uint8)

    def add(self, src: np.ndarray) -> None:
        """The next rows (h, width) of the raster (uint16)."""
        if self._carry is not None:
            src = np.concatenate([self._carry, src])
            self._carry = None
        n = len(src) // self.step * self.step
        if n < len(src):
            self._carry = src[n:].copy()
        if n:
            self._rows.append(self._blocks(src[:n]))

    def result(self) -> np.ndarray:
        """(ceil(h / step), ceil(width / step)) uint8: 1 where a frame wrote a pixel of the block."""
        if self._carry is not None:
            c = self._carry
            self._carry = None
            pad = np.full((self.step - len(c), self.width), self.none, np.uint16)
            self._rows.append(self._blocks(np.concatenate([c, pad])))
        return np.concatenate(self._rows) if self._rows else np.zeros((0, -(-self.width // self.step)), np.uint8)

    def _blocks(self, src: np.ndarray) -> np.ndarray:
        step, w = self.step, self.width
        W = -(-w // step) * step
        if W != w:
            src = cv2.copyMakeBorder(src, 0, 0, 0, W - w, cv2.BORDER_CONSTANT, value=self.none)
        # any pixel of a block written: its smallest index is not "none" (none is the largest value);
        # the block minimum by a min filter anchored at the block's first pixel (fast, unlike a reshape)
        block_min = cv2.erode(src, self._kernel, anchor=(0, 0), borderType=cv2.BORDER_REPLICATE)
        return (block_min[::step, ::step] < self.none).astype(np.uint8)


def shown_from_written(seen: np.ndarray, grid, inset: float = SHOWN_INSET_M, step: int = 4):
    """:func:`shown_mask` from the written blocks (:class:`WrittenBlocks`) of the pixel map on ``grid``."""
    half = grid.resolution * (step - 1) / 2.0
    coarse = PixelmapGrid(x0=grid.x0 + half, y0=grid.y0 - half, resolution=grid.resolution * step,
                          width=seen.shape[1], height=seen.shape[0])
    r = int(round(inset / coarse.resolution))
    if r > 0:
        seen = cv2.erode(seen, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1)),
                         borderType=cv2.BORDER_CONSTANT, borderValue=0)
    return seen, coarse


def shown_mask(clip, grid, inset: float = SHOWN_INSET_M, step: int = 4):
    """What the pixel map on ``grid`` shows: (uint8 mask, its ``PixelmapGrid``), on blocks of
    ``step`` x ``step`` pixels (0.2 m at the default 0.05 m): a block is shown when a frame wrote one
    of its pixels (``pixelmap_source.png``; as ``elements.evaluate.seen_area`` takes it) and it lies
    ``inset`` m in from the unwritten ones, the ground beyond the image's border included (the
    image is cropped to the written pixels).  The pixel-map pass gives the same from the raster it
    writes (:class:`WrittenBlocks`, :func:`shown_from_written`) without reading the file back."""
    src = read_source(clip, grid)
    blocks = WrittenBlocks(src.shape[1], int(clip.load_json("pixelmap_meta").get("source_none", SOURCE_NONE)), step)
    blocks.add(src)
    return shown_from_written(blocks.result(), grid, inset, step)


def map_poses(clip, poses: np.ndarray | None = None, meta: dict | None = None) -> tuple[np.ndarray, str]:
    """The poses the clip's pixel map was drawn with, ``(N, 3)`` (x, y, yaw), and where they come
    from: ``pixelmap.json`` ``refined_poses`` when ``--refine`` made the map
    (``"pixelmap_refined"``; a frame without one keeps the trajectory's pose), else the
    trajectory's, ``poses`` (default: ``trajectory.json``'s; ``"trajectory"``).  What lies on
    ``pixelmap.png`` (the pre-annotations, the review's frame lookup, the reviewed annotation, so
    the exports' and NeMO's per-frame poses) must use these.  ``InputError`` when ``pixelmap.json``'s
    refined poses are not one per trajectory frame."""
    poses = clip.load_trajectory().poses if poses is None else np.asarray(poses, float)
    if meta is None and clip.exists("pixelmap_meta"):
        meta = clip.load_json("pixelmap_meta")
    rp = (meta or {}).get("refined_poses")
    if not rp:
        return poses, "trajectory"
    cols = [rp.get(k) for k in ("x", "y", "yaw")]
    if rp.get("frame_count") != len(poses) or any(not isinstance(c, list) or len(c) != len(poses) for c in cols):
        raise InputError(f"$.refined_poses: not one pose per frame of trajectory.json ({len(poses)} frames): the "
                         f"pixel map was built from another trajectory; build it again (--force)", clip.path("pixelmap_meta"))
    refined = np.array([[np.nan if v is None else v for v in c] for c in cols], float).T
    ok = np.isfinite(refined).all(axis=1)  # a frame without a refined pose keeps the trajectory's, whole
    return np.where(ok[:, None], refined, poses), "pixelmap_refined"


def _stage_inputs(clip, config: PixelmapConfig):
    manifest = clip.load_manifest()
    video, _ = clip.source_paths(manifest)
    inputs = {"video": video, "trajectory": clip.path("trajectory"), "calibration": clip.path("calibration")}
    return manifest, video, {"pixelmap": config.to_json()}, inputs


def is_up_to_date(clip, config: PixelmapConfig = PixelmapConfig()) -> bool:
    """Whether the clip's pixel map is up to date for ``config`` (run_stage would skip)."""
    _, _, stage_cfg, inputs = _stage_inputs(clip, config)
    return PIXELMAP.up_to_date(clip, stage_cfg, inputs)


def run_stage(clip, config: PixelmapConfig = PixelmapConfig(), force: bool = False, quiet: bool = True,
              frame_consumer=None) -> StageResult:
    """The pixel-map stage of a calibrated clip folder: writes ``pixelmap.png``,
    ``pixelmap_source.png`` and ``pixelmap.json`` (written last: it carries the
    provenance of all three).  Skips when up to date.

    ``frame_consumer``: an object with ``start(poses, K, cam_from_ego, hood_rows,
    frame_count)`` and ``__call__(index, frame)`` that sees every decoded frame (in the
    decode thread), so a later stage needs no second decode (``elements.SharedEvidence``).
    """
    manifest, video, stage_cfg, inputs = _stage_inputs(clip, config)
    built: list[_Built] = []

    def compute() -> _Built:
        built.append(_build(clip, manifest, video, config, quiet, frame_consumer))
        return built[0]

    def save(b: _Built, record: dict) -> dict:
        return _save(clip, manifest, config, b, record, frame_consumer)

    def report(meta: dict, seconds: float) -> dict:
        b = built[0]
        return {"seconds": round(seconds, 3), "frames": b.mosaic.frames_written, "tiles": len(b.mosaic.tiles),
                "tile_megabytes": round(b.mosaic.nbytes / 2**20, 1), "hood_rows": int(b.hood)}

    try:
        return run_clip_stage(clip, PIXELMAP, stage_cfg, inputs, compute=compute, save=save,
                              load=lambda: clip.load_json("pixelmap_meta"), report=report, force=force,
                              clear_rejection=False)
    except BaseException:  # e.g. a full disk while the PNGs are written: the consumer's thread is joined
        if frame_consumer is not None and hasattr(frame_consumer, "abort"):
            frame_consumer.abort()
        raise


def _build(clip, manifest: dict, video, config: PixelmapConfig, quiet: bool, frame_consumer) -> _Built:
    """The one pass over the video: every frame projected into the tiled mosaic."""
    traj = clip.load_trajectory()
    cal = clip.load_calibration()
    n = int(manifest["frame_count"])
    hood = config.hood_rows if config.hood_rows is not None else hood_rows_for_clip(video, cal, n, traj.moving)
    poses = traj.poses
    refined = None
    if config.refine:  # bddmap/pixelmap/refine.py; trajectory.json is left as it is
        refined = refine_clip_poses(video, n, poses, cal.K, cal.camera_from_ego, hood)
        # drawn with exactly the poses pixelmap.json keeps (rounded as there), so what reads them back
        # (map_poses: the elements' shared pass, the review, the exports) has the map's own poses
        refined = replace(refined, poses=refined.rounded_poses())
        poses = refined.poses
    # frames the car stood still at add nothing but overwrite with the same view: keep them
    # (the newest frame wins, as the paper does) but never beyond the trajectory.
    bar = progress(total=(n + config.frame_step - 1) // config.frame_step, desc="pixelmap", quiet=quiet, unit="frame")
    W, H = int(manifest["width"]), int(manifest["height"])
    fp = ipm_footprint(cal.K, cal.camera_from_ego, W, H, hood, config)
    rows = [fp.v0, fp.v1 + 1]
    if frame_consumer is not None:
        frame_consumer.start(poses, cal.K, cal.camera_from_ego, hood, n)
        want = frame_consumer.rows(W, H) if hasattr(frame_consumer, "rows") else (0, H)
        if want is not None:
            rows = [min(rows[0], want[0]), max(rows[1], want[1])]
    # the pass runs its own threads (decoding, sampling, the consumer's detection): OpenCV's
    # pool on top of them only adds synchronisation (measured: ~10 % more CPU time)
    cv_threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        with VideoReader(video, frame_count=n) as v:  # only the rows below the horizon are converted
            mosaic = build_mosaic(v.iter_bands(tuple(rows), 0, n, config.frame_step), poses, cal.K,
                                  cal.camera_from_ego, hood, config, on_frame=lambda i: bar.update(1),
                                  image_size=(W, H), consume=frame_consumer)
    except BaseException:
        if frame_consumer is not None and hasattr(frame_consumer, "abort"):
            frame_consumer.abort()
        raise
    finally:
        cv2.setNumThreads(cv_threads)
    bar.close()
    if frame_consumer is not None and hasattr(frame_consumer, "finish"):
        frame_consumer.finish()  # e.g. the elements vectorize while the PNGs are written
    if mosaic.extent is None:
        raise InputError("no frame could be projected onto the ground", video)
    return _Built(mosaic, int(hood), traj, refined)


def _save(clip, manifest: dict, config: PixelmapConfig, b: _Built, record: dict, consumer=None) -> dict:
    """Write both PNGs, then ``pixelmap.json`` with their fingerprints in its record; a frame
    consumer with ``written(blocks, grid)`` is given the written blocks of the source raster
    (:class:`WrittenBlocks`: what the map shows, without reading the file back)."""
    blocks = WrittenBlocks(b.mosaic.grid().width) if consumer is not None and hasattr(consumer, "written") else None
    grid = write_mosaic(b.mosaic, clip.path("pixelmap"), clip.path("pixelmap_source"),
                        on_source=None if blocks is None else blocks.add)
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
        "geo_origin": origin_to_json(b.trajectory.origin),
        "frames_written": b.mosaic.frames_written,
        "source_none": SOURCE_NONE,
        "hood_rows": int(b.hood),
        "max_range": config.max_range,
        "tiles": {"size": b.mosaic.tile, "count": len(b.mosaic.tiles)},
    }
    if b.refined is not None:
        meta["refined_poses"] = b.refined.to_json()
    record["outputs"] = {k: file_fingerprint(clip.path(k)) for k in ("pixelmap", "pixelmap_source")}
    clip.save_json("pixelmap_meta", meta, record, schema="pixelmap")
    if blocks is not None:
        consumer.written(blocks.result(), grid)
    return {**meta, "produced_by": record}
