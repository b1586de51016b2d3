"""Running a fuser over a scene: the map grown frame by frame on a tiled big map (inference).

:class:`StreamFuser` wraps any fuser (NeMO, Overwrite, Maxpool: a
:class:`~bddmap.nemo.fuser.FuserBase`) and a :class:`~bddmap.nemo.bigmap.TiledMap`;
each frame is one :func:`~bddmap.nemo.step.fuse_step`, the step training unrolls.
"""

from __future__ import annotations

import numpy as np
import torch

from ..core.geometry import BevGrid, PixelmapGrid
from .bigmap import TiledMap, bev_world_xy
from .step import fuse_step

__all__ = ["StreamFuser"]


def _tensor(x, dtype=None) -> torch.Tensor:
    return torch.as_tensor(x if torch.is_tensor(x) else np.asarray(x), dtype=dtype)


def _pose(pose) -> torch.Tensor:
    """(3,) float64 world_from_ego (x, y, yaw) from a tensor, array or sequence."""
    return torch.as_tensor(pose if torch.is_tensor(pose) else np.asarray(pose, dtype=float), dtype=torch.float64)


class StreamFuser:
    """Grow a scene map frame by frame with any fuser (NeMO, Overwrite, Maxpool).

    ``step(bev (K, Hb, Wb), pose (3,), mask (Hb, Wb) | None)`` fuses one frame;
    ``read_ego(pose) -> (C, Hb, Wb)`` reads the map in the bev grid (coarse
    matching) as class probabilities; ``render(bounds, resolution) -> (C, H, W)``
    gives the scene map on ``PixelmapGrid.covering(*bounds, resolution)``
    (north-up).  Unobserved cells are all-zero.  The fuser is put in eval mode
    and runs without autograd.

    With ``register`` (a :class:`~bddmap.nemo.register.Registration`) each
    frame's pose is first refined (:meth:`~bddmap.nemo.register.Registration.refine`)
    against a reference map grown beside the fuser's own: the range-weighted
    mean of the frames' bev inputs (class probabilities) at their refined poses
    (:meth:`~bddmap.nemo.register.Registration.reference_fuser`).  The reference does
    not depend on the fuser, so every fuser given the same frames writes them
    at the same refined poses.  ``pose`` is the pose the last frame was
    written with and ``registration`` what the search found.
    """

    def __init__(self, fuser, bev_grid: BevGrid = BevGrid(), resolution: float | None = None, tile: int = 64,
                 register=None):
        self.fuser = fuser.eval()
        self.bev_grid = bev_grid
        self.resolution = float(resolution or bev_grid.resolution)
        self.tile = int(tile)
        self.register = register
        self._reference = None
        if register is not None:
            register.check()
            if abs(self.resolution - bev_grid.resolution) > 1e-9:
                raise ValueError("registration needs the map at the bev grid's resolution")
            ref = register.reference_fuser(bev_grid, fuser.num_classes)
            self._reference = StreamFuser(ref, bev_grid, self.resolution, self.tile)
        self.reset()

    def reset(self) -> None:
        """Forget the map (start a new scene)."""
        self.map = TiledMap(self.fuser.state_channels + 1, self.resolution, self.tile)
        self.frames = 0
        self.pose = None
        self.registration = None
        if self._reference is not None:
            self._reference.reset()

    @torch.no_grad()
    def prepare(self, bev, mask=None) -> torch.Tensor:
        """The fuser's per-frame processing of ``bev`` (K, Hb, Wb) (NeMO: LSA), for :meth:`step`'s
        ``prepared``: it depends on the frame alone, so a frame fused at several poses needs it once."""
        x = _tensor(bev, torch.float32)[None]
        m = torch.ones(x.shape[0], *x.shape[2:], dtype=torch.bool) if mask is None else _tensor(mask).bool()[None]
        return self.fuser.prepare(x, m)

    @torch.no_grad()
    def step(self, bev, pose, mask=None, prepared=None) -> int:
        """Fuse one frame; returns the number of map cells written.  ``prepared``: :meth:`prepare` of this
        frame, when the caller keeps it."""
        x = _tensor(bev, torch.float32)[None]
        m = None if mask is None else _tensor(mask).bool()[None]
        p = _pose(pose)[None]
        if self._reference is not None and self.frames > 0:
            q, self.registration = self.register.refine(self._reference.read, x[0], None if m is None else m[0],
                                                        p[0].numpy(), self.bev_grid)
            p = torch.from_numpy(q)[None]
        res = fuse_step(self.fuser, self.map, x, m, p, self.bev_grid, prepared)
        if self._reference is not None:
            self._reference.step(x[0], p[0], None if m is None else m[0])
        self.frames += 1
        self.pose = p[0].numpy().copy()
        return int(res.covered.sum())

    @torch.no_grad()
    def read(self, world_xy: torch.Tensor):
        """The map at world points (H, W, 2): class probabilities (C, H, W) (zeros where unobserved)
        and the observed mask (H, W)."""
        got = self.map.read(world_xy)[None]
        S = self.fuser.state_channels
        obs = got[:, S]
        state = got[:, :S] / obs.clamp_min(1e-6)[:, None]
        return self.fuser.decode(state, obs)[0], obs[0] > 0.5

    def read_ego(self, pose, return_mask: bool = False):
        """Class probabilities (C, Hb, Wb) of the map seen from ``pose``; zeros where unobserved."""
        p = _pose(pose)
        probs, obs = self.read(bev_world_xy(p, self.bev_grid))
        return (probs, obs) if return_mask else probs

    @staticmethod
    def scene_grid(bounds, resolution: float) -> PixelmapGrid:
        """The north-up grid of :meth:`render`: ``PixelmapGrid.covering(xmin, ymin, xmax, ymax, resolution)``."""
        return PixelmapGrid.covering(*[float(b) for b in bounds], resolution)

    def render(self, bounds=None, resolution: float | None = None, return_mask: bool = False, strip: int = 512):
        """Scene map (C, H, W) over world ``bounds`` (xmin, ymin, xmax, ymax); default: everything allocated."""
        r = float(resolution or self.resolution)
        if bounds is None:
            e = self.map.cell_extent()
            if e is None:
                raise ValueError("render: nothing written yet")
            rr = self.resolution
            bounds = (e[2] * rr, -(e[1] + 1) * rr, (e[3] + 1) * rr, -e[0] * rr)
        g = self.scene_grid(bounds, r)
        out = torch.zeros(self.fuser.num_classes, g.height, g.width)
        seen = torch.zeros(g.height, g.width, dtype=torch.bool)
        cols = torch.arange(g.width, dtype=torch.float64)
        for r0 in range(0, g.height, strip):
            rows = torch.arange(r0, min(r0 + strip, g.height), dtype=torch.float64)
            xy = torch.stack(torch.meshgrid(g.x0 + cols * r, g.y0 - rows * r, indexing="xy"), -1)
            p, o = self.read(xy)
            out[:, r0 : r0 + len(rows)] = p
            seen[r0 : r0 + len(rows)] = o
        return (out, seen) if return_mask else out
