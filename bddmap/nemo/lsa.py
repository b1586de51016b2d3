"""Fine spatial matching: local spatial attention (LSA, paper section 3.1).

For every bev cell ``G`` a query made from the positional encoding of the
cell's bev position attends to the ``k x k`` neighbourhood of the current
features around ``G``:  ``F_bar[G] = CA(Q(pos_G), F_localkernel[G])``.

Convention:
    Input and output are bev feature maps (B, K, H, W) in the bev grid
    (``BevGrid``: row 0 farthest ahead, column 0 farthest left).  The
    positional encoding uses the normalised cell position ``(v / (H - 1),
    u / (W - 1))`` in [0, 1]^2, so the same weights serve any grid size.

Per head (``d = lsa_dim / heads`` channels):
    q_G      = W_q PE(G)                               (query, position only)
    k_G,o    = W_k F[G + o] + R_k[o]                    o in the k x k offsets
    v_G,o    = W_v F[G + o] + R_v[o]                    (R: learned relative-position embeddings)
    a_G,o    = softmax_o(q_G . k_G,o / sqrt(d))
    F_bar[G] = W_o sum_o a_G,o v_G,o   (+ F[G] with ``residual``)

Neighbours outside the grid are zero features (``F.unfold`` zero padding)
but still carry their relative position.  All cells are computed at once with
batched tensor products (no Python loop over cells): ``W_k``/``W_v`` are 1x1
convolutions, and the neighbourhood is read as ``k x k`` shifted views of the
zero-padded projections, so no tensor ``k x k`` times the features' size is
built (faster than ``F.unfold``; the same values, :meth:`LocalSpatialAttention.forward_unfold`).
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["LocalSpatialAttention", "sine_encoding"]


def sine_encoding(h: int, w: int, dim: int, device=None, dtype=torch.float32) -> torch.Tensor:
    """(dim, h, w) sinusoidal encoding of normalised (row, col) positions; half the channels each."""
    if dim % 4:
        raise ValueError("sine encoding dim must be a multiple of 4")
    n = dim // 4
    freqs = (2.0 ** torch.arange(n, dtype=torch.float64)) * math.pi  # 1/2 .. 2^(n-1) periods over the grid
    ys = torch.linspace(0.0, 1.0, h, dtype=torch.float64) if h > 1 else torch.zeros(1, dtype=torch.float64)
    xs = torch.linspace(0.0, 1.0, w, dtype=torch.float64) if w > 1 else torch.zeros(1, dtype=torch.float64)
    ay = ys[:, None] * freqs[None]  # (h, n)
    ax = xs[:, None] * freqs[None]  # (w, n)
    ey = torch.cat([ay.sin(), ay.cos()], 1).T[:, :, None].expand(2 * n, h, w)
    ex = torch.cat([ax.sin(), ax.cos()], 1).T[:, None, :].expand(2 * n, h, w)
    return torch.cat([ey, ex], 0).to(device=device, dtype=dtype)


class LocalSpatialAttention(nn.Module):
    """Per-cell cross-attention from a positional query to the k x k neighbourhood.

    Args:
        channels: K, input and output channels.
        dim: attention width (all heads together).
        heads: number of heads.
        kernel: k (odd).
        pos: ``"sine"`` (fixed sinusoids, projected) or ``"learned"`` (row and
            column tables of ``max_grid`` entries, resampled to the grid size).
        residual: add the input to the output.

    Shapes: ``forward(x (B, K, H, W)) -> (B, K, H, W)``.

    Example:
        >>> lsa = LocalSpatialAttention(4, dim=8, heads=2, kernel=3)
        >>> lsa(torch.zeros(2, 4, 10, 12)).shape
        torch.Size([2, 4, 10, 12])
    """

    def __init__(self, channels: int, dim: int = 16, heads: int = 2, kernel: int = 3, pos: str = "sine",
                 residual: bool = True, pe_dim: int = 32, max_grid: int = 64):
        super().__init__()
        if kernel % 2 != 1 or dim % heads:
            raise ValueError("LSA: kernel must be odd and dim a multiple of heads")
        self.channels, self.dim, self.heads, self.kernel = channels, dim, heads, kernel
        self.pos, self.residual, self.pe_dim = pos, residual, pe_dim
        if pos == "sine":
            self.q_proj = nn.Sequential(nn.Linear(pe_dim, dim), nn.ReLU(), nn.Linear(dim, dim))
        elif pos == "learned":
            self.row_embed = nn.Parameter(torch.randn(dim, max_grid) * 0.1)
            self.col_embed = nn.Parameter(torch.randn(dim, max_grid) * 0.1)
            self.q_proj = nn.Linear(dim, dim)
        else:
            raise ValueError(f"LSA: unknown positional encoding {pos!r}")
        self.k_proj = nn.Conv2d(channels, dim, 1)
        self.v_proj = nn.Conv2d(channels, dim, 1)
        self.rel_k = nn.Parameter(torch.randn(dim, kernel * kernel) * 0.1)
        self.rel_v = nn.Parameter(torch.randn(dim, kernel * kernel) * 0.1)
        self.out_proj = nn.Conv2d(dim, channels, 1)
        self._pe_cache: dict = {}

    def _query(self, h: int, w: int, device, dtype) -> torch.Tensor:
        """(dim, h*w) queries of the grid cells."""
        if self.pos == "sine":
            key = (h, w, str(device), dtype)
            pe = self._pe_cache.get(key)
            if pe is None:
                pe = self._pe_cache[key] = sine_encoding(h, w, self.pe_dim, device, dtype).reshape(self.pe_dim, h * w)
            return self.q_proj(pe.T).T
        # learned: resample the tables to the grid (linear), then add row + column
        r = F.interpolate(self.row_embed[None], size=h, mode="linear", align_corners=True)[0]  # (dim, h)
        c = F.interpolate(self.col_embed[None], size=w, mode="linear", align_corners=True)[0]  # (dim, w)
        e = (r[:, :, None] + c[:, None, :]).reshape(self.dim, h * w)
        return self.q_proj(e.T).T

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        B, K, H, W = x.shape
        k, nh, d = self.kernel, self.heads, self.dim // self.heads
        pad = k // 2
        q = self._query(H, W, x.device, x.dtype).view(1, nh, d, H, W) / math.sqrt(d)
        # projected features padded with zeros (neighbours outside the grid), read at the k x k offsets
        # as shifted views: nothing k x k times larger than the features is materialised
        kp = F.pad(self.k_proj(x), (pad, pad, pad, pad)).view(B, nh, d, H + 2 * pad, W + 2 * pad)
        vp = F.pad(self.v_proj(x), (pad, pad, pad, pad)).view(B, nh, d, H + 2 * pad, W + 2 * pad)
        offsets = [divmod(o, k) for o in range(k * k)]  # (dy, dx) in F.unfold's order of the kernel
        q_rel = torch.einsum("bhdyx,hdo->bhoyx", q, self.rel_k.view(nh, d, k * k))  # q . R_k[o]
        logits = torch.stack([(q * kp[..., dy : dy + H, dx : dx + W]).sum(2) for dy, dx in offsets], 2) + q_rel
        att = torch.softmax(logits, dim=2)  # (B, nh, k2, H, W)
        out = torch.einsum("bhoyx,hdo->bhdyx", att, self.rel_v.view(nh, d, k * k))  # sum_o a_o R_v[o]
        for o, (dy, dx) in enumerate(offsets):
            out = out + att[:, :, o : o + 1] * vp[..., dy : dy + H, dx : dx + W]
        out = self.out_proj(out.reshape(B, self.dim, H, W))
        return x + out if self.residual else out

    def forward_unfold(self, x: torch.Tensor) -> torch.Tensor:
        """:meth:`forward` as the module docstring's formulas read, the neighbourhood materialised with
        ``F.unfold`` (the reference, for tests and ``scripts/bench_nemo.py``; the same values)."""
        B, K, H, W = x.shape
        k2, nh, d = self.kernel * self.kernel, self.heads, self.dim // self.heads
        pad = self.kernel // 2
        keys = F.unfold(self.k_proj(x), self.kernel, padding=pad).view(B, self.dim, k2, H * W)
        vals = F.unfold(self.v_proj(x), self.kernel, padding=pad).view(B, self.dim, k2, H * W)
        keys = (keys + self.rel_k[None, :, :, None]).view(B, nh, d, k2, H * W)
        vals = (vals + self.rel_v[None, :, :, None]).view(B, nh, d, k2, H * W)
        q = self._query(H, W, x.device, x.dtype).view(1, nh, d, 1, H * W)
        att = torch.softmax((q * keys).sum(2) / math.sqrt(d), dim=2)  # (B, nh, k2, HW)
        out = self.out_proj((att[:, :, None] * vals).sum(3).reshape(B, self.dim, H, W))
        return x + out if self.residual else out
