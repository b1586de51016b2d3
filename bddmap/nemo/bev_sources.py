"""Where the fusion's training clips get their per-frame bev probabilities: a frozen frontend or files.

A *bev source* is a callable ``(clip_id, frames) -> (probs (T, 4, R, C) float32,
mask (T, R, C) bool)`` (``ClipDataset(bev_source=...)``):

* :func:`frontend_bev_source` - a frozen frontend's outputs, computed once per
  scene and cached (``DATASET/cache/<clip>/bev_<key>.npy``, float16);
* :func:`predictions_bev_source` - an external frontend's BEV prediction files
  (``data_spec/bev_predictions.md``), converted once into memory-mapped caches.

:func:`fusion_bev_source` picks one from what ``bddmap train --stage fusion --frontend`` was given.

:class:`PredictionsData` is the training data of the second: a dataset folder whose
scenes come from the predictions folder alone (no clip folder needed; the rules
are ``data_spec/bev_predictions.md``'s "Training and benchmarking from prediction files").
"""

from __future__ import annotations

import os
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..core.annotation import Annotation, load_annotation
from ..core.clipdir import file_fingerprint
from ..core.datasetdir import DatasetDir, row_clips
from ..core.errors import InputError
from ..core.geometry import BevGrid
from ..core.progress import progress
from ..pixelmap.stage import map_poses
from .cache import cache_key, cached_npy
from .data import NemoData
from .frontend import IpmFrontend, frontend_digest, load_frontend
from .predictions import ground_truth_path, prediction_path, read_predictions

__all__ = ["POSE_TOLERANCE", "PredictionsData", "check_poses", "frontend_bev_source", "fusion_bev_source",
           "predictions_bev_source", "predictions_dir"]

#: the most the poses of a predictions file may differ from the clip folder's trajectory.json at a shared
#: frame: (metres, degrees)
POSE_TOLERANCE = (0.5, 2.0)


def check_poses(poses: np.ndarray, frame_index: np.ndarray, trajectory: np.ndarray, pred_path: Path,
                traj_path: Path, tolerance: tuple[float, float] = POSE_TOLERANCE) -> None:
    """``InputError`` naming both files when ``poses`` (N, 3) of the predictions' ``frame_index`` are further
    than ``tolerance`` (m, degrees) from ``trajectory`` (one pose per video frame) at any frame both have."""
    fi = np.asarray(frame_index, np.int64)
    inside = fi < len(trajectory)
    traj = np.full((len(fi), 3), np.nan)
    traj[inside] = trajectory[fi[inside]]
    shared = np.isfinite(traj).all(1)
    if not shared.any():
        return
    dist = np.hypot(*(poses[shared, :2] - traj[shared, :2]).T)
    dyaw = np.degrees(np.abs(np.angle(np.exp(1j * (poses[shared, 2] - traj[shared, 2])))))
    bad = np.flatnonzero((dist > tolerance[0]) | (dyaw > tolerance[1]))
    if bad.size:
        k = bad[0]
        f = int(fi[shared][k])
        raise InputError(f"poses disagree with {traj_path} at frame {f} ({bad.size} of {int(shared.sum())} shared "
                         f"frames): {dist[k]:.2f} m and {dyaw[k]:.1f} deg apart, tolerance {tolerance[0]:g} m / "
                         f"{tolerance[1]:g} deg (the predictions and the clip folder are not in the same world frame, "
                         "or frame_index does not count the video's frames)", pred_path)


@dataclass
class _PredScene:
    """What training needs of one predictions file (its ``probs`` stay on disk)."""

    path: Path
    frame_index: list[int]
    rows: dict[int, int]
    poses: np.ndarray  # (N, 3) world_from_ego per row
    bev_grid: BevGrid
    fingerprint: dict


