"""Rasterized BEV ground truth of a clip (HDMapNet conventions, ``bddmap.core.rasterize``).

Files (``data_spec/formats.md#masks``):

* ``scene_masks.npz``: ``masks`` = the scene's ``(4, H, W)`` masks with bits
  packed along the last axis (``np.packbits(axis=-1)``; unpack with
  ``np.unpackbits(a, axis=-1, count=W)``), ``visibility`` ``(H, W)`` uint16 =
  in how many frames each cell lay inside the BEV grid (only with a trajectory).
* ``frames.npz`` (only with a trajectory): ``masks`` ``(N, 4, rows, cols/8)``
  packed the same way, ``poses`` ``(N, 3)`` (x, y, yaw) world, ``frame_index``
  ``(N,)`` video frame numbers.
* ``masks.json``: what the arrays mean: channel names, the scene grid
  (``world_from_grid``, resolution, size), the BEV grid (``ego_from_bev``),
  the raster style and the inputs.

The scene grid is north-up with ``resolution`` (default 0.15 m, the BEV grid's,
so that HDMapNet's line thickness means the same in both); it covers the pixel
map's extent when the clip has one, else the elements plus a margin.
"""

from __future__ import annotations

import numpy as np

from ..core.annotation import Annotation
from ..core.geometry import BevGrid, PixelmapGrid, origin_to_json
from ..core.rasterize import CHANNELS, RasterStyle, bev_masks_batch, pack_masks, scene_grid, scene_masks, scene_visibility
from .output import Output

FORMAT = "bddmap.masks"
FORMAT_VERSION = 1
OUTPUTS = ("scene_masks.npz", "frames.npz", "masks.json")
CHUNK = 64  # frames rasterized per step


def scene_grid_for(ann: Annotation, pixelmap: PixelmapGrid | None, resolution: float) -> PixelmapGrid:
    if pixelmap is not None:
        g = pixelmap
        r = g.resolution
        extent = (g.x0 - r / 2, g.y0 - (g.height - 0.5) * r, g.x0 + (g.width - 0.5) * r, g.y0 + r / 2)
        return scene_grid(ann, resolution, margin=0.0, extent=extent)
    return scene_grid(ann, resolution, margin=5.0)


def build_masks(
    ann: Annotation,
    pixelmap: PixelmapGrid | None,
    poses: np.ndarray | None,
    style: RasterStyle = RasterStyle(),
    bev: BevGrid = BevGrid(),
    resolution: float = 0.15,
    frame_step: int = 1,
    progress=None,
) -> tuple[list[Output], PixelmapGrid, list[str]]:
    """The mask outputs, the scene grid used, and notes for the user."""
    notes = []
    grid = scene_grid_for(ann, pixelmap, resolution)
    scene = scene_masks(ann, grid, style)
    arrays = {"masks": pack_masks(scene), "shape": np.array(scene.shape, np.int64)}
    meta = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "clip_id": ann.clip_id,
        "annotation_source": ann.source,
        "geo_origin": origin_to_json(ann.geo_origin),
        "channels": list(CHANNELS),
        "packing": "np.packbits(masks.astype(bool), axis=-1); unpack with np.unpackbits(a, axis=-1, count=width)",
        "style": style.to_json(),
        "scene": {
            "file": "scene_masks.npz",
            "width": grid.width,
            "height": grid.height,
            "resolution": grid.resolution,
            "world_from_grid": grid.world_from_pixelmap().tolist(),
            "extent_from": "pixelmap" if pixelmap is not None else "elements + 5 m",
            "visibility": poses is not None,
        },
        "frames": None,
    }
    outputs = []
    if poses is not None and len(poses):
        idx = np.arange(0, len(poses), max(1, int(frame_step)))
        sel = poses[idx]
        arrays["visibility"] = scene_visibility(sel, bev, grid)
        chunks = range(0, len(sel), CHUNK)  # pack as we go: 1200 unpacked frames would be 192 MB
        packed = [
            pack_masks(bev_masks_batch(ann, sel[i : i + CHUNK], bev, style))
            for i in (chunks if progress is None else progress(chunks))
        ]
        shape = (len(sel), 4, bev.rows, bev.cols)
        outputs.append(
            Output(
                "frames.npz",
                "npz",
                {"masks": np.concatenate(packed), "shape": np.array(shape, np.int64), "poses": sel, "frame_index": idx},
            )
        )
        meta["frames"] = {
            "file": "frames.npz",
            "count": int(len(idx)),
            "frame_step": int(max(1, frame_step)),
            "rows": bev.rows,
            "cols": bev.cols,
            "resolution": bev.resolution,
            "x_min": bev.x_min,
            "ego_from_bev": bev.ego_from_bev().tolist(),
            "pose": "world_from_ego (x, y, yaw), yaw CCW from east (rad)",
        }
    else:
        notes.append("no trajectory.json: per-frame masks (frames.npz) and scene visibility skipped")
    outputs.insert(0, Output("scene_masks.npz", "npz", arrays))
    outputs.append(Output("masks.json", "json", meta))
    return outputs, grid, notes
