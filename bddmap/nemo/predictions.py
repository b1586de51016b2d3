"""Per-frame BEV prediction files: how any frontend feeds NeMO and the benchmark.

Format (``data_spec/bev_predictions.md``): one ``PRED_DIR/<clip_id>.npz`` per
scene (``numpy.savez``, no pickles) with

    probs        (N, 4, rows, cols) float16  class probabilities: background, divider, ped_crossing, boundary
    mask         (N, rows, cols)    bool     the cells predicted: visibility, or all (cells outside are ignored)
    poses        (N, 3)             float64  world_from_ego (x, y, yaw) of each frame
    frame_index  (N,)               int64    video frame of each row, strictly increasing
    meta         ()                 str      JSON: {"format": "bddmap.bev_predictions", "version": 1,
                                             "clip_id", "bev_grid": {"rows", "cols", "resolution", "x_min"},
                                             "geo_origin", "frontend"}

The ground truth of a scene is the dataset clip folder's ``annotation.json``,
or ``PRED_DIR/<clip_id>.annotation.json`` when that file exists
(:func:`ground_truth_path`).

Example:
    >>> p = BevPredictions("c", np.full((1, 4, 8, 8), 0.25, np.float16), np.ones((1, 8, 8), bool),
    ...                    np.zeros((1, 3)), np.zeros(1, np.int64), BevGrid(8, 8, 1.0))
    >>> import tempfile, os
    >>> d = tempfile.mkdtemp(); _ = write_predictions(os.path.join(d, "c.npz"), p)
    >>> read_predictions(os.path.join(d, "c.npz")).probs.shape
    (1, 4, 8, 8)
"""

from __future__ import annotations

import json
import os
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..core.datasetdir import DatasetDir, as_dataset, row_clips, sample_frames, scene_split
from ..core.errors import InputError
from ..core.geometry import BevGrid, origin_to_json
from ..core.io import atomic_path
from ..core.progress import progress
from .data import NemoData, ipm_image
from .frontend import IpmFrontend, load_frontend

__all__ = ["FORMAT", "VERSION", "BevPredictions", "ground_truth_path", "make_splits", "predict_dataset", "predict_scene",
           "prediction_path", "read_predictions", "write_predictions"]

FORMAT = "bddmap.bev_predictions"
VERSION = 1
ARRAYS = ("probs", "mask", "poses", "frame_index", "meta")
META_KEYS = ("format", "version", "clip_id", "bev_grid", "geo_origin", "frontend")
GRID_KEYS = ("rows", "cols", "resolution", "x_min")


@dataclass
class BevPredictions:
    """One scene's per-frame bev predictions (module docstring for the arrays)."""

    clip_id: str
    probs: np.ndarray  # (N, 4, R, C) float16
    mask: np.ndarray  # (N, R, C) bool
    poses: np.ndarray  # (N, 3) float64
    frame_index: np.ndarray  # (N,) int64
    bev_grid: BevGrid
    geo_origin: dict | None = None  # {"latitude", "longitude", "height"} of the world frame
    frontend: str = "unknown"
    extra: dict = field(default_factory=dict)  # further meta keys (kept on round trips)

    def __len__(self) -> int:
        return int(self.frame_index.shape[0])

    def meta(self) -> dict:
        g = self.bev_grid
        return {**self.extra, "format": FORMAT, "version": VERSION, "clip_id": self.clip_id,
                "bev_grid": {"rows": int(g.rows), "cols": int(g.cols), "resolution": float(g.resolution),
                             "x_min": float(g.x_min)},
                "geo_origin": self.geo_origin, "frontend": self.frontend}

    def rows_of(self, frames) -> np.ndarray:
        """Row index of each video frame in ``frames`` (``KeyError`` for a frame not in the file)."""
        lut = {int(f): k for k, f in enumerate(self.frame_index)}
        return np.array([lut[int(f)] for f in frames], dtype=np.int64)


def prediction_path(pred_dir: str | os.PathLike, clip_id: str) -> Path:
    return Path(pred_dir) / f"{clip_id}.npz"