class PredictionsData(NemoData):
    """A dataset folder (``splits.json``) whose scenes are the files of a predictions folder
    (``PRED_DIR/<clip_id>.npz``, ``data_spec/bev_predictions.md``), for the fusion:

    * ground truth: ``ground_truth_path`` (``PRED_DIR/<id>.annotation.json``, else the clip
      folder's ``annotation.json``); a scene has none: it takes no part (as an unannotated clip);
    * frames and poses: the file's rows (``frame_index``, ``poses``); when the dataset also has the
      scene's clip folder with a ``trajectory.json``, the poses must agree with it
      (:func:`check_poses`, :data:`POSE_TOLERANCE`);
    * training clips: the split's ``training_clips`` of the scene when every frame of them is in the
      file, else T consecutive rows of the file, step D rows (``row_clips``, said on stderr);
      val clips are always cut from the rows.
    """

    def __init__(self, root: str | os.PathLike | DatasetDir, pred_dir: str | os.PathLike):
        super().__init__(root)
        self.pred_dir = Path(pred_dir)
        if not self.pred_dir.is_dir():
            raise InputError("predictions folder not found", self.pred_dir)
        self._pred: dict[str, _PredScene] = {}
        self._ann: dict[str, Annotation] = {}

    def has_ground_truth(self, clip_id: str) -> bool:
        try:
            ground_truth_path(self.pred_dir, clip_id, self.dataset)
        except InputError:
            return False
        return True

    def scene_ids(self, split: str, annotated: bool = True) -> list[str]:
        """Scenes of ``split``; by default only those with ground truth (``ground_truth_path``)."""
        ids = self.splits.ids(split)
        return [c for c in ids if self.has_ground_truth(c)] if annotated else ids

    def pred_scene(self, clip_id: str) -> _PredScene:
        """The scene's predictions file, read and checked once (poses against the clip folder's: its
        trajectory's, or the refined ones its pixel map was drawn with, ``pixelmap.stage.map_poses``)."""
        if clip_id not in self._pred:
            path = prediction_path(self.pred_dir, clip_id)
            p = read_predictions(path)
            clip = self.dataset.clip(clip_id)
            if clip.exists("trajectory"):  # against the poses the clip's map (and so its annotation) was drawn with
                poses, source = map_poses(clip)
                check_poses(p.poses, p.frame_index, poses, path,
                            clip.path("pixelmap_meta" if source == "pixelmap_refined" else "trajectory"))
            fi = [int(f) for f in p.frame_index]
            self._pred[clip_id] = _PredScene(path, fi, {f: k for k, f in enumerate(fi)}, np.array(p.poses),
                                             p.bev_grid, file_fingerprint(path))
        return self._pred[clip_id]

    def samples(self, clip_id: str) -> list[int]:
        return list(self.pred_scene(clip_id).frame_index)

    def poses(self, clip_id: str, frames) -> np.ndarray:
        s = self.pred_scene(clip_id)
        missing = [int(f) for f in frames if int(f) not in s.rows]
        if missing:
            raise InputError(f"frame {missing[0]} of a training clip is not in the predictions file", s.path)
        return s.poses[[s.rows[int(f)] for f in frames]].astype(np.float64)

    def ground_truth_file(self, clip_id: str) -> Path:
        return ground_truth_path(self.pred_dir, clip_id, self.dataset)

    def annotation(self, clip_id: str) -> Annotation:
        if clip_id not in self._ann:
            self._ann[clip_id] = load_annotation(self.ground_truth_file(clip_id))
        return self._ann[clip_id]

    def poses_fingerprint(self, clip_id: str) -> dict:
        return self.pred_scene(clip_id).fingerprint

    def visibility(self, clip_id: str, spec) -> np.ndarray:
        raise InputError("a predictions folder has no camera: its files' masks are the visibility",
                         prediction_path(self.pred_dir, clip_id))

    def clips(self, split: str, quiet: bool = True) -> list[dict]:
        """T-frame clips of the scenes of ``split`` with ground truth (class docstring)."""
        out, cut = [], []
        for cid in self.scene_ids(split):
            s = self.pred_scene(cid)
            listed = [c for c in self._listed if c.get("clip_id") == cid] if split == "train" else []
            if listed and all(len(c["frames"]) == self.T and all(int(f) in s.rows for f in c["frames"]) for c in listed):
                out += [{"clip_id": cid, "frames": [int(f) for f in c["frames"]]} for c in listed]
                continue
            if listed:
                cut.append(s.path)
            out += row_clips(cid, s.frame_index, self.T, self.D)
        if cut:  # said even with --quiet: the clips are not the ones splits.json lists
            print(f"bddmap: note: {len(cut)} {split} scene(s) lack frames of their splits.json training clips in their "
                  f"predictions file (first: {cut[0]}; a frontend run at another rate?): their clips are T = {self.T} "
                  f"consecutive rows of the file, step D = {self.D} rows", file=sys.stderr)
        return out


def predictions_dir(frontend) -> Path | None:
    """``frontend`` when it is a folder (of BEV prediction files), else None."""
    if frontend is None or isinstance(frontend, IpmFrontend):
        return None
    return Path(frontend) if Path(frontend).is_dir() else None


