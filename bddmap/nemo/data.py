"""NeMO training data from a dataset folder (``bddmap build-dataset``'s layout).

A dataset folder holds ``clips/<id>/`` clip folders, ``index.json`` and
``splits.json`` (train / val scene lists and the T = 4 / D = 4 training-clip
index at 2.5 Hz).  This module turns it into tensors:

* :class:`NemoData` - the dataset folder: splits, scenes, sample frames,
  training clips, and the on-disk caches below.
* :class:`Scene` - one clip folder: poses (``trajectory.json``), camera
  (``calibration.json``), hood rows, the reviewed ``annotation.json`` (ground
  truth; ``elements.json`` pre-annotations are never used for training), and
  frames decoded on demand (:meth:`Scene.image`).
* :class:`FrameDataset` - single frames (the frontend's samples).
* :class:`ClipDataset` - T-frame clips (the fusion's samples) with the plane
  ground truth (``scene_masks`` cropped on ``PlaneSpec.grid(b)``).

The fusion trained on an external frontend's prediction files needs no clip
folder: ``bddmap.nemo.bev_sources.PredictionsData`` is a :class:`NemoData`
whose scenes, frames, poses and ground truth come from the predictions folder
(it overrides the per-scene hooks :meth:`NemoData.samples`, :meth:`NemoData.poses`,
:meth:`NemoData.ground_truth_file`, ... that :class:`ClipDataset` reads).

Convention:
    Frames of ``data_spec/frames.md``: pose = ``world_from_ego`` (x, y, yaw);
    bev = :class:`~bddmap.core.geometry.BevGrid` (row 0 farthest ahead, column 0
    farthest left).  Classes: 0 background, 1 divider, 2 ped_crossing,
    3 boundary.  Images are BGR uint8 (OpenCV).

Per frame, in the bev grid (``R x C`` cells):

* ``image`` (3, R, C) uint8: the IPM of the frame (:func:`ipm_image`), the
  homography ``bev <- image`` of the clip's calibration, warped at
  ``supersample`` x the bev resolution then area-averaged (so thin lines at a
  coarse grid keep their contrast); zero outside the visibility mask.
* ``mask`` (R, C) bool: the visibility mask (:func:`visibility_mask`), cells
  whose centre projects into the image, in front of the camera, at least
  ``horizon_margin_deg`` below the horizon and above the hood band (the IPM
  footprint of ``bddmap.pixelmap.stage``); constant per clip.
* ``target`` (R, C) int64: the annotation rasterized in the ego bev grid
  (``rasterize.bev_masks``, one-hot, :func:`raster_style` of the resolution)
  as class ids.

Caches (built once, with a progress bar; atomic ``.npy`` files read as
memory maps, so no video and no scene is ever held in memory whole)::

    DATASET/cache/<clip>/ipm_<key>.npy   (N, 3, R, C) uint8  IPM of the N sample frames
    DATASET/cache/<clip>/gt_<key>.npy    (N, R, C) uint8     bev ground truth (class ids)
    DATASET/cache/<clip>/*_<key>.json    what the key covers (for people; never trusted)

``<key>`` hashes everything the array depends on (grid, IPM settings,
calibration, hood, video fingerprint, frame list; for the ground truth the
annotation file and the poses), so a changed input builds a new file.
Delete ``DATASET/cache`` to reclaim the space.

Grids: ``cpu`` = ``BevGrid(100, 100, 0.3)`` (30 m x 30 m, the default for CPU
training, about 4 times cheaper for the fusion than the paper's grid),
``paper`` = ``BevGrid()`` (200 x 200 at 0.15 m).  Training planes cover the
same 38.4 m at every resolution: :func:`plane_cells` (256 at 0.15 m, 128 at
0.3 m).  Line thickness scales with the resolution to keep HDMapNet's metric
width (:func:`raster_style`: 5 cells at 0.15 m, 2 at 0.3 m).
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass, field
from functools import cached_property
from pathlib import Path

import cv2
import numpy as np
import torch

from ..core.annotation import Annotation, load_annotation
from ..core.clipdir import ClipDir, file_fingerprint
from ..core.datasetdir import DatasetDir, as_dataset, sample_frames, training_clips
from ..core.errors import InputError
from ..core.geometry import BevGrid, GeoOrigin, project_ego_points
from ..core.products import Calibration
from ..core.progress import progress
from ..core.rasterize import RasterStyle, bev_masks_batch, scene_masks, to_index
from ..core.video import VideoReader
from ..pixelmap.stage import map_poses
from .bigmap import PlaneSpec
from .cache import cache_key, cached_npy

__all__ = [
    "GRIDS",
    "ClipDataset",
    "FrameDataset",
    "IpmSpec",
    "NemoData",
    "Scene",
    "collate_clips",
    "ipm_image",
    "plane_cells",
    "plane_target",
    "raster_style",
    "visibility_mask",
]

#: bev grids by preset: ``cpu`` (coarse, the default) and ``paper`` (fcam 200 x 200 at 0.15 m).
GRIDS = {"cpu": BevGrid(rows=100, cols=100, resolution=0.3), "paper": BevGrid()}

#: Side of the paper's fcam training plane in metres (256 cells at 0.15 m).
PLANE_METRES = 256 * 0.15


def plane_cells(grid: BevGrid) -> int:
    """Training-plane side in cells: 38.4 m at the grid's resolution (256 at 0.15 m, 128 at 0.3 m)."""
    return int(round(PLANE_METRES / grid.resolution))


