"""Scoring one scene: the pose noise, the scene grid and its evaluation region, and the IoU counts of every
(noise level, method) fused over the scene's frames (``score_scene``)."""

from __future__ import annotations

import time
import zlib
from dataclasses import dataclass, field

import numpy as np
import torch

from ..core.annotation import Annotation
from ..core.geometry import BevGrid, PixelmapGrid, world_from_ego
from ..core.rasterize import RasterStyle, bev_masks_batch, scene_masks, to_index
from ..metrics.iou import confusion, counts_from_confusion, labels_from_probs
from ..nemo import StreamFuser
from ..nemo.predictions import BevPredictions
from ..nemo.register import refine_trajectory
from .config import level_key

__all__ = ["RANGE_BANDS", "SceneScore", "evaluation_region", "noise_rng", "pose_noise", "range_bands",
           "scene_bounds", "score_scene"]


# --------------------------------------------------------------------------- geometry helpers
def pose_noise(poses, sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Poses (N, 3) with Gaussian noise: N(0, sigma) degrees on the yaw, N(0, sigma) metres
    on x and y, independently per frame (paper table 4; the roll and pitch of the paper's
    three Euler angles do not exist in the 2-D pose).  ``sigma`` 0 returns the poses unchanged."""
    p = np.array(poses, dtype=np.float64, copy=True).reshape(-1, 3)
    if sigma <= 0:
        return p
    e = rng.normal(0.0, float(sigma), size=p.shape)
    p[:, :2] += e[:, :2]
    p[:, 2] += np.deg2rad(e[:, 2])
    return p


def noise_rng(seed: int, clip_id: str, sigma: float) -> np.random.Generator:
    """The generator of one (scene, level): the same for every method, independent of the
    other scenes and levels (adding a level or a scene changes nothing else)."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), zlib.crc32(clip_id.encode()),
                                                         int(round(float(sigma) * 1e6))]))


def _bev_corners(bev: BevGrid) -> np.ndarray:
    """Ego (x, y) of the bev grid's outer corners (cell edges)."""
    y = bev.y_max
    return np.array([[bev.x_min, -y], [bev.x_max, -y], [bev.x_max, y], [bev.x_min, y]])


def scene_bounds(poses, bev: BevGrid, margin: float = 1.0) -> tuple[float, float, float, float]:
    """World (xmin, ymin, xmax, ymax) of all frames' bev footprints plus ``margin`` metres."""
    c = _bev_corners(bev)
    pts = []
    for p in np.asarray(poses, dtype=float).reshape(-1, 3):
        T = world_from_ego(p)
        pts.append(c @ T[:2, :2].T + T[:2, 2])
    a = np.concatenate(pts)
    lo, hi = a.min(axis=0) - margin, a.max(axis=0) + margin
    return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])


def evaluation_region(poses, masks, bev: BevGrid, grid: PixelmapGrid) -> np.ndarray:
    """``(H, W)`` bool: scene cells some frame observes at ``poses`` - the cells the fusers'
    write rule covers (``data_spec/nemo.md``): the cell centre maps inside the bev grid
    (u in [-0.5, W - 0.5), v in [-0.5, H - 0.5)) onto a cell of the frame's mask (nearest)."""
    out = np.zeros((grid.height, grid.width), bool)
    pm_from_world = grid.pixelmap_from_world()
    ego_from_bev = bev.ego_from_bev()
    Hb, Wb = bev.rows, bev.cols
    src = np.array([[-0.5, -0.5, 1], [Wb - 0.5, -0.5, 1], [Wb - 0.5, Hb - 0.5, 1], [-0.5, Hb - 0.5, 1]]).T
    for p, m in zip(np.asarray(poses, dtype=float).reshape(-1, 3), masks):
        M = pm_from_world @ world_from_ego(p) @ ego_from_bev  # bev (u, v) -> scene (col, row)
        q = (M @ src)[:2]
        c0 = max(int(np.floor(q[0].min())) - 1, 0)
        c1 = min(int(np.ceil(q[0].max())) + 2, grid.width)
        r0 = max(int(np.floor(q[1].min())) - 1, 0)
        r1 = min(int(np.ceil(q[1].max())) + 2, grid.height)
        if c1 <= c0 or r1 <= r0:
            continue
        inv = np.linalg.inv(M)
        cc, rr = np.meshgrid(np.arange(c0, c1, dtype=float), np.arange(r0, r1, dtype=float))
        u = inv[0, 0] * cc + inv[0, 1] * rr + inv[0, 2]
        v = inv[1, 0] * cc + inv[1, 1] * rr + inv[1, 2]
        inside = (u >= -0.5) & (u < Wb - 0.5) & (v >= -0.5) & (v < Hb - 0.5)
        ui = np.clip(np.floor(u + 0.5).astype(np.int64), 0, Wb - 1)
        vi = np.clip(np.floor(v + 0.5).astype(np.int64), 0, Hb - 1)
        out[r0:r1, c0:c1] |= inside & np.asarray(m, dtype=bool)[vi, ui]
    return out


