"""Training loops of ``bddmap train``: the frontend on single frames, NeMO on T-frame clips.

Paper appendix A.1 ("training phase"), the PV-to-BEV model and the fusion are
trained separately:

* :func:`train_frontend` - the default frontend (``bddmap.nemo.frontend``) on
  the single frames of the train scenes (samples at 2.5 Hz): weighted
  cross-entropy on the visible cells (every cell with ``full_grid``), Adam lr 1e-3, weight decay 1e-7.
* :func:`train_fusion` - NeMO (LSA + HomoGridFusion) on the T = 4 / D = 4
  training clips.  The frontend is frozen (eval mode); its per-frame bev
  probabilities are computed once per scene and cached on disk
  (``DATASET/cache/<clip>/bev_<frontend digest>.npy``, float16), so epochs never
  rerun it.  An external frontend is a folder of BEV prediction files
  (``data_spec/bev_predictions.md``) given instead of a checkpoint.  Each clip
  is fused on a fixed plane of ``plane_cells(grid)`` cells (256 x 256 at
  0.15 m, 128 x 128 at 0.3 m: 38.4 m), centred on the clip
  (``PlaneSpec.around``, as ``NeMO.plane_for``); the scene ground truth is
  rasterized on that plane; cross-entropy many-to-one (or the ablation's
  supervision) on the cells the visibility masks observed; Adam lr 1e-3,
  weight decay 1e-7.

Both validate on the val split every epoch (loss and mIoU: HDMapNet's IoU per
class with intersection and union summed over the split; the frontend on the
visible bev cells or, ``full_grid``, all of them; the fusion on the observed plane cells) and keep the best
checkpoint (lowest val loss; train loss without val scenes).  ``seed`` makes a
run repeatable (weights init, shuffling; ``minutes`` budgets are not, as they
depend on the machine's speed).  ``minutes`` count everything from ``start`` (the
command's start): caches, training, validation and saving; the loop, its
deadline checks and the rule for a validation that does not fit are
``bddmap.nemo.trainloop``.
"""

from __future__ import annotations

import math
import os
import random
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from ..core.errors import InputError
from .bev_sources import PredictionsData, fusion_bev_source, predictions_dir
from .checkpoint import FORMAT as FUSION_FORMAT
from .checkpoint import load_checkpoint, save_checkpoint
from .config import ABLATIONS, NemoConfig, ablation as apply_ablation, preset as nemo_preset
from .data import ClipDataset, FrameDataset, IpmSpec, NemoData, collate_clips, plane_cells, raster_style
from .device import DeviceLoader, autocast, to_device
from .frontend import FORMAT as FRONTEND_FORMAT
from .frontend import FrontendConfig, IpmFrontend, frontend_preset, n_parameters, save_frontend
from .model import NeMO
from .trainloop import Budget, fit, miou, validate

__all__ = ["STAGES", "TrainResult", "load_fusion", "miou", "train_frontend", "train_fusion"]

STAGES = ("frontend", "fusion")
CLASS_NAMES = ("divider", "ped_crossing", "boundary")
#: the batch tensors the networks read, moved to the training device (poses stay on the CPU: bddmap.nemo.device)
FRAME_KEYS = ("image", "mask", "target")
CLIP_KEYS = ("bev", "mask", "plane_target")