def raster_style(resolution: float) -> RasterStyle:
    """HDMapNet's style with the line thickness scaled to the grid: ``floor(0.75 m / resolution)``
    cells (5 at 0.15 m as HDMapNet, 2 at 0.3 m), at least 1."""
    return RasterStyle(thickness=max(1, int(math.floor(0.75 / float(resolution) + 1e-9))))


def _grid_json(g: BevGrid) -> dict:
    return {"rows": g.rows, "cols": g.cols, "resolution": g.resolution, "x_min": g.x_min}


# --------------------------------------------------------------------------- IPM
@dataclass(frozen=True)
class IpmSpec:
    """How a frame becomes the frontend's bev image."""

    grid: BevGrid = GRIDS["cpu"]
    supersample: int = 3  # warp at resolution / supersample, then area-average (anti-aliasing)
    horizon_margin_deg: float = 3.0  # visibility: rows at least this angle below the horizon
    min_depth: float = 0.5  # visibility: cell centres at least this far in front of the camera (m)

    def to_json(self) -> dict:
        d = asdict(self)
        d["grid"] = _grid_json(self.grid)
        return d


def visibility_mask(cal: Calibration, hood_rows: int, grid: BevGrid, horizon_margin_deg: float = 3.0,
                    min_depth: float = 0.5) -> np.ndarray:
    """(R, C) bool: bev cells the camera sees on the ground (module docstring)."""
    K, T = cal.K, cal.camera_from_ego
    W, H = int(cal.width), int(cal.height_px)
    pts = grid.cell_centres_ego().reshape(-1, 2)
    uv, depth = project_ego_points(K, T, np.c_[pts, np.zeros(len(pts))])
    # horizon as in bddmap.pixelmap.stage.ipm_footprint: the lowest image row of ground points at infinity
    far = np.array([[1e7, y, 0.0] for y in (-1e6, 0.0, 1e6)]) @ np.asarray(T)[:3, :3].T
    p = far @ np.asarray(K).T
    v_horizon = float(np.max(p[:, 1] / p[:, 2]))
    v0 = v_horizon + K[1, 1] * math.tan(math.radians(horizon_margin_deg))
    v1 = H - 1 - int(hood_rows) + 0.5
    with np.errstate(invalid="ignore"):
        ok = (depth > min_depth) & np.isfinite(uv).all(1)
        ok &= (uv[:, 0] >= -0.5) & (uv[:, 0] < W - 0.5) & (uv[:, 1] >= max(v0, -0.5)) & (uv[:, 1] < v1)
    return ok.reshape(grid.rows, grid.cols)


def bev_from_image(cal: Calibration, grid: BevGrid) -> np.ndarray:
    """3x3 homography image (u, v, 1) -> bev cell (u, v, 1) of the ground plane."""
    return np.linalg.inv(grid.ego_from_bev()) @ np.linalg.inv(cal.image_from_ego_ground)


