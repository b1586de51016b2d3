"""HomoGridFusion: one recurrent fusion network shared by every grid cell (paper 3.2, A.1).

Structure (appendix A.1):
    per frame of the sequence: conv3x3 -> ReLU -> maxpool3x3/s1/p1
                               conv3x3 -> ReLU -> maxpool3x3/s1/p1
                               conv3x3 -> BatchNorm -> ReLU          (paper: 64/128/256 channels)
    per cell (cells are the batch, (N, S, C)):
        block 1: BiLSTM over the sequence -> MLP at every step -> ReLU
        block 2: BiLSTM -> final state of each direction (each has read the
                 whole sequence) -> MLP -> ``num_classes`` logits (many-to-one)

Block 2 summarises with both directions' final states rather than the
outputs at the last step: at the last step the backward direction has only
read that step (from a zero state), so its hidden-to-hidden weights would
never learn.

Ablations (config ``conv_mode``): ``"conv1d"`` replaces the three 3x3
convolutions by 1x1 ones (no maxpool: nothing spatial), ``"none"`` feeds the
per-cell inputs straight to the LSTMs.

Convention:
    ``forward(seq (B, S, C_in, H, W), cells (B, H, W) bool | None)`` returns
    the fused logits ``(B, num_classes, H, W)`` of the sequence (many-to-one).
    Cells outside ``cells`` skip the LSTMs and return zeros (the spatial
    convolutions still see them).  The grid may be any cell grid (map cells or
    bev cells); ``halo`` is the
    receptive-field radius of the spatial part (cells), which callers add
    around a window so that a cell's output never depends on the window edge.

How NeMO uses it (see ``bddmap.nemo.model``): the sequence is ``[hist, cur]``
(S = 2), each ``C_in = num_classes + 1`` channels: the class evidence and an
observed flag.
"""

from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from .config import NemoConfig

__all__ = ["GaussianSmoother", "HomoGridFusion", "MaxPool3x3", "bilstm_unrolled"]

#: the faster CPU kernels (:func:`bilstm_unrolled` in training, channels-last convolutions always); False
#: restores ``nn.LSTM`` and contiguous convolutions, for ``scripts/bench_nemo.py``'s side-by-side timing
FAST_TRAINING = True