@dataclass
class TrainResult:
    stage: str
    checkpoint: Path
    epochs: int  # epochs run (a partial last epoch under a time budget counts)
    steps: int
    train_loss: float
    val_loss: float | None
    val_miou: dict | None  # {"divider", "ped_crossing", "boundary", "all"} in [0, 1]
    best_epoch: int
    seconds: float
    history: list = field(default_factory=list)
    info: dict = field(default_factory=dict)

    def summary(self) -> str:
        """One line: what was trained, final losses, the kept (best) epoch's val mIoU, time, checkpoint."""
        last = self.history[-1] if self.history else {}
        lv = last.get("val_loss")
        final = f"final train loss {self.train_loss:.4f}" + ("" if lv is None else f" / val loss {lv:.4f}")
        if last.get("val") not in (None, "done"):
            final += f", validation {last['val']}"
        if self.val_loss is None:
            kept = self.history[self.best_epoch - 1] if self.history else {}
            why = "no val scenes" if kept.get("val") is None else "not validated: out of time"
            best = f"best epoch {self.best_epoch} by train loss ({why})"
        else:
            best = f"best epoch {self.best_epoch}: val loss {self.val_loss:.4f}"
            if self.val_miou:
                per = ", ".join(f"{k} {100 * self.val_miou[k]:.1f}" for k in CLASS_NAMES)
                best += f", val mIoU {100 * self.val_miou['all']:.1f} % ({per})"
        what = self.info.get("what", self.stage)
        minutes = (self.info.get("budget") or {}).get("minutes")
        took = f"{self.seconds:.0f} s" + ("" if minutes is None else f" of a {60 * minutes:.0f} s budget")
        return f"{what}: {self.epochs} epoch(s), {self.steps} steps, {took}; {final}; {best} -> {self.checkpoint}"


# --------------------------------------------------------------------------- helpers
def _seed(seed: int) -> torch.Generator:
    random.seed(seed)
    np.random.seed(seed % (2**32))
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


def miou_counts(pred: torch.Tensor, target: torch.Tensor, valid: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """Intersection and union (3,) per class (divider, ped_crossing, boundary) of label maps on ``valid`` cells."""
    inter, union = np.zeros(3), np.zeros(3)
    for c in range(1, 4):
        p, t = (pred == c) & valid, (target == c) & valid
        inter[c - 1] = float((p & t).sum())
        union[c - 1] = float((p | t).sum())
    return inter, union


def _result(stage: str, out: Path, data: NemoData, epoch: int, budget: Budget, train_loss: float, history: list,
            best_epoch: int, extra: dict) -> TrainResult:
    """The :class:`TrainResult` of a finished training loop (the kept epoch's metrics; ``info["budget"]``)."""
    data.close()
    if epoch == 0:
        before = budget.loop_start - budget.start if budget.loop_start is not None else budget.elapsed()
        raise InputError(f"the time budget of {budget.minutes:g} min ended before the first training step "
                         f"({before:.0f} s went to loading and caches; the caches are kept, so a rerun starts "
                         "training sooner)", data.root)
    h = history[best_epoch - 1]
    return TrainResult(stage, out, epoch, budget.steps, train_loss, h["val_loss"], h["val_miou"], best_epoch,
                       budget.elapsed(), history, {**extra, "budget": budget.record()})


def _adam(model: torch.nn.Module, lr: float, weight_decay: float) -> torch.optim.Optimizer:
    return torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)


def _train_scenes(data: NemoData) -> tuple[list[str], list[str]]:
    """The annotated train and val scenes; ``InputError`` when no train scene is annotated."""
    train_ids, val_ids = data.scene_ids("train"), data.scene_ids("val")
    if not train_ids and isinstance(data, PredictionsData):
        raise InputError(f"no train scene has ground truth (<clip_id>.annotation.json in {data.pred_dir}, or the clip "
                         "folder's reviewed annotation.json)", data.root)
    if not train_ids:
        raise InputError("no train scene has a reviewed annotation.json (the ground truth for training)", data.root)
    return train_ids, val_ids


def _fusion_data(dataset, frontend) -> NemoData:
    """The fusion's training data: a :class:`PredictionsData` when ``frontend`` is a folder of BEV
    prediction files (scenes, frames, poses and ground truth from it: no clip folder needed)."""
    pred_dir = predictions_dir(frontend)
    if pred_dir is not None:
        if isinstance(dataset, PredictionsData) and dataset.pred_dir == pred_dir:
            return dataset
        return PredictionsData(dataset.dataset if isinstance(dataset, NemoData) else dataset, pred_dir)
    return dataset if isinstance(dataset, NemoData) else NemoData(dataset)