# --------------------------------------------------------------------------- scoring one scene
#: forward-distance bands of the single-frame breakdown (``range_bands``)
RANGE_BANDS = 5


def range_bands(bev: BevGrid, n: int = RANGE_BANDS) -> list[tuple[str, slice]]:
    """``n`` equal bands of forward distance over the bev grid, nearest first: ``[("0-6 m", rows), ...]``
    (row 0 is the farthest ahead, so the nearest band is the last rows)."""
    edges = np.round(np.linspace(0, bev.rows, n + 1)).astype(int)
    out = []
    for a, b in zip(edges[:-1], edges[1:]):
        lo, hi = bev.x_min + a * bev.resolution, bev.x_min + b * bev.resolution
        out.append((f"{lo:g}-{hi:g} m", slice(bev.rows - b, bev.rows - a)))
    return out


@dataclass
class SceneScore:
    clip_id: str
    frames: int
    cells: int  # evaluated scene cells
    # (table, level key, method) -> (intersection (3,), union (3,))
    counts: dict = field(default_factory=dict)
    maps: dict = field(default_factory=dict)  # (level key, method) -> scene labels (first and last level, when kept)
    gt: np.ndarray | None = None
    region: np.ndarray | None = None
    fusion_s: float = 0.0
    scoring_s: float = 0.0
    method_s: dict = field(default_factory=dict)  # method -> fusion seconds (step + read_ego + render)
    registration_s: float = 0.0  # refine_trajectory, once per level (not in fusion_s)
    registration: dict = field(default_factory=dict)  # level key -> refine_trajectory's statistics


@dataclass
class _SceneTruth:
    """What one scene is scored against: ego labels at the true poses, the scene grid's labels and region."""

    bounds: tuple
    gt_ego: np.ndarray  # (N, H, W) labels at the true poses
    gt_scene: np.ndarray  # (H, W) labels on the scene grid
    region: np.ndarray  # (H, W) the evaluated cells


def _scene_truth(preds: BevPredictions, ann: Annotation, style: RasterStyle) -> _SceneTruth:
    bev = preds.bev_grid
    bounds = scene_bounds(preds.poses, bev)
    grid = StreamFuser.scene_grid(bounds, bev.resolution)
    return _SceneTruth(bounds, to_index(bev_masks_batch(ann, preds.poses, bev, style)),
                       to_index(scene_masks(ann, grid, style)), evaluation_region(preds.poses, preds.mask, bev, grid))


def _score_frontend(out: SceneScore, preds: BevPredictions, gt_ego: np.ndarray) -> None:
    """The single-frame row (table 1), in all and by forward distance."""
    mask = preds.mask
    front = labels_from_probs(preds.probs, mask)
    out.counts[("ego", None, "frontend")] = counts_from_confusion(confusion(front, gt_ego, mask))
    for name, rows in range_bands(preds.bev_grid):
        out.counts[("range", name, "frontend")] = counts_from_confusion(
            confusion(front[:, rows], gt_ego[:, rows], mask[:, rows]))