class GaussianSmoother(nn.Module):
    """Mask-normalised Gaussian blur (appendix A.1: kernel 7, sigma 5).

    ``forward(x (B, K, H, W), mask (B, H, W) bool | None) -> (B, K, H, W)``:
    ``blur(x * m) / blur(m)`` on valid cells, zeros elsewhere, so the edge of the
    field of view does not fade towards zero.
    """

    def __init__(self, kernel: int = 7, sigma: float = 5.0):
        super().__init__()
        r = torch.arange(kernel, dtype=torch.float64) - kernel // 2
        g = torch.exp(-(r**2) / (2 * sigma**2))
        g = g / g.sum()
        self.register_buffer("weight", (g[:, None] * g[None, :]).float()[None, None], persistent=False)
        self.kernel = kernel

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        B, K, H, W = x.shape
        m = torch.ones(B, 1, H, W, dtype=x.dtype, device=x.device) if mask is None else mask[:, None].to(x.dtype)
        w = self.weight.to(x.dtype)
        num = F.conv2d((x * m).reshape(B * K, 1, H, W), w, padding=self.kernel // 2).reshape(B, K, H, W)
        den = F.conv2d(m, w, padding=self.kernel // 2)
        return torch.where(m > 0, num / den.clamp_min(1e-6), torch.zeros_like(num))


class MaxPool3x3(nn.Module):
    """``nn.MaxPool2d(3, stride=1, padding=1)`` with a fast inference path.

    Without autograd it takes the maximum of shifted views, in place (about
    10x faster than ``max_pool2d`` on contiguous CPU tensors, and no slower on
    channels-last ones; identical values); with autograd it calls
    ``F.max_pool2d``, whose backward is the faster one.
    """

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() and x.requires_grad:
            return F.max_pool2d(x, 3, 1, 1)
        # separable, in place: each cell takes the larger of itself and its neighbours that exist
        # (the padding of max_pool2d never wins), first along rows, then along columns
        h = x.clone()
        torch.maximum(h[..., :, 1:], x[..., :, :-1], out=h[..., :, 1:])
        torch.maximum(h[..., :, :-1], x[..., :, 1:], out=h[..., :, :-1])
        out = h.clone()
        torch.maximum(out[..., 1:, :], h[..., :-1, :], out=out[..., 1:, :])
        torch.maximum(out[..., :-1, :], h[..., 1:, :], out=out[..., :-1, :])
        return out


def bilstm_unrolled(lstm: nn.LSTM, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``lstm(x)`` of a one-layer, bidirectional, batch-first ``nn.LSTM``, written out step by step
    from its own weights: ``(y (N, S, 2 hidden), h_n (2, N, hidden))``, the same values to float
    rounding.

    Training uses it: on CPU the backward of ``nn.LSTM``'s oneDNN kernel is about twice as slow
    as this graph of matrix products for the short sequences and many cells of the fusion
    (``scripts/bench_nemo.py --train-only``); inference, and training on a GPU, keep ``nn.LSTM``
    (its forward is the faster; cuDNN's kernels are another matter).
    Zero initial states, so the first step of each direction skips the recurrent product.
    """
    if lstm.num_layers != 1 or not lstm.bidirectional or not lstm.batch_first or not lstm.bias or lstm.proj_size:
        raise ValueError("bilstm_unrolled: a one-layer, bidirectional, batch-first LSTM with biases")
    ys, last = [], []
    for sfx, backwards in (("", False), ("_reverse", True)):
        b = getattr(lstm, "bias_ih_l0" + sfx) + getattr(lstm, "bias_hh_l0" + sfx)
        gx = F.linear(x, getattr(lstm, "weight_ih_l0" + sfx), b).unbind(1)  # S x (N, 4H); unbind's backward is one stack
        w_hh = getattr(lstm, "weight_hh_l0" + sfx)
        h = c = None
        out = [None] * len(gx)
        for t in (reversed(range(len(gx))) if backwards else range(len(gx))):
            g = gx[t] if h is None else gx[t] + F.linear(h, w_hh)
            i, f, gg, o = g.chunk(4, 1)  # PyTorch's gate order
            ig = torch.sigmoid(i) * torch.tanh(gg)
            c = ig if c is None else torch.sigmoid(f) * c + ig
            h = torch.sigmoid(o) * torch.tanh(c)
            out[t] = h
        ys.append(torch.stack(out, 1))
        last.append(h)
    return torch.cat(ys, 2), torch.stack(last, 0)


class _BiLSTMBlock(nn.Module):
    """Bidirectional LSTM followed by an MLP.

    ``summary=False``: per step, (N, S, in) -> (N, S, out).
    ``summary=True``: on the final states of both directions, (N, S, in) -> (N, out).
    With autograd on, on CPU, the LSTM runs as :func:`bilstm_unrolled` (same weights, faster backward).
    """

    def __init__(self, n_in: int, hidden: int, mlp_hidden: int, n_out: int, summary: bool = False):
        super().__init__()
        self.summary = summary
        self.lstm = nn.LSTM(n_in, hidden, batch_first=True, bidirectional=True)
        self.mlp = nn.Sequential(nn.Linear(2 * hidden, mlp_hidden), nn.ReLU(), nn.Linear(mlp_hidden, n_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if torch.is_grad_enabled() and FAST_TRAINING and x.device.type == "cpu":
            y, h_n = bilstm_unrolled(self.lstm, x)
        else:
            y, (h_n, _) = self.lstm(x)
        if self.summary:  # h_n: (2, N, hidden) = forward after the last step, backward after the first
            return self.mlp(torch.cat([h_n[0], h_n[1]], dim=-1))
        return self.mlp(y)


class HomoGridFusion(nn.Module):
    """Per-cell temporal fusion with shared weights; see the module docstring.

    Example:
        >>> from bddmap.nemo.config import preset
        >>> f = HomoGridFusion(preset("cpu"))
        >>> f(torch.zeros(1, 2, 5, 8, 8)).shape
        torch.Size([1, 4, 8, 8])
    """

    def __init__(self, cfg: NemoConfig):
        super().__init__()
        self.cfg = cfg
        c_in = cfg.num_classes + 1  # class evidence + observed flag
        c1, c2, c3 = cfg.conv_channels
        if cfg.conv_mode == "conv2d":
            self.convs = nn.Sequential(
                nn.Conv2d(c_in, c1, 3, padding=1), nn.ReLU(), MaxPool3x3(),
                nn.Conv2d(c1, c2, 3, padding=1), nn.ReLU(), MaxPool3x3(),
                nn.Conv2d(c2, c3, 3, padding=1), nn.BatchNorm2d(c3), nn.ReLU(),
            )  # fmt: skip
            self.halo, n_feat = 5, c3
        elif cfg.conv_mode == "conv1d":
            self.convs = nn.Sequential(
                nn.Conv2d(c_in, c1, 1), nn.ReLU(), nn.Conv2d(c1, c2, 1), nn.ReLU(),
                nn.Conv2d(c2, c3, 1), nn.BatchNorm2d(c3), nn.ReLU(),
            )  # fmt: skip
            self.halo, n_feat = 0, c3
        else:
            self.convs = None
            self.halo, n_feat = 0, c_in
        self.block1 = _BiLSTMBlock(n_feat, cfg.lstm_hidden, cfg.mlp_hidden, cfg.block_channels)
        n_out = cfg.num_classes + (1 if cfg.prior == "gated" else 0)  # + the gate of NeMO's prior
        self.block2 = _BiLSTMBlock(cfg.block_channels, cfg.lstm_hidden, cfg.mlp_hidden, n_out, summary=True)

    @property
    def conv_channels(self) -> list[int]:
        """Output channels of the conv layers (empty for ``conv_mode="none"``)."""
        return [] if self.convs is None else [m.out_channels for m in self.convs if isinstance(m, nn.Conv2d)]

    def forward(self, seq: torch.Tensor, cells: torch.Tensor | None = None) -> torch.Tensor:
        B, S, C, H, W = seq.shape
        x = seq.reshape(B * S, C, H, W)
        if self.convs is not None:  # channels-last: on CPU a training step of the convolutions is 2x faster
            x = self.convs(x.contiguous(memory_format=torch.channels_last) if FAST_TRAINING else x)
        Cf = x.shape[1]
        x = x.reshape(B, S, Cf, H, W).permute(0, 3, 4, 1, 2).reshape(B * H * W, S, Cf)  # cells are the batch
        if cells is None:
            y = self._per_cell(x)  # (B*H*W, nc)
        else:
            idx = cells.reshape(-1).nonzero().squeeze(1)
            ys = self._per_cell(x.index_select(0, idx))  # (n, nc)
            y = torch.zeros(B * H * W, ys.shape[-1], dtype=ys.dtype, device=ys.device).index_copy(0, idx, ys)
        return y.reshape(B, H, W, -1).permute(0, 3, 1, 2)

    #: cells per chunk of the per-cell network without autograd: the BiLSTMs' gates and states of a
    #: chunk stay in the CPU's cache (on 2 threads 1.5x faster than all 40 k cells of a frame at once)
    CELL_CHUNK = 8192

    def _per_cell(self, x: torch.Tensor) -> torch.Tensor:
        """The two BiLSTM blocks on cells (N, S, C) -> (N, n_out); on the CPU in chunks of
        :attr:`CELL_CHUNK` cells when nothing needs gradients (every cell is independent: the same values)."""
        if torch.is_grad_enabled() or x.device.type != "cpu" or x.shape[0] <= self.CELL_CHUNK:
            return self.block2(torch.relu(self.block1(x)))
        return torch.cat([self.block2(torch.relu(self.block1(c))) for c in x.split(self.CELL_CHUNK)])

    def extra_repr(self) -> str:
        return f"halo={self.halo}, conv_mode={self.cfg.conv_mode!r}"