def _evaluator(model: torch.nn.Module, loader, batch_fn, budget: Budget, stage: str, quiet: bool, unit: str):
    """``evaluate(epoch)`` of :func:`bddmap.nemo.trainloop.fit`: a validation pass in eval mode without
    gradients, under the budget and a progress bar; None without a val loader."""
    if loader is None:
        return None
    budget.val_samples = len(loader.dataset)

    def evaluate(epoch: int):
        model.eval()
        with torch.no_grad():
            v = validate(loader, batch_fn, budget, f"{stage} val {epoch}", quiet, unit)
        model.train()
        return v

    return evaluate


def _check_out(out: Path, stage: str) -> None:
    """Refuse to overwrite a checkpoint of the other stage, or a file that is no bddmap checkpoint
    (a rerun of the same stage replaces its own checkpoint)."""
    if out.is_dir():
        raise InputError("--out is a folder; give a checkpoint file name", out)
    if not out.is_file():
        return
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            obj = torch.load(out, map_location="cpu", weights_only=True)
        fmt = obj.get("format") if isinstance(obj, dict) else None
    except Exception:
        fmt = None
    if fmt not in (FUSION_FORMAT, FRONTEND_FORMAT):  # somebody's file, not a checkpoint of ours: kept
        raise InputError("exists and is not a bddmap checkpoint; refusing to overwrite it (choose another --out)", out)
    other = {"frontend": FUSION_FORMAT, "fusion": FRONTEND_FORMAT}[stage]
    if fmt == other:
        what = "fusion" if stage == "frontend" else "frontend"
        raise InputError(f"is a {what} checkpoint; refusing to overwrite it with the {stage} stage (choose another --out)", out)


# --------------------------------------------------------------------------- frontend
def _frontend_val_batch(net: IpmFrontend, b: dict) -> tuple[float, int, np.ndarray, np.ndarray]:
    """One validation batch of frames: (summed loss, frames, intersection (3,), union (3,))."""
    logits = net(b["image"], b["mask"])
    valid = net.cfg.valid(b["mask"])
    i, u = miou_counts(logits.argmax(1), b["target"], valid)
    return float(net.loss(logits, b["target"], valid)) * len(b["image"]), len(b["image"]), i, u


def augment_frames(batch: dict, gen: torch.Generator, p_flip: float = 0.5, gain=(0.7, 1.3), shift: float = 20.0) -> dict:
    """A training batch of frames (``image`` (B, 3, R, C) uint8, ``mask`` and ``target`` (B, R, C)), augmented
    per frame: mirrored left-right with probability ``p_flip`` (image, mask and target together: a mirrored
    road is a road) and the image's brightness and contrast changed (``gain`` uniform in the range, plus
    an offset uniform in +-``shift`` grey levels, on the visible cells).  Other keys pass unchanged."""
    img, mask, tgt = batch["image"], batch["mask"], batch["target"]
    B = img.shape[0]
    flip = torch.rand(B, generator=gen) < p_flip
    fl = lambda x: torch.where(flip.view(-1, *[1] * (x.dim() - 1)), x.flip(-1), x)  # noqa: E731
    img, mask, tgt = fl(img), fl(mask), fl(tgt)
    g = gain[0] + (gain[1] - gain[0]) * torch.rand(B, 1, 1, 1, generator=gen)
    o = (2 * torch.rand(B, 1, 1, 1, generator=gen) - 1) * shift
    jit = (img.float() * g + o).clamp(0, 255).round().to(img.dtype)
    img = torch.where(mask.bool()[:, None], jit, img)
    return {**batch, "image": img, "mask": mask, "target": tgt}