def ground_truth_path(pred_dir: str | os.PathLike | None, clip_id: str, dataset: str | os.PathLike | None = None) -> Path:
    """``PRED_DIR/<clip_id>.annotation.json`` when it exists, else ``DATASET/clips/<clip_id>/annotation.json``."""
    if pred_dir is not None:
        p = Path(pred_dir) / f"{clip_id}.annotation.json"
        if p.is_file():
            return p
    in_dataset = None if dataset is None else as_dataset(dataset).annotation_path(clip_id)
    if in_dataset is not None and in_dataset.is_file():
        return in_dataset
    # name the file the dataset is missing (its clip's annotation.json), else the predictions' one
    where = in_dataset if in_dataset is not None else Path(pred_dir or ".") / f"{clip_id}.annotation.json"
    raise InputError(f"no ground truth for scene {clip_id} (not found, nor {clip_id}.annotation.json beside "
                     "the predictions)", where)


# --------------------------------------------------------------------------- validation
def _validate(path: Path, arrays: dict, meta: dict, check_name: bool) -> None:
    def bad(msg):
        raise InputError(f"invalid BEV predictions file: {msg}", path)

    if meta.get("format") != FORMAT:
        bad(f"meta format is {meta.get('format')!r}, expected {FORMAT!r}")
    if meta.get("version") != VERSION:
        bad(f"meta version {meta.get('version')!r} is not supported (expected {VERSION})")
    missing = [k for k in META_KEYS if k not in meta]
    if missing:
        bad(f"meta lacks {', '.join(missing)}")
    g = meta["bev_grid"]
    if not isinstance(g, dict) or any(k not in g for k in GRID_KEYS):
        bad(f"meta bev_grid must hold {', '.join(GRID_KEYS)}")
    try:
        rows, cols, res, x_min = int(g["rows"]), int(g["cols"]), float(g["resolution"]), float(g["x_min"])
    except (TypeError, ValueError):
        bad("meta bev_grid values must be numbers")
    if rows < 1 or cols < 1 or not res > 0 or not np.isfinite(x_min):
        bad(f"meta bev_grid is not a grid ({g})")
    if not isinstance(meta["clip_id"], str) or not meta["clip_id"]:
        bad("meta clip_id must be a non-empty string")
    if check_name and path.name != f"{meta['clip_id']}.npz":
        bad(f"the file of scene {meta['clip_id']} must be named {meta['clip_id']}.npz")
    if meta["geo_origin"] is not None and not (isinstance(meta["geo_origin"], dict)
                                               and {"latitude", "longitude"} <= set(meta["geo_origin"])):
        bad("meta geo_origin must be null or {latitude, longitude, height}")
    if not isinstance(meta["frontend"], str):
        bad("meta frontend must be a string")
    p, m, ps, fi = (arrays[k] for k in ("probs", "mask", "poses", "frame_index"))
    n = fi.shape[0] if fi.ndim == 1 else -1
    want = {"probs": ((n, 4, rows, cols), np.float16), "mask": ((n, rows, cols), np.bool_),
            "poses": ((n, 3), np.float64), "frame_index": ((n,), np.int64)}
    for k, (shape, dt) in want.items():
        a = arrays[k]
        if a.dtype != dt:
            bad(f"{k} must be {np.dtype(dt).name}, not {a.dtype.name}")
        if a.shape != shape:
            exp = "x".join("N" if s == -1 else str(s) for s in (shape if n >= 0 else (("N",) + shape[1:])))
            bad(f"{k} has shape {'x'.join(map(str, a.shape))}, expected {exp} (N = frames, bev grid {rows}x{cols})")
    if n < 1:
        bad("no frames (N = 0)")
    if np.any(fi < 0) or np.any(np.diff(fi) <= 0):
        bad("frame_index must be non-negative and strictly increasing")
    if not np.isfinite(ps).all():
        bad("poses must be finite")
    for k0 in range(0, n, 64):  # chunked: a scene may be large
        q = p[k0 : k0 + 64].astype(np.float32)
        if not np.isfinite(q).all() or q.min() < -1e-3 or q.max() > 1.0 + 1e-2:
            bad("probs must be probabilities in [0, 1]")
        s = q.sum(1)[m[k0 : k0 + 64]]
        if s.size and np.abs(s - 1.0).max() > 0.02:
            bad(f"probs must sum to 1 over the 4 classes on visible cells (found {float(s.min()):.3f}..{float(s.max()):.3f})")