def frontend_bev_source(data: NemoData, net: IpmFrontend, clip_ids: list[str], quiet: bool = True):
    """Cache the frozen frontend's probabilities of every sample frame of ``clip_ids`` on disk
    (``DATASET/cache/<clip>/bev_<digest>.npy`` float16) and return ``(clip_id, frames) ->
    (probs (T, 4, R, C) float32, mask (T, R, C) bool)``."""
    spec = net.cfg.ipm
    digest = frontend_digest(net)
    arrays = {}
    net.eval()
    for cid in clip_ids:
        ipm, rows = data.ipm(cid, spec, quiet)
        vis = data.scene(cid).visibility(spec)
        mask_t = torch.from_numpy(vis)
        info = {"kind": "bev", "clip_id": cid, "frontend": digest, "ipm": Path(getattr(ipm, "filename", "") or "").name,
                "frames": sorted(rows)}
        path = data.cache_dir(cid) / f"bev_{cache_key(info)}.npy"

        def fill(a, ipm=ipm, mask_t=mask_t, cid=cid):
            bar = progress(total=len(ipm), desc=f"frontend {cid}", quiet=quiet, unit="frame")
            for k0 in range(0, len(ipm), 16):
                img = torch.from_numpy(np.array(ipm[k0 : k0 + 16]))
                a[k0 : k0 + len(img)] = net.predict(img, mask_t[None].expand(len(img), -1, -1)).numpy().astype(np.float16)
                bar.update(len(img))
            bar.close()

        g = spec.grid
        probs = cached_npy(path, (len(ipm), 4, g.rows, g.cols), np.float16, fill, info)
        arrays[cid] = (probs, rows, net.cfg.valid(vis))  # the cells the frontend predicts

    def source(cid, frames):
        probs, rows, valid = arrays[cid]
        ks = [rows[f] for f in frames]
        return np.asarray(probs[ks], dtype=np.float32), np.repeat(valid[None], len(ks), 0)

    return source


def predictions_bev_source(data: NemoData, pred_dir: Path, clip_ids: list[str]):
    """An external frontend's prediction files (``PRED_DIR/<clip_id>.npz``) as a bev source;
    returns ``(source, grid)``.  Each file is converted once into memory-mapped cache files
    (``DATASET/cache/<clip>/bevext_<key>.npy``).  ``data`` is read as a :class:`PredictionsData`
    of ``pred_dir`` (the files' frames and poses)."""
    if not (isinstance(data, PredictionsData) and data.pred_dir == Path(pred_dir)):
        data = PredictionsData(data.dataset, pred_dir)
    arrays, grid = {}, None
    for cid in clip_ids:
        s = data.pred_scene(cid)
        if grid is None:
            grid = s.bev_grid
        elif s.bev_grid != grid:
            raise InputError(f"bev grid {s.bev_grid} differs from the other scenes' {grid}", s.path)
        info = {"kind": "bev_external", "clip_id": cid, "file": s.fingerprint}
        key = cache_key(info)
        d = data.cache_dir(cid)
        n, g = len(s.frame_index), s.bev_grid
        held = {}  # the file is read again only when a cache is missing

        def arr(name, path=s.path, held=held):
            if "p" not in held:
                held["p"] = read_predictions(path)
            return getattr(held["p"], name)

        probs = cached_npy(d / f"bevext_{key}.npy", (n, 4, g.rows, g.cols), np.float16,
                           lambda a, arr=arr: a.__setitem__(..., arr("probs")), info)
        mask = cached_npy(d / f"bevext_{key}_mask.npy", (n, g.rows, g.cols), np.bool_,
                          lambda a, arr=arr: a.__setitem__(..., arr("mask")))
        held.clear()
        arrays[cid] = (probs, mask, s.rows, s.path)

    def source(cid, frames):
        probs, mask, rows, path = arrays[cid]
        missing = [f for f in frames if f not in rows]
        if missing:
            raise InputError(f"frame {missing[0]} of a training clip is not in the predictions file", path)
        ks = [rows[f] for f in frames]
        return np.asarray(probs[ks], dtype=np.float32), np.array(mask[ks])

    return source, grid


def fusion_bev_source(data: NemoData, frontend, clip_ids: list[str], quiet: bool = True):
    """The bev source of ``frontend`` (an :class:`IpmFrontend`, a frontend checkpoint, or a folder of BEV
    prediction files) over ``clip_ids``: ``(source, bev grid, what the frontend was: for the checkpoint's meta)``.
    A checkpoint's frontend is frozen (eval mode, no gradients)."""
    if isinstance(frontend, IpmFrontend) or (frontend is not None and Path(frontend).is_file()):
        net, _ = (frontend, {}) if isinstance(frontend, IpmFrontend) else load_frontend(frontend)
        net.eval()
        for p in net.parameters():
            p.requires_grad_(False)
        source = frontend_bev_source(data, net, clip_ids, quiet)
        finfo = {"kind": "checkpoint", "name": net.cfg.name, "digest": frontend_digest(net),
                 "path": None if isinstance(frontend, IpmFrontend) else str(frontend), "config": net.cfg.to_dict()}
        return source, net.cfg.grid, finfo
    if predictions_dir(frontend) is not None:
        source, grid = predictions_bev_source(data, Path(frontend), clip_ids)
        return source, grid, {"kind": "predictions", "path": str(frontend)}
    raise InputError("frontend not found: give a frontend checkpoint (bddmap train --stage frontend) or a folder "
                     "of BEV prediction files", Path(str(frontend)))