def train_frontend(dataset, out=None, preset: str = "cpu", cfg: FrontendConfig | None = None, epochs: int | None = None,
                   minutes: float | None = None, seed: int = 0, batch_size: int = 8, lr: float = 1e-3,
                   weight_decay: float = 1e-7, quiet: bool = False, max_steps: int | None = None,
                   augment: bool = False, start: float | None = None, device="cpu") -> TrainResult:
    """Train the default frontend on the train scenes' frames; returns a :class:`TrainResult`.

    ``cfg`` overrides the ``preset`` (``cpu``: 100 x 100 at 0.3 m; ``paper``: 200 x 200 at 0.15 m).
    ``augment``: :func:`augment_frames` on every training batch (mirror + brightness / contrast).
    ``minutes`` count from ``start`` (a ``time.monotonic()`` value, default now; the CLI passes its own start).
    ``device``: where the network runs (``bddmap.nemo.device``; CUDA: bfloat16 mixed precision).
    """
    budget = Budget(epochs, minutes, "frontend", max_steps, start)
    dev = torch.device(device)
    data = dataset if isinstance(dataset, NemoData) else NemoData(dataset)
    cfg = cfg or frontend_preset(preset)
    out = Path(out) if out is not None else data.dataset.checkpoint("frontend")
    _check_out(out, "frontend")
    train_ids, val_ids = _train_scenes(data)
    train_ds = FrameDataset(data, "train", cfg.ipm, quiet)
    val_ds = FrameDataset(data, "val", cfg.ipm, quiet) if val_ids else None
    gen = _seed(seed)
    net = IpmFrontend(cfg).to(dev)
    opt = _adam(net, lr, weight_decay)
    loader = torch.utils.data.DataLoader(train_ds, batch_size=batch_size, shuffle=True, generator=gen, drop_last=False)
    val_loader = torch.utils.data.DataLoader(val_ds, batch_size=16) if val_ds is not None and len(val_ds) else None
    val_loader = None if val_loader is None else DeviceLoader(val_loader, dev, FRAME_KEYS)
    g = cfg.grid
    what = f"frontend {cfg.name} ({cfg.preset}, {g.rows}x{g.cols} @ {g.resolution} m, {n_parameters(net) / 1e3:.0f} k params)"
    meta_base = {"stage": "frontend", "dataset": str(data.root), "seed": seed, "train_scenes": len(train_ids),
                 "val_scenes": len(val_ids), "train_frames": len(train_ds), "lr": lr, "weight_decay": weight_decay,
                 "batch_size": batch_size, "augment": bool(augment),
                 "raster_style": raster_style(g.resolution).to_json()}  # the truth it learned

    def loss_of(b):
        if augment:
            b = augment_frames(b, gen)
        b = to_device(b, dev, FRAME_KEYS)
        with autocast(dev):
            return net.loss(net(b["image"], b["mask"]), b["target"], cfg.valid(b["mask"])), len(b["image"])

    evaluate = _evaluator(net, val_loader, lambda b: _frontend_val_batch(net, b), budget, "frontend", quiet, "batch")
    epoch, train_loss, history, best_epoch = fit("frontend", net, loader, loss_of, opt, budget, evaluate,
                                                 lambda m: save_frontend(out, net, {**meta_base, **m}), quiet)
    return _result("frontend", out, data, epoch, budget, train_loss, history, best_epoch,
                   {"what": what, "frames": len(train_ds)})


# --------------------------------------------------------------------------- fusion
def load_fusion(path, expected: NemoConfig | None = None) -> tuple[NeMO, dict]:
    """A fusion checkpoint of ``bddmap train --stage fusion``: (NeMO in eval mode, meta).

    ``InputError`` for a frontend checkpoint, another config (``expected``) or any damage.
    """
    path = Path(path)
    try:
        model, meta = load_checkpoint(path, expected)
    except InputError as e:
        if FRONTEND_FORMAT in str(e):
            raise InputError("this is a frontend checkpoint (stage frontend), not a NeMO fusion checkpoint", path) from None
        raise
    if meta.get("stage", "fusion") != "fusion":
        raise InputError(f"checkpoint of stage {meta.get('stage')!r}, expected a fusion checkpoint", path)
    return model, meta


