"""The benchmark's inputs, read and checked: the split's scenes, their BEV predictions (given, or made by a
frontend checkpoint), their ground truth, and the fusers of the methods."""

from __future__ import annotations

import hashlib
from pathlib import Path

from ..core.annotation import Annotation, load_annotation
from ..core.datasetdir import DatasetDir, as_dataset
from ..core.errors import InputError
from ..core.progress import progress
from ..core.rasterize import RasterStyle
from ..nemo import Maxpool, Overwrite, ablation, load_checkpoint
from ..nemo.data import NemoData
from ..nemo.data import raster_style as training_raster_style
from ..nemo.device import DeviceFuser
from ..nemo.frontend import load_frontend
from ..nemo.predictions import BevPredictions, ground_truth_path, predict_scene, read_predictions, write_predictions
from .config import BenchmarkConfig
from .report import grid_text

__all__ = ["check_inputs", "check_origin", "check_same_grid", "file_sha256", "frontend_predictions", "grid_text",
           "load_fusers", "load_scene", "prediction_source", "raster_style", "read_bev_predictions", "split_ids"]


def split_ids(dataset, split: str) -> list[str]:
    """The scene ids of ``split`` (``DatasetDir.load_splits``: the file checked); an empty split is an error."""
    splits = DatasetDir(dataset).load_splits()
    ids = splits.ids(split)
    if not ids:
        raise InputError(f"split {split!r} is empty", splits.path)
    return ids


def read_bev_predictions(path, clip_id: str | None = None) -> BevPredictions:
    """Read ``PRED_DIR/<clip_id>.npz`` (``bddmap.nemo.predictions.read_predictions``: every
    check of the format); any problem is one :class:`InputError` naming the file."""
    path = Path(path)
    p = read_predictions(path, check_name=True)
    if clip_id is not None and p.clip_id != clip_id:
        raise InputError(f"invalid BEV predictions file: meta clip_id is {p.clip_id!r}, expected {clip_id!r}", path)
    return p


def raster_style(resolution: float) -> RasterStyle:
    """The ground-truth style of a grid: HDMapNet's, line thickness ``floor(0.75 m / resolution)``
    cells (5 at 0.15 m, 2 at 0.3 m) - the rule the trainer uses (``bddmap.nemo.data.raster_style``),
    so the benchmark scores against the masks the models were trained on."""
    return training_raster_style(resolution)


def check_same_grid(grid, what: str, ref, ref_what: str, path) -> None:
    """``InputError`` (naming both grids) when ``grid`` (of ``what``, the file ``path``) is not ``ref`` (of
    ``ref_what``): IoUs on different grids (resolution, extent) are not comparable."""
    if grid_text(grid) != grid_text(ref):
        raise InputError(f"{what} has bev grid {grid_text(grid)}, but {ref_what} has {grid_text(ref)}: results "
                         "of different grids are not comparable", path)