def ipm_image(frame: np.ndarray, cal: Calibration, spec: IpmSpec, mask: np.ndarray | None = None) -> np.ndarray:
    """(3, R, C) uint8: ``frame`` (H, W, 3) BGR warped onto the bev grid (zero outside ``mask``)."""
    g, s = spec.grid, max(1, int(spec.supersample))
    fine = BevGrid(g.rows * s, g.cols * s, g.resolution / s, g.x_min)
    M = bev_from_image(cal, fine)
    out = cv2.warpPerspective(frame, M, (fine.cols, fine.rows), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    if s > 1:
        out = cv2.resize(out, (g.cols, g.rows), interpolation=cv2.INTER_AREA)
    if mask is not None:
        out[~mask] = 0
    return np.ascontiguousarray(out.transpose(2, 0, 1))


# --------------------------------------------------------------------------- one scene
@dataclass
class Scene:
    """One clip folder of the dataset, read lazily (module docstring)."""

    clip_id: str
    clip: ClipDir
    manifest: dict
    video: Path
    poses: np.ndarray  # (N, 3) world_from_ego per video frame
    geo_origin: GeoOrigin
    calibration: Calibration
    hood_rows: int
    annotation_path: Path | None
    _reader: object = field(default=None, repr=False)
    pose_source: str = "trajectory"  # or "pixelmap_refined": the poses --refine drew the map with

    @property
    def frame_count(self) -> int:
        return min(int(self.manifest["frame_count"]), len(self.poses))

    @property
    def fps(self) -> float:
        return float(self.manifest["fps"])

    @cached_property
    def annotation(self) -> Annotation | None:
        return None if self.annotation_path is None else load_annotation(self.annotation_path)

    def samples(self, sample_hz: float = 2.5) -> list[int]:
        """Sample frames at ``sample_hz`` whose pose is finite."""
        fr = sample_frames(self.frame_count, self.fps, sample_hz)
        ok = np.isfinite(self.poses).all(1)
        return [i for i in fr if ok[i]]

    def image(self, i: int) -> np.ndarray:
        """Frame ``i`` (H, W, 3) BGR uint8, decoded now (the reader stays open: call ``close``)."""
        if self._reader is None:
            self._reader = VideoReader(self.video, frame_count=int(self.manifest["frame_count"]))
        return self._reader.read(int(i))

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def visibility(self, spec: IpmSpec) -> np.ndarray:
        return visibility_mask(self.calibration, self.hood_rows, spec.grid, spec.horizon_margin_deg, spec.min_depth)


def _hood_rows(clip: ClipDir, cal: Calibration) -> int:
    """Hood rows the pixel map used (``pixelmap.json``), else the calibration's ``hood_v``, else 0."""
    if clip.exists("pixelmap_meta"):
        try:
            h = clip.load_json("pixelmap_meta").get("hood_rows")
            if h is not None:
                return int(h)
        except InputError:
            pass
    if cal.hood_v is not None:
        return int(min(cal.height_px - 2, cal.height_px - cal.hood_v + math.ceil(0.01 * cal.height_px)))
    return 0


def load_scene(root: Path | ClipDir, clip_id: str) -> Scene:
    """The clip folder ``root`` as a :class:`Scene` (``InputError`` when a stage file is missing)."""
    clip = root if isinstance(root, ClipDir) else ClipDir(root)
    if not clip.root.is_dir():
        raise InputError("clip folder not found", clip.root)
    manifest = clip.load_manifest()
    video, _ = clip.source_paths(manifest)
    for name in ("trajectory", "calibration"):
        if not clip.exists(name):
            raise InputError(f"no {name}.json: the clip folder is incomplete", clip.root)
    traj = clip.load_trajectory()
    cal = clip.load_calibration()
    ann = clip.path("annotation") if clip.exists("annotation") else None
    poses, source = map_poses(clip, traj.poses)  # the annotation lies on the pixel map: its poses (--refine: refined)
    return Scene(clip_id, clip, manifest, video, poses, traj.origin, cal, _hood_rows(clip, cal), ann, pose_source=source)


# --------------------------------------------------------------------------- the dataset folder
class NemoData:
    """A dataset folder for NeMO training (module docstring).

    ``splits.json`` gives the train / val scenes (one clip = one scene) and the
    training clips of the train scenes; val clips are cut by the same rule
    (``bddmap.core.datasetdir.training_clips`` with the recorded T, D, sample_hz).
    Only scenes with a reviewed ``annotation.json`` take part in training.
    """

    def __init__(self, root: str | os.PathLike | DatasetDir):
        self.dataset = as_dataset(root)
        self.root = self.dataset.root
        self.splits = self.dataset.load_splits()
        tc = self.splits.training_clips
        self.T = int(tc.get("T", 4))
        self.D = int(tc.get("D", 4))
        self.sample_hz = float(tc.get("sample_hz", 2.5))
        self._listed = [c for c in tc.get("clips", []) if isinstance(c, dict)]
        self._scenes: dict[str, Scene] = {}

    # ------------------------------------------------------------------ scenes
    def scene(self, clip_id: str) -> Scene:
        if clip_id not in self._scenes:
            self._scenes[clip_id] = load_scene(self.dataset.clip(clip_id), clip_id)
        return self._scenes[clip_id]

    def scene_ids(self, split: str, annotated: bool = True) -> list[str]:
        """Scenes of ``split`` ("train", "val" or "all"), by default only those with ``annotation.json``."""
        ids = self.splits.ids(split)
        if annotated:
            ids = [c for c in ids if self.dataset.has_annotation(c)]
        return ids

    def samples(self, clip_id: str) -> list[int]:
        """Sample frames of a scene: the ``sample_hz`` grid plus every listed training-clip frame."""
        s = self.scene(clip_id)
        fr = set(s.samples(self.sample_hz))
        ok = np.isfinite(s.poses).all(1)
        for c in self._listed:
            if c.get("clip_id") == clip_id:
                fr.update(int(i) for i in c["frames"] if 0 <= int(i) < s.frame_count and ok[int(i)])
        return sorted(fr)

    def clips(self, split: str, quiet: bool = True) -> list[dict]:
        """T-frame training clips ``{"clip_id", "frames"}`` of the annotated scenes of ``split``
        (``quiet``: for subclasses that report how they cut them)."""
        out = []
        for cid in self.scene_ids(split):
            listed = [c for c in self._listed if c.get("clip_id") == cid] if split == "train" else []
            if not listed:
                s = self.scene(cid)
                listed = training_clips({cid: s.frame_count}, {cid: s.fps}, self.T, self.D, self.sample_hz)
            samples = set(self.samples(cid))
            out += [{"clip_id": cid, "frames": [int(i) for i in c["frames"]]} for c in listed
                    if len(c["frames"]) == self.T and all(int(i) in samples for i in c["frames"])]
        return out

    def cache_dir(self, clip_id: str) -> Path:
        return self.dataset.cache_dir(clip_id)

    # ------------------------------------------------------------------ per-scene hooks (ClipDataset, gt)
    def poses(self, clip_id: str, frames) -> np.ndarray:
        """(T, 3) float64 ``world_from_ego`` of the scene's video ``frames``."""
        return self.scene(clip_id).poses[[int(f) for f in frames]].astype(np.float64)

    def ground_truth_file(self, clip_id: str) -> Path:
        """The scene's reviewed ``annotation.json``; ``InputError`` when it has none."""
        s = self.scene(clip_id)
        if s.annotation_path is None:
            raise InputError("no annotation.json (reviewed ground truth) in the clip folder", s.clip.root)
        return s.annotation_path

    def annotation(self, clip_id: str) -> Annotation:
        """The scene's ground truth (:meth:`ground_truth_file`, read once)."""
        self.ground_truth_file(clip_id)
        return self.scene(clip_id).annotation

    def poses_fingerprint(self, clip_id: str) -> dict:
        """What the poses of :meth:`poses` come from (the ground-truth cache key)."""
        s = self.scene(clip_id)
        fp = file_fingerprint(s.clip.path("trajectory"))
        if s.pose_source == "pixelmap_refined":  # (--refine) the poses pixelmap.json carries too
            return {"trajectory": fp, "pixelmap": file_fingerprint(s.clip.path("pixelmap_meta"))}
        return fp

    def visibility(self, clip_id: str, spec: IpmSpec) -> np.ndarray:
        return self.scene(clip_id).visibility(spec)

    # ------------------------------------------------------------------ caches
    def ipm(self, clip_id: str, spec: IpmSpec, quiet: bool = True) -> tuple[np.ndarray, dict[int, int]]:
        """(N, 3, R, C) uint8 IPM of the scene's sample frames (memory map) and {frame: row}."""
        s = self.scene(clip_id)
        frames = self.samples(clip_id)
        cal = s.calibration
        info = {"kind": "ipm", "clip_id": clip_id, "spec": spec.to_json(), "frames": frames, "hood_rows": s.hood_rows,
                "K": cal.K.round(9).tolist(), "camera_from_ego": cal.camera_from_ego.round(9).tolist(),
                "video": s.manifest.get("video_fingerprint") or file_fingerprint(s.video)}
        path = self.cache_dir(clip_id) / f"ipm_{cache_key(info)}.npy"
        mask = s.visibility(spec)
        g = spec.grid

        def fill(a):
            bar = progress(total=len(frames), desc=f"ipm {clip_id}", quiet=quiet, unit="frame")
            with VideoReader(s.video, frame_count=int(s.manifest["frame_count"])) as v:
                for k, i in enumerate(frames):  # increasing: short forward jumps decode, no seeks
                    a[k] = ipm_image(v.read(i), cal, spec, mask)
                    bar.update(1)
            bar.close()

        arr = cached_npy(path, (len(frames), 3, g.rows, g.cols), np.uint8, fill, info)
        return arr, {f: k for k, f in enumerate(frames)}

    def gt(self, clip_id: str, grid: BevGrid, quiet: bool = True) -> tuple[np.ndarray, dict[int, int]]:
        """(N, R, C) uint8 class ids of the annotation in each sample frame's ego bev grid, {frame: row}."""
        ann_path = self.ground_truth_file(clip_id)
        frames = self.samples(clip_id)
        style = raster_style(grid.resolution)
        info = {"kind": "gt", "clip_id": clip_id, "grid": _grid_json(grid), "style": style.to_json(), "frames": frames,
                "annotation": file_fingerprint(ann_path), "poses": self.poses_fingerprint(clip_id)}
        path = self.cache_dir(clip_id) / f"gt_{cache_key(info)}.npy"

        def fill(a):
            ann = self.annotation(clip_id)
            bar = progress(total=len(frames), desc=f"gt {clip_id}", quiet=quiet, unit="frame")
            for k0 in range(0, len(frames), 32):
                fr = frames[k0 : k0 + 32]
                a[k0 : k0 + len(fr)] = to_index(bev_masks_batch(ann, self.poses(clip_id, fr), grid, style))
                bar.update(len(fr))
            bar.close()

        arr = cached_npy(path, (len(frames), grid.rows, grid.cols), np.uint8, fill, info)
        return arr, {f: k for k, f in enumerate(frames)}

    def prepare(self, spec: IpmSpec, split: str = "all", quiet: bool = True) -> None:
        """Build the IPM and ground-truth caches of every annotated scene of ``split``."""
        for cid in self.scene_ids(split):
            self.ipm(cid, spec, quiet)
            self.gt(cid, spec.grid, quiet)

    def close(self) -> None:
        for s in self._scenes.values():
            s.close()


# --------------------------------------------------------------------------- torch datasets
def plane_target(ann: Annotation, plane: PlaneSpec, b: int = 0) -> np.ndarray:
    """(Hp, Wp) int64 class ids of the scene ground truth on plane ``b`` (``scene_masks`` on ``plane.grid(b)``)."""
    return to_index(scene_masks(ann, plane.grid(b), raster_style(plane.resolution))).astype(np.int64)


class FrameDataset(torch.utils.data.Dataset):
    """Single frames of the annotated scenes of a split (the frontend's samples).

    Item: ``image`` (3, R, C) uint8, ``mask`` (R, C) bool, ``target`` (R, C) int64,
    ``pose`` (3,) float64, ``clip_id`` str, ``frame`` int.  The caches are built on
    construction (``quiet`` silences their progress bars).
    """

    def __init__(self, data: NemoData, split: str, spec: IpmSpec = IpmSpec(), quiet: bool = True,
                 clip_ids: list[str] | None = None):
        self.data, self.spec = data, spec
        self.clip_ids = list(clip_ids) if clip_ids is not None else data.scene_ids(split)
        self.items: list[tuple[str, int, int]] = []
        self._arrays = {}
        for cid in self.clip_ids:
            ipm, rows = data.ipm(cid, spec, quiet)
            gt, _ = data.gt(cid, spec.grid, quiet)
            self._arrays[cid] = (ipm, gt, torch.from_numpy(data.scene(cid).visibility(spec)))
            self.items += [(cid, f, k) for f, k in rows.items()]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, i: int) -> dict:
        cid, f, k = self.items[i]
        ipm, gt, mask = self._arrays[cid]
        return {"image": torch.from_numpy(np.array(ipm[k])), "mask": mask.clone(),
                "target": torch.from_numpy(gt[k].astype(np.int64)),
                "pose": torch.from_numpy(self.data.scene(cid).poses[f].astype(np.float64)), "clip_id": cid, "frame": f}