def _fusion_val_batch(model: NeMO, item, grid, weight=None, lovasz: float = 0.0):
    """One validation batch of clips: (summed loss, clips, intersection (3,), union (3,))."""
    batch, plane = item
    out = model.forward_clip(batch["bev"], batch["poses"], plane, grid, batch["mask"])
    B = len(batch["poses"])
    i, u = miou_counts(out.logits.argmax(1), batch["plane_target"], out.observed)
    return float(model.loss(out, batch["plane_target"], weight, lovasz)) * B, B, i, u


def _fusion_config(cfg: NemoConfig | None, preset: str, ablation: str | None, prior: str | None) -> NemoConfig:
    """``cfg``, else the ``preset`` with the ``ablation``; ``prior`` overrides either's ``NemoConfig.prior``."""
    if cfg is None:
        cfg = nemo_preset(preset)
        if ablation not in (None, "full"):
            if ablation not in ABLATIONS:
                raise ValueError(f"unknown ablation {ablation!r} (known: {', '.join(ABLATIONS)})")
            cfg = apply_ablation(cfg, ablation)
    if prior is not None:
        cfg = replace(cfg, prior=prior)
    return cfg


def train_fusion(dataset, frontend, out=None, preset: str = "cpu", ablation: str | None = None,
                 cfg: NemoConfig | None = None, epochs: int | None = None, minutes: float | None = None, seed: int = 0,
                 batch_size: int = 1, lr: float = 1e-3, weight_decay: float = 1e-7, quiet: bool = False,
                 max_steps: int | None = None, plane: int | None = None,
                 class_weight: tuple | None = None, pose_noise: float = 0.0, prior: str | None = None,
                 lovasz: float = 0.0, start: float | None = None, device="cpu") -> TrainResult:
    """Train NeMO on the training clips with a frozen frontend; returns a :class:`TrainResult`.

    ``frontend``: a frontend checkpoint (``bddmap train --stage frontend``), an
    :class:`IpmFrontend`, or a folder of BEV prediction files (an external frontend).
    ``cfg`` overrides ``preset`` + ``ablation``; ``plane`` the plane side (default :func:`plane_cells`);
    ``class_weight`` (4 weights) weighs the cross-entropy (default: none, as the paper).
    ``pose_noise`` (sigma, default 0 = the paper): each training clip's fusion poses get
    Gaussian noise of s metres on x and y and s degrees on yaw, s drawn uniformly in
    [0, sigma] per clip, while the ground truth stays where it is (the benchmark's
    noise model), so the fusion learns not to trust a single misplaced frame.
    ``prior`` (``none`` / ``overwrite`` / ``gated``) overrides the preset's ``NemoConfig.prior``.
    ``lovasz`` (default 0 = the paper's cross-entropy alone) adds that weight times the
    Lovasz-softmax loss of the three map classes (a surrogate of the benchmark's IoU).
    ``minutes`` count from ``start`` (``time.monotonic()``, default now): the frontend cache is inside them.
    ``device``: where NeMO runs (``bddmap.nemo.device``; the frozen frontend's cache is made on the CPU).
    """
    budget = Budget(epochs, minutes, "fusion", max_steps, start)
    dev = torch.device(device)
    if not (pose_noise >= 0 and math.isfinite(pose_noise)):
        raise ValueError(f"pose_noise must be >= 0, got {pose_noise}")
    if not (lovasz >= 0 and math.isfinite(lovasz)):
        raise ValueError(f"lovasz must be >= 0, got {lovasz}")
    data = _fusion_data(dataset, frontend)
    cfg = _fusion_config(cfg, preset, ablation, prior)
    name = "fusion" if ablation in (None, "full") else f"fusion_{ablation}"
    out = Path(out) if out is not None else data.dataset.checkpoint(name)
    _check_out(out, "fusion")
    train_ids, val_ids = _train_scenes(data)
    # the frozen frontend, its cache, or an external frontend's files
    source, grid, finfo = fusion_bev_source(data, frontend, train_ids + val_ids, quiet)
    spec = IpmSpec(grid)
    P = int(plane or plane_cells(grid))
    gen = _seed(seed)
    model = NeMO(cfg).to(dev)
    r = float(cfg.map_resolution or grid.resolution)
    train_ds = ClipDataset(data, "train", spec, P, r, source, quiet)
    val_ds = ClipDataset(data, "val", spec, P, r, source, quiet) if val_ids else None
    if not len(train_ds):
        raise InputError(f"no training clip of T = {data.T} samples in the train scenes", data.root)
    coll = lambda items: collate_clips(items, P, r)  # noqa: E731
    loader = torch.utils.data.DataLoader(train_ds, batch_size=batch_size, shuffle=True, generator=gen, collate_fn=coll)
    val_loader = (torch.utils.data.DataLoader(val_ds, batch_size=batch_size, collate_fn=coll)
                  if val_ds is not None and len(val_ds) else None)
    val_loader = None if val_loader is None else DeviceLoader(val_loader, dev, CLIP_KEYS)
    opt = _adam(model, lr, weight_decay)
    weight = None if class_weight is None else torch.tensor([float(w) for w in class_weight], dtype=torch.float32,
                                                            device=dev)
    what = (f"fusion NeMO ({cfg.preset}{'' if name == 'fusion' else ', ' + ablation}, {n_parameters(model) / 1e3:.0f} k "
            f"params, bev {grid.rows}x{grid.cols} @ {grid.resolution} m, plane {P}x{P})")
    meta_base = {"stage": "fusion", "dataset": str(data.root), "seed": seed, "ablation": ablation or "full",
                 "bev_grid": {"rows": grid.rows, "cols": grid.cols, "resolution": grid.resolution, "x_min": grid.x_min},
                 "plane": P, "frontend": finfo, "train_scenes": len(train_ids), "val_scenes": len(val_ids),
                 "train_clips": len(train_ds), "T": data.T, "D": data.D, "lr": lr, "weight_decay": weight_decay,
                 "batch_size": batch_size, "class_weight": None if weight is None else weight.tolist(),
                 "pose_noise": float(pose_noise), "lovasz": float(lovasz),
                 "raster_style": raster_style(grid.resolution).to_json()}  # the truth it learned

    def loss_of(item):
        batch, plane_spec = item
        poses = batch["poses"]
        if pose_noise > 0:
            poses = noisy_poses(poses, pose_noise, gen)
        batch = to_device(batch, dev, CLIP_KEYS)
        with autocast(dev):
            out_c = model.forward_clip(batch["bev"], poses, plane_spec, grid, batch["mask"])
            return model.loss(out_c, batch["plane_target"], weight, lovasz), len(batch["poses"])

    unit = "clip" if batch_size == 1 else "batch"
    evaluate = _evaluator(model, val_loader, lambda b: _fusion_val_batch(model, b, grid, weight, lovasz), budget,
                          "fusion", quiet, unit)
    epoch, train_loss, history, best_epoch = fit("fusion", model, loader, loss_of, opt, budget, evaluate,
                                                 lambda m: save_checkpoint(out, model, {**meta_base, **m}), quiet, unit)
    return _result("fusion", out, data, epoch, budget, train_loss, history, best_epoch,
                   {"what": what, "clips": len(train_ds)})


def noisy_poses(poses: torch.Tensor, sigma: float, gen: torch.Generator) -> torch.Tensor:
    """``poses`` (B, T, 3) plus Gaussian noise: s m on x, y and s degrees on yaw, with s
    uniform in [0, sigma] per clip (the training augmentation of ``train_fusion``)."""
    p = torch.as_tensor(poses, dtype=torch.float64)
    s = torch.rand(p.shape[0], 1, 1, generator=gen, dtype=torch.float64) * float(sigma)
    scale = torch.tensor([1.0, 1.0, math.pi / 180.0], dtype=torch.float64)
    return p + torch.randn(p.shape, generator=gen, dtype=torch.float64) * s * scale


def threads(n: int | None) -> None:
    """Set torch's CPU threads (``None``: leave the default)."""
    if n:
        torch.set_num_threads(int(n))
        os.environ.setdefault("OMP_NUM_THREADS", str(int(n)))
