"""One fusion step on a big map, the same in training and in inference, and its unroll over a clip.

A *fuser* (NeMO, or a baseline of ``bddmap.nemo.baselines``; the interface is
:class:`~bddmap.nemo.fuser.FuserBase`) keeps a state of ``S`` channels per map
cell plus an observed flag; the big map stores ``S + 1`` channels
``[state, observed]``.  At time t, with bev input ``F_t`` (K channels), its
visibility mask ``M_t`` and pose ``E_t`` (:func:`fuse_step`):

1. ``cur = fuser.prepare(F_t, M_t)``: the fuser's per-frame processing in the
   bev grid (NeMO: smoothing and LSA, the fine matching).
2. ``fuser.frame == "world"`` (default): take the window of map cells covering
   the frame's footprint (plus the fusion's receptive-field ``halo``); warp
   ``cur`` onto those cells by inverse warp (map cell centre -> ego -> bev,
   bilinear) giving ``cur_w`` and the covered mask ``C_t``; ``hist`` = the
   window's stored state (exact cell values: no resampling of the state).
   ``"ego"`` (the paper's inference text): ``hist`` = coarse matching, the map
   read bilinearly at ``world_from_ego(E_t) @ bev cells`` (normalised by the
   read observed weight), the fuser combines on the bev cells and the result is
   inverse-warped back to the map.  Each visit then resamples the state twice,
   which blurs thin lines over a long stream; hence "world" is the default.
3. ``fused = fuser.combine(hist, hist_obs, cur, C_t)``.
4. Write ``[fused, 1]`` to the cells in ``C_t``; other cells keep their value.

Training (:func:`unroll_clip`) runs exactly this step T times (T = 4 in the
paper) on a :class:`~bddmap.nemo.bigmap.ClipPlane`, a fixed plane of the same
global grid, with gradients through every read and write (backpropagation
through the T steps).  The stream (:class:`~bddmap.nemo.stream.StreamFuser`)
runs it frame after frame on a :class:`~bddmap.nemo.bigmap.TiledMap`.  With the
fuser in eval mode the two give the same map on every cell the plane holds (tested).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ..core.geometry import BevGrid
from .bigmap import ClipPlane, PlaneSpec, TiledMap, bev_world_xy, warp_to_window, world_from_bev

__all__ = ["ClipOutput", "StepResult", "fuse_step", "unroll_clip"]


@dataclass
class StepResult:
    origin: torch.Tensor  # (B, 2) window origin (row0, col0)
    state: torch.Tensor  # (B, S, h, w) new state of the covered cells (garbage elsewhere)
    covered: torch.Tensor  # (B, h, w) bool cells written


def _read(map_, world_xy: torch.Tensor) -> torch.Tensor:
    if isinstance(map_, TiledMap):
        return map_.read(world_xy[0])[None]
    return map_.read(world_xy)


def fuse_step(fuser, map_, bev: torch.Tensor, mask: torch.Tensor | None, poses, bev_grid: BevGrid,
              prepared: torch.Tensor | None = None) -> StepResult:
    """One fusion step (module docstring) of ``fuser`` (a ``FuserBase``) on a map (``TiledMap``: B = 1, or
    ``ClipPlane``).

    Args:
        bev: (B, K, Hb, Wb) frame features in ``bev_grid``; mask: (B, Hb, Wb) bool or None.
        poses: (B, 3) world_from_ego (x, y, yaw).
        prepared: ``fuser.prepare(bev, mask)`` when the caller already has it (it depends on the frame
            alone, not on the pose or the map: the benchmark fuses each frame at several poses).
    """
    B, K, Hb, Wb = bev.shape
    if (Hb, Wb) != (bev_grid.rows, bev_grid.cols):
        raise ValueError(f"bev features are {Hb}x{Wb} but the bev grid is {bev_grid.rows}x{bev_grid.cols}")
    if mask is None:
        mask = torch.ones(B, Hb, Wb, dtype=torch.bool, device=bev.device)
    mask = mask.bool()
    S, r = fuser.state_channels, map_.resolution
    wfb = world_from_bev(poses, bev_grid).reshape(B, 3, 3)
    cur = fuser.prepare(bev, mask) if prepared is None else prepared
    if fuser.frame == "world":
        win = map_.window(wfb, (Hb, Wb), fuser.halo)
        h, w = win.hw
        cur_w, cov = warp_to_window(cur, mask, wfb, win.origin, h, w, r)
        state = fuser.combine(win.data[:, :S], win.data[:, S], cur_w, cov)
    else:
        got = _read(map_, bev_world_xy(torch.as_tensor(poses, dtype=torch.float64).reshape(B, 3), bev_grid))
        obs = got[:, S]
        hist = torch.where(obs[:, None] > 1e-6, got[:, :S] / obs.clamp_min(1e-6)[:, None], torch.zeros_like(got[:, :S]))
        fused = fuser.combine(hist, obs, cur, mask)
        win = map_.window(wfb, (Hb, Wb), 0)
        h, w = win.hw
        state, cov = warp_to_window(fused, mask, wfb, win.origin, h, w, r)
    new = torch.cat([state, torch.ones_like(state[:, :1])], dim=1)
    map_.commit(win, new, cov)
    return StepResult(win.origin, state, cov)


# --------------------------------------------------------------------------- training
@dataclass
class ClipOutput:
    """Result of :func:`unroll_clip`, all in the clip planes (B, ..., Hp, Wp).

    logits: (B, S, Hp, Wp) final state (NeMO: class logits; baselines: probabilities).
    observed: (B, Hp, Wp) bool, cells observed by any frame (many-to-one loss mask).
    step_logits: (B, T, S, Hp, Wp) state after each step, or None (``keep_steps=False``).
    step_masks: (B, T, Hp, Wp) bool, cells written at each step (many-to-many loss masks).
    """

    logits: torch.Tensor
    observed: torch.Tensor
    step_logits: torch.Tensor | None
    step_masks: torch.Tensor


def unroll_clip(fuser, bev_seq, poses, plane: PlaneSpec, bev_grid: BevGrid = BevGrid(), masks=None,
                keep_steps: bool = False) -> ClipOutput:
    """Run the fusion step of ``fuser`` (a ``FuserBase``) over T frames of B clips on clip planes (differentiable).

    Args:
        bev_seq: (B, T, K, Hb, Wb) per-frame bev features (probabilities by default).
        poses: (B, T, 3) world_from_ego (x, y, yaw), world metres (float64 preferred).
        plane: the planes (``fuser.plane_for(poses, bev_grid)``); ``plane.resolution`` is the map resolution.
        masks: (B, T, Hb, Wb) bool bev visibility, or None (all visible).
    """
    bev_seq = torch.as_tensor(bev_seq, dtype=torch.float32)
    poses = torch.as_tensor(poses, dtype=torch.float64)
    B, T = bev_seq.shape[:2]
    if poses.shape != (B, T, 3):
        raise ValueError(f"poses must be (B, T, 3) = ({B}, {T}, 3), got {tuple(poses.shape)}")
    if plane.batch != B:
        raise ValueError(f"plane spec has {plane.batch} planes for {B} clips")
    S = fuser.state_channels
    cp = ClipPlane(plane, S + 1, device=bev_seq.device)
    steps, step_masks = [], []
    for t in range(T):
        m = None if masks is None else torch.as_tensor(masks[:, t]).bool()
        res = fuse_step(fuser, cp, bev_seq[:, t], m, poses[:, t], bev_grid)
        step_masks.append(res.covered)
        if keep_steps:
            steps.append(cp.data[:, :S])
    sm = torch.stack(step_masks, 1)
    return ClipOutput(cp.data[:, :S], cp.data[:, S] > 0.5, torch.stack(steps, 1) if keep_steps else None, sm)
