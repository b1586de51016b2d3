"""Non-learned fusers of the paper's benchmark, with NeMO's fuser interface.

Both store class probabilities (state = the K = 4 input channels) on the map
cells and fuse in the world frame: each frame is inverse-warped onto the map
cells it covers (``bddmap.nemo.bigmap.warp_to_window``), then

* :class:`Overwrite`: the newest observation wins where observed
  (``state = cur`` on covered cells);
* :class:`Maxpool`: the element-wise maximum over time of the class
  probabilities where observed (``state = max(hist, cur)`` on cells seen
  before, ``cur`` on cells seen for the first time).

So ``Overwrite().stream(grid)``, ``Maxpool().stream(grid)`` and
``NeMO(cfg).stream(grid)`` are interchangeable :class:`StreamFuser` objects,
and ``forward_clip`` works for all three.  Inputs must be probabilities
(or any score where "larger = more of that class").
"""

from __future__ import annotations

import torch

from .model import FuserBase

__all__ = ["Maxpool", "Overwrite"]


class Overwrite(FuserBase):
    """Newest observation wins where observed."""

    def __init__(self, num_classes: int = 4, map_resolution: float | None = None):
        super().__init__()
        self.state_channels = self.num_classes = num_classes
        self.map_resolution = map_resolution

    def combine(self, hist, hist_obs, cur, cur_mask):
        return torch.where(cur_mask[:, None], cur, hist)


class Maxpool(FuserBase):
    """Element-wise max over time of the class probabilities where observed."""

    def __init__(self, num_classes: int = 4, map_resolution: float | None = None):
        super().__init__()
        self.state_channels = self.num_classes = num_classes
        self.map_resolution = map_resolution

    def combine(self, hist, hist_obs, cur, cur_mask):
        seen = (hist_obs > 0.5)[:, None]
        fused = torch.where(seen, torch.maximum(hist, cur), cur)
        return torch.where(cur_mask[:, None], fused, hist)