def _meta_from(arr: np.ndarray, path: Path) -> dict:
    if arr.dtype.kind not in ("U", "S") or arr.size != 1:
        raise InputError("invalid BEV predictions file: meta must be one JSON string (a 0-d string array)", path)
    text = arr.reshape(-1)[0]
    text = text.decode("utf-8") if isinstance(text, bytes) else str(text)
    try:
        meta = json.loads(text)
    except ValueError as e:
        raise InputError(f"invalid BEV predictions file: meta is not JSON ({e})", path) from None
    if not isinstance(meta, dict):
        raise InputError("invalid BEV predictions file: meta JSON is not an object", path)
    return meta


def read_predictions(path: str | os.PathLike, check_name: bool = True) -> BevPredictions:
    """Read and validate one predictions file; any problem raises one ``InputError`` naming it.

    ``check_name``: the file must be named ``<meta clip_id>.npz``.
    """
    path = Path(path)
    if not path.is_file():
        raise InputError("BEV predictions file not found", path)
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in ARRAYS if k not in z.files]
            if missing:
                raise InputError(f"invalid BEV predictions file: missing arrays {', '.join(missing)}", path)
            arrays = {k: z[k] for k in ARRAYS}
    except InputError:
        raise
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as e:
        why = ("not a zip archive" if not zipfile.is_zipfile(path)
               else "it holds pickled (object) arrays, which bddmap never loads" if "pickle" in str(e)
               else (str(e).splitlines() or [type(e).__name__])[0][:160])
        raise InputError(f"not a readable BEV predictions file (.npz): {why}", path) from None
    meta = _meta_from(arrays["meta"], path)
    _validate(path, arrays, meta, check_name)
    g = meta["bev_grid"]
    extra = {k: v for k, v in meta.items() if k not in META_KEYS}
    return BevPredictions(meta["clip_id"], arrays["probs"], arrays["mask"], arrays["poses"], arrays["frame_index"],
                          BevGrid(int(g["rows"]), int(g["cols"]), float(g["resolution"]), float(g["x_min"])),
                          meta["geo_origin"], meta["frontend"], extra)


def write_predictions(path: str | os.PathLike, preds: BevPredictions) -> Path:
    """Validate ``preds`` and write it to ``path`` (atomically, uncompressed ``.npz``).

    ``probs`` are converted to float16, ``mask`` to bool, ``poses`` to float64 and
    ``frame_index`` to int64; a shape or value problem raises ``InputError``.
    """
    path = Path(path)
    arrays = {"probs": np.asarray(preds.probs, dtype=np.float16), "mask": np.asarray(preds.mask, dtype=bool),
              "poses": np.asarray(preds.poses, dtype=np.float64), "frame_index": np.asarray(preds.frame_index, dtype=np.int64)}
    meta = preds.meta()
    _validate(path, arrays, meta, check_name=True)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path, suffix=".npz") as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, **arrays, meta=np.array(json.dumps(meta, sort_keys=True)))
    return path


# --------------------------------------------------------------------------- running a frontend
def _frontend(frontend):
    if isinstance(frontend, IpmFrontend):
        return frontend
    return load_frontend(frontend)[0]


def predict_scene(frontend, dataset, clip_id: str, sample_hz: float | None = None, batch: int = 16,
                  quiet: bool = True) -> BevPredictions:
    """Run a frontend (an :class:`~bddmap.nemo.frontend.IpmFrontend` or a checkpoint path) over a
    scene's samples (``sample_hz``, default the dataset's: 2.5 Hz) -> :class:`BevPredictions`.

    ``dataset`` is a dataset folder or a :class:`~bddmap.nemo.data.NemoData`.  The IPM cache
    of the scene is built when missing.
    """
    net = _frontend(frontend)
    data = dataset if isinstance(dataset, NemoData) else NemoData(dataset)
    spec = net.cfg.ipm
    scene = data.scene(clip_id)
    ipm, rows = data.ipm(clip_id, spec, quiet)
    if sample_hz is None or float(sample_hz) == data.sample_hz:
        frames = scene.samples(data.sample_hz)
    else:
        ok = np.isfinite(scene.poses).all(1)
        frames = [f for f in sample_frames(scene.frame_count, scene.fps, sample_hz) if ok[f]]
    vis = scene.visibility(spec)
    probs = np.zeros((len(frames), 4, spec.grid.rows, spec.grid.cols), np.float16)
    mask_t = torch.from_numpy(vis)
    bar = progress(total=len(frames), desc=f"frontend {clip_id}", quiet=quiet, unit="frame")
    for k0 in range(0, len(frames), batch):
        fr = frames[k0 : k0 + batch]
        img = np.stack([ipm[rows[f]] if f in rows else ipm_image(scene.image(f), scene.calibration, spec, vis) for f in fr])
        p = net.predict(torch.from_numpy(img), mask_t[None].expand(len(fr), -1, -1), batch)
        probs[k0 : k0 + len(fr)] = p.numpy().astype(np.float16)
        bar.update(len(fr))
    bar.close()
    scene.close()
    valid = net.cfg.valid(vis)
    return BevPredictions(clip_id, probs, np.broadcast_to(valid, (len(frames),) + vis.shape).copy(),
                          scene.poses[frames].astype(np.float64), np.asarray(frames, np.int64), spec.grid,
                          origin_to_json(scene.geo_origin), net.cfg.name + (", full grid" if net.cfg.full_grid else ""))