class ClipDataset(torch.utils.data.Dataset):
    """T-frame training clips of a split (the fusion's samples), planes of ``plane`` x ``plane`` cells.

    Item: ``poses`` (T, 3) float64, ``mask`` (T, R, C) bool, ``target`` (T, R, C)
    int64 (ego ground truth), ``plane_origin`` (2,) int64 and ``plane_target``
    (P, P) int64 (the scene ground truth on the clip's plane, centred like
    ``FuserBase.plane_for``), ``clip_id``, ``frames`` (T,) int64; plus either
    ``bev`` (T, 4, R, C) float32 from ``bev_source`` (a callable
    ``(clip_id, frames) -> (probs (T, 4, R, C), mask (T, R, C))``, e.g. the
    fusion's frontend cache; its mask replaces the visibility mask) or
    ``image`` (T, 3, R, C) uint8 (the IPM) without one.
    """

    def __init__(self, data: NemoData, split: str, spec: IpmSpec = IpmSpec(), plane: int | None = None,
                 map_resolution: float | None = None, bev_source=None, quiet: bool = True, clips: list[dict] | None = None):
        self.data, self.spec, self.bev_source = data, spec, bev_source
        self.plane = int(plane or plane_cells(spec.grid))
        self.resolution = float(map_resolution or spec.grid.resolution)
        self.clips = list(clips) if clips is not None else data.clips(split, quiet)
        self._arrays = {}
        for cid in sorted({c["clip_id"] for c in self.clips}):
            ipm, rows = (None, None) if bev_source is not None else data.ipm(cid, spec, quiet)
            gt, rows_gt = data.gt(cid, spec.grid, quiet)
            vis = None if bev_source is not None else torch.from_numpy(data.visibility(cid, spec))  # no camera needed
            self._arrays[cid] = (ipm, rows_gt, gt, vis)

    def __len__(self) -> int:
        return len(self.clips)

    def plane_spec(self, poses: np.ndarray) -> PlaneSpec:
        return PlaneSpec.around(torch.as_tensor(poses, dtype=torch.float64)[None], self.spec.grid,
                                self.plane, self.plane, self.resolution)

    def __getitem__(self, i: int) -> dict:
        c = self.clips[i]
        cid, frames = c["clip_id"], [int(f) for f in c["frames"]]
        ipm, rows, gt, vis = self._arrays[cid]
        ks = [rows[f] for f in frames]
        poses = self.data.poses(cid, frames)
        plane = self.plane_spec(poses)
        item = {"poses": torch.from_numpy(poses), "target": torch.from_numpy(gt[ks].astype(np.int64)),
                "plane_origin": plane.origin[0].clone(),
                "plane_target": torch.from_numpy(plane_target(self.data.annotation(cid), plane)),
                "clip_id": cid, "frames": torch.tensor(frames, dtype=torch.int64)}
        if self.bev_source is not None:
            probs, mask = self.bev_source(cid, frames)
            item["bev"] = torch.from_numpy(np.asarray(probs, dtype=np.float32))
            item["mask"] = torch.from_numpy(np.asarray(mask, dtype=bool))
        else:
            item["image"] = torch.from_numpy(np.array(ipm[ks]))
            item["mask"] = vis[None].expand(len(frames), -1, -1).clone()
        return item


def collate_clips(items: list[dict], plane: int, resolution: float) -> tuple[dict, PlaneSpec]:
    """Default collation plus the batch's :class:`PlaneSpec`."""
    batch = torch.utils.data.default_collate(items)
    return batch, PlaneSpec(batch["plane_origin"], plane, plane, resolution)