def file_sha256(path) -> str:
    """SHA-256 of a file's bytes (checkpoints named in ``results.json``)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


# --------------------------------------------------------------------------- predictions and ground truth
def check_origin(preds: BevPredictions, ann: Annotation, ann_path: Path, pred_path: Path) -> None:
    """``InputError`` when the predictions' geo origin differs from the annotation's."""
    g = preds.geo_origin
    if not isinstance(g, dict):
        return
    try:
        lat, lon = float(g["latitude"]), float(g["longitude"])
    except (KeyError, TypeError, ValueError):
        return
    o = ann.geo_origin
    if o is None:
        raise InputError(f"geo_origin of the predictions is set, but {ann_path.name} has none (mapped without GPS): "
                         "poses and ground truth would not line up", pred_path)
    if abs(lat - o.latitude) > 1e-7 or abs(lon - o.longitude) > 1e-7:
        raise InputError(f"geo_origin of the predictions ({lat}, {lon}) differs from the annotation's "
                         f"({o.latitude}, {o.longitude}) in {ann_path.name}: poses and ground truth would not "
                         f"line up", pred_path)


def load_scene(dataset, pred_dir: Path, clip_id: str) -> tuple[BevPredictions, Annotation, Path]:
    """One scene's predictions and ground truth (``ground_truth_path``), checked to share the geo origin;
    returns (predictions, annotation, annotation path)."""
    if dataset is not None:  # a scene whose clip was rejected has stale or no outputs
        as_dataset(dataset).clip(clip_id).require_accepted("the benchmark")
    pred_path = pred_dir / f"{clip_id}.npz"
    preds = read_bev_predictions(pred_path, clip_id)
    ann_path = ground_truth_path(pred_dir, clip_id, dataset)
    ann = load_annotation(ann_path)
    check_origin(preds, ann, ann_path, pred_path)
    return preds, ann, ann_path


def check_inputs(dataset, pred_dir: Path, ids: list[str], quiet: bool) -> None:
    """Every scene's inputs read and checked before the (long) fusion runs: a bad file fails in
    seconds, not after an hour.  All scenes must share one bev grid (the split's IoU sums them)."""
    first = None
    for cid in progress(ids, desc="checking inputs", quiet=quiet, unit="scene"):
        preds = load_scene(dataset, pred_dir, cid)[0]
        if first is None:
            first = preds.bev_grid
        check_same_grid(preds.bev_grid, f"{cid}.npz", first, f"{ids[0]}.npz", pred_dir / f"{cid}.npz")


def prediction_source(cfg: BenchmarkConfig, ids: list[str], out_dir: Path, device=None) -> tuple[Path, dict]:
    """The predictions folder and ``results.json``'s ``config.predictions``: the user's files
    (``--predictions``, every scene present) or ours (``--frontend``, in ``OUT/predictions/``)."""
    if cfg.predictions is not None:
        pred_dir = Path(cfg.predictions)
        if not pred_dir.is_dir():
            raise InputError("predictions folder not found", pred_dir)
        missing = [c for c in ids if not (pred_dir / f"{c}.npz").is_file()]
        if missing:
            raise InputError(f"no predictions for {len(missing)} of {len(ids)} {cfg.split} scenes "
                             f"(first: {missing[0]}.npz)", pred_dir)
        return pred_dir, {"kind": "files", "predictions": str(pred_dir.resolve())}
    pred_dir = out_dir / "predictions"
    pred_dir.mkdir(parents=True, exist_ok=True)
    return pred_dir, {"kind": "frontend", "predictions": str(pred_dir.resolve()),
                      **frontend_predictions(cfg, ids, pred_dir, cfg.quiet, device)}


def frontend_predictions(cfg: BenchmarkConfig, ids: list[str], pred_dir: Path, quiet: bool, device=None) -> dict:
    """Run the frontend checkpoint over the scenes (on ``device``, default the CPU) with
    ``bddmap.nemo.predictions.predict_scene``; files are cached in ``pred_dir`` and reused while their
    ``frontend_sha256`` and ``poses_fingerprint`` (``NemoData.poses_fingerprint``) match."""
    sha = file_sha256(cfg.frontend)
    net = None
    data = NemoData(cfg.dataset)
    made = 0
    for cid in ids:
        out = pred_dir / f"{cid}.npz"
        poses = data.poses_fingerprint(cid)  # (a clip rebuilt, or its map refined since, is predicted again)
        if out.is_file():
            try:
                extra = read_bev_predictions(out, cid).extra
                if extra.get("frontend_sha256") == sha and extra.get("poses_fingerprint") == poses:
                    continue
            except InputError:
                pass  # a stale or broken cache file is predicted again
        if net is None:
            net = load_frontend(cfg.frontend)[0].eval().to(device or "cpu")
        p = predict_scene(net, data, cid, quiet=quiet)
        p.extra["frontend_sha256"] = sha
        p.extra["poses_fingerprint"] = poses
        p.extra["frontend_checkpoint"] = str(Path(cfg.frontend).resolve())
        write_predictions(out, p)
        made += 1
    if data is not None and hasattr(data, "close"):
        data.close()
    return {"frontend": str(Path(cfg.frontend).resolve()), "frontend_sha256": sha, "predicted_scenes": made,
            "cached_scenes": len(ids) - made}


# --------------------------------------------------------------------------- fusers
def _checkpoint_info(path, model, meta) -> dict:
    return {"path": str(Path(path).resolve()), "sha256": file_sha256(path), "config": model.cfg.to_dict(),
            "meta": meta}


def load_fusers(cfg: BenchmarkConfig, device=None) -> tuple[dict, dict]:
    """``({method key: fuser}, {method key: its checkpoint for results.json})`` of ``--methods`` and
    ``--ablation``; an ablation's entry lists how its config differs from the one expected of it.
    On a CUDA ``device`` the NeMO models run there (:class:`~bddmap.nemo.device.DeviceFuser`); the
    baselines, a few element-wise operations per frame, stay on the CPU with the map."""
    fusers, info = {}, {}
    on = (lambda model: DeviceFuser(model, device)) if device is not None and device.type != "cpu" else (lambda m: m)
    base = None
    grid_of = None  # (training bev grid, path) of the first checkpoint that records one: the others must match
    for m in cfg.methods:
        if m == "overwrite":
            fusers[m] = Overwrite()
        elif m == "maxpool":
            fusers[m] = Maxpool()
        else:
            model, meta = load_checkpoint(cfg.checkpoint)
            grid_of = _same_training_grid(meta, cfg.checkpoint, grid_of)
            fusers[m], base = on(model), model.cfg
            info[m] = _checkpoint_info(cfg.checkpoint, model, meta)
    for name, path in cfg.ablations.items():
        model, meta = load_checkpoint(path)
        grid_of = _same_training_grid(meta, path, grid_of)
        key = f"nemo:{name}"
        fusers[key] = on(model)
        d = _checkpoint_info(path, model, meta)
        if base is not None:
            want = ablation(base, name).to_dict()
            d["differs_from_expected"] = {k: v for k, v in model.cfg.to_dict().items() if want.get(k) != v}
        info[key] = d
    return fusers, info


def _same_training_grid(meta: dict, path, grid_of):
    """A NeMO checkpoint's training bev grid (``meta["bev_grid"]``, when recorded) checked against the
    first one's (``grid_of`` = (grid, path) or None); returns the reference."""
    g = meta.get("bev_grid") if isinstance(meta, dict) else None
    if not isinstance(g, dict):
        return grid_of
    if grid_of is None:
        return g, path
    check_same_grid(g, f"checkpoint {Path(path).name} (its training)", grid_of[0],
                    f"checkpoint {Path(grid_of[1]).name}", path)
    return grid_of
