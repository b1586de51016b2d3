"""NeMO: neural map growing over a big feature map (paper section 3, appendix A.1).

Tensor-level API (tensor layouts and frames: ``data_spec/nemo.md``):

* ``NeMO(preset("cpu"))`` - the model; ``model.forward_clip(bev_seq, poses,
  model.plane_for(poses, bev_grid), bev_grid, masks)`` -> ``ClipOutput``;
  ``model.loss(out, target)``.
* ``Overwrite()``, ``Maxpool()`` - baselines with the same interface.
* ``fuser.stream(bev_grid)`` -> ``StreamFuser``: ``reset()``, ``step(bev, pose,
  mask)``, ``read_ego(pose)``, ``render(bounds, resolution)``.
* ``save_checkpoint`` / ``load_checkpoint`` / ``load_into``.
"""

from .baselines import Maxpool, Overwrite
from .bigmap import ClipPlane, PlaneSpec, TiledMap
from .checkpoint import load_checkpoint, load_into, save_checkpoint
from .config import ABLATIONS, PRESETS, NemoConfig, ablation, preset
from .model import ClipOutput, FuserBase, NeMO, StreamFuser, clip_loss, fuse_step, unroll_clip

__all__ = [
    "ABLATIONS",
    "PRESETS",
    "ClipOutput",
    "ClipPlane",
    "FuserBase",
    "Maxpool",
    "NeMO",
    "NemoConfig",
    "Overwrite",
    "PlaneSpec",
    "StreamFuser",
    "TiledMap",
    "ablation",
    "clip_loss",
    "fuse_step",
    "load_checkpoint",
    "load_into",
    "preset",
    "save_checkpoint",
    "unroll_clip",
]