def predict_dataset(frontend, dataset, out_dir: str | os.PathLike, split: str = "val", sample_hz: float | None = None,
                    quiet: bool = True) -> list[Path]:
    """:func:`predict_scene` for every annotated scene of ``split``, written to ``OUT_DIR/<clip_id>.npz``."""
    net = _frontend(frontend)
    data = dataset if isinstance(dataset, NemoData) else NemoData(dataset)
    return [write_predictions(prediction_path(out_dir, cid), predict_scene(net, data, cid, sample_hz, quiet=quiet))
            for cid in data.scene_ids(split)]


# --------------------------------------------------------------------------- splits.json of a predictions folder
def make_splits(pred_dir: str | os.PathLike, dataset: str | os.PathLike, val_fraction: float = 0.1,
                seed: int | str = "bddmap", T: int = 4, D: int = 4, force: bool = False,
                quiet: bool = True) -> dict:
    """Write ``DATASET/splits.json`` for the scenes of a predictions folder (``bddmap make-splits``).

    Scenes: the ``PRED_DIR/<clip_id>.npz`` files (each read and checked) with ground truth
    (:func:`ground_truth_path`; those without are left out and counted).  Split by scene with
    ``bddmap.core.datasetdir.scene_split`` (``val_fraction``, the hash ``seed``); training clips of the
    train scenes cut from each file's rows (T consecutive rows, step D: ``row_clips``, rule ``rows``).
    An existing ``splits.json`` is an ``InputError`` unless ``force``.  Returns the document plus
    ``"left_out"`` (scenes without ground truth) and ``"path"``.
    """
    pred_dir, ds = Path(pred_dir), DatasetDir(Path(dataset))
    if not pred_dir.is_dir():
        raise InputError("predictions folder not found", pred_dir)
    if ds.splits_exist() and not force:
        raise InputError("exists; refusing to overwrite it (pass --force to replace it)", ds.splits_path)
    files = sorted(f for f in pred_dir.glob("*.npz") if f.is_file())
    if not files:
        raise InputError("no BEV predictions files (<clip_id>.npz) in the folder", pred_dir)
    frames, left_out = {}, []
    for f in progress(files, desc="reading predictions", quiet=quiet, unit="scene"):
        p = read_predictions(f)
        try:
            ground_truth_path(pred_dir, p.clip_id, ds)
        except InputError:
            left_out.append(p.clip_id)
            continue
        frames[p.clip_id] = [int(i) for i in p.frame_index]
    if not frames:
        raise InputError(f"no scene has ground truth (<clip_id>.annotation.json beside its predictions; "
                         f"{len(left_out)} files without)", pred_dir)
    split = scene_split(list(frames), val_fraction, str(seed))
    clips = [c for cid in split["train"] for c in row_clips(cid, frames[cid], T, D)]
    doc = {"val_fraction": float(val_fraction), "seed": seed, "predictions": str(pred_dir.resolve()),
           "train": split["train"], "val": split["val"],
           "training_clips": {"T": int(T), "D": int(D), "rule": "rows", "clips": clips}}
    ds.root.mkdir(parents=True, exist_ok=True)
    path = ds.save_splits(doc)
    ds.load_splits()  # what we wrote reads back (the schema)
    return {**doc, "left_out": left_out, "path": path}