def _fuse(fuser, probs_t: list, mask_t: list, poses, bev: BevGrid, bounds, prepared: list | None = None
          ) -> tuple[np.ndarray, np.ndarray]:
    """Fuse the frames in order at ``poses``: (each frame's ego labels right after its step, the final
    map's labels on the scene grid).  ``prepared``: the fuser's per-frame processing of each frame
    (``StreamFuser.prepare``), filled on the first call and reused by the next ones (other poses)."""
    n = len(probs_t)
    s = fuser.stream(bev)
    ego = np.zeros((n, bev.rows, bev.cols), np.uint8)
    for t in range(n):
        if prepared is not None and len(prepared) == t:
            prepared.append(s.prepare(probs_t[t], mask_t[t]))
        s.step(probs_t[t], poses[t], mask_t[t], None if prepared is None else prepared[t])
        ego[t] = labels_from_probs(s.read_ego(poses[t]).numpy())
    pm, seen = s.render(bounds, bev.resolution, return_mask=True)
    return ego, labels_from_probs(pm.numpy(), seen.numpy())


def _refine(out: SceneScore, preds: BevPredictions, measured, reg, key: str):
    """``refine_trajectory`` on the noisy poses (its statistics and time kept in ``out``)."""
    t1 = time.perf_counter()
    poses, stats = refine_trajectory(preds.probs, preds.mask, measured, preds.bev_grid, reg)
    out.registration[key] = stats
    out.registration_s += time.perf_counter() - t1
    return poses


def score_scene(preds: BevPredictions, ann: Annotation, fusers: dict, levels: list[float], seed: int,
                style: RasterStyle = RasterStyle(), keep_maps: bool = False, tick=None,
                register: dict | None = None, noise=None) -> SceneScore:
    """Fuse and score one scene for every (noise level, method); see ``bddmap.benchmark.run``'s docstring.

    ``fusers``: {method key: FuserBase}; ``register``: {method key: Registration} for the methods
    that fuse (and read their ego maps) at the poses of ``bddmap.nemo.register.refine_trajectory``
    run on the noisy poses (the same refined poses for every method of one level).
    ``tick()`` is called after each (level, method).  ``noise(poses, sigma, rng) -> poses``
    replaces :func:`pose_noise` (for analyses that put the noise on some components only).
    """
    t0 = time.perf_counter()
    truth = _scene_truth(preds, ann, style)
    out = SceneScore(preds.clip_id, len(preds), int(truth.region.sum()))
    _score_frontend(out, preds, truth.gt_ego)
    out.scoring_s += time.perf_counter() - t0
    n = len(preds)
    probs_t = [torch.from_numpy(np.ascontiguousarray(preds.probs[t], dtype=np.float32)) for t in range(n)]
    mask_t = [torch.from_numpy(np.ascontiguousarray(preds.mask[t])) for t in range(n)]
    prepared: dict = {}  # fuser -> its per-frame processing of the scene's frames, shared by every level
    for li, sigma in enumerate(levels):
        measured = (noise or pose_noise)(preds.poses, sigma, noise_rng(seed, preds.clip_id, sigma))
        key = level_key(sigma)
        refined: dict = {}  # Registration -> the refined trajectory, once per level
        for name, fuser in fusers.items():
            reg = (register or {}).get(name)
            if reg is not None and reg not in refined:
                refined[reg] = _refine(out, preds, measured, reg, key)
            t1 = time.perf_counter()
            ego, lab = _fuse(fuser, probs_t, mask_t, measured if reg is None else refined[reg], preds.bev_grid,
                             truth.bounds, prepared.setdefault(id(fuser), []))
            t2 = time.perf_counter()
            out.counts[("ego", key, name)] = counts_from_confusion(confusion(ego, truth.gt_ego, preds.mask))
            out.counts[("scene", key, name)] = counts_from_confusion(confusion(lab, truth.gt_scene, truth.region))
            if keep_maps and li in (0, len(levels) - 1):
                out.maps[(key, name)] = lab
            out.fusion_s += t2 - t1
            out.method_s[name] = out.method_s.get(name, 0.0) + (t2 - t1)
            out.scoring_s += time.perf_counter() - t2
            if tick is not None:
                tick()
    if keep_maps:
        out.gt, out.region = truth.gt_scene, truth.region
    return out
