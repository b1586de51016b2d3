"""Road centrelines: chains of straight lines and circular arcs, evaluated exactly.

Convention:
    World metres (the synthetic world's own ENU frame).  A path is parametrised by
    arc length ``s`` (m) from its start; ``heading`` is CCW from east (rad);
    ``curvature`` is signed (1/m, positive = turning left).  A lateral offset ``d``
    is measured to the left of the direction of travel.  Outside [0, length] the
    path continues as straight lines (tangent extrapolation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Segment:
    length: float  # m
    curvature: float = 0.0  # 1/m, 0 for a straight line


@dataclass(frozen=True)
class Path:
    x0: float
    y0: float
    heading0: float
    segments: tuple[Segment, ...]

    # ----------------------------------------------------------------- structure
    @property
    def length(self) -> float:
        return float(sum(s.length for s in self.segments))

    def _starts(self):
        """Per segment: start s, x, y, heading."""
        s, x, y, th = 0.0, self.x0, self.y0, self.heading0
        out = []
        for seg in self.segments:
            out.append((s, x, y, th))
            L, k = seg.length, seg.curvature
            if abs(k) < 1e-12:
                x, y = x + L * np.cos(th), y + L * np.sin(th)
            else:
                th1 = th + k * L
                x, y = x + (np.sin(th1) - np.sin(th)) / k, y - (np.cos(th1) - np.cos(th)) / k
                th = th1
            s += L
        out.append((s, x, y, th))
        return out

    # ----------------------------------------------------------------- evaluation
    def eval(self, s):
        """Position and direction at arc length(s) ``s``: (x, y, heading, curvature) arrays."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        starts = self._starts()
        s0 = np.array([a[0] for a in starts])
        idx = np.clip(np.searchsorted(s0, s, side="right") - 1, 0, len(self.segments) - 1)
        x = np.empty_like(s)
        y = np.empty_like(s)
        th = np.empty_like(s)
        kap = np.zeros_like(s)
        last = len(self.segments) - 1
        for i, seg in enumerate(self.segments):
            m = idx == i
            if not m.any():
                continue
            sa, xa, ya, tha = starts[i]
            u = s[m] - sa
            k = seg.curvature
            # extrapolate straight before the first and after the last segment
            before = (u < 0) if i == 0 else np.zeros(u.shape, bool)
            after = (u > seg.length) if i == last else np.zeros(u.shape, bool)
            if abs(k) < 1e-12:
                xs, ys, ts, ks = xa + u * np.cos(tha), ya + u * np.sin(tha), np.full_like(u, tha), np.zeros_like(u)
            else:
                uc = np.clip(u, 0.0, seg.length)
                t1 = tha + k * uc
                xs = xa + (np.sin(t1) - np.sin(tha)) / k
                ys = ya - (np.cos(t1) - np.cos(tha)) / k
                ts = t1.copy()
                ks = np.full_like(u, k)
                if before.any():
                    xs[before] = xa + u[before] * np.cos(tha)
                    ys[before] = ya + u[before] * np.sin(tha)
                    ks[before] = 0.0
                if after.any():
                    xe, ye, te = starts[i + 1][1], starts[i + 1][2], starts[i + 1][3]
                    du = u[after] - seg.length
                    xs[after] = xe + du * np.cos(te)
                    ys[after] = ye + du * np.sin(te)
                    ts[after] = te
                    ks[after] = 0.0
            x[m], y[m], th[m], kap[m] = xs, ys, ts, ks
        return x, y, th, kap

    def offset_points(self, s, d) -> np.ndarray:
        """Points (N, 2) at arc length ``s`` and left offset ``d`` (scalars or arrays)."""
        x, y, th, _ = self.eval(s)
        d = np.broadcast_to(np.asarray(d, dtype=float), x.shape)
        return np.stack([x - d * np.sin(th), y + d * np.cos(th)], axis=-1)

    def sample_s(self, s0: float, s1: float, step: float = 1.0, max_angle: float = 0.01) -> np.ndarray:
        """Arc lengths from ``s0`` to ``s1`` (inclusive), dense enough that a polyline
        through them deviates from the curve by well under a centimetre.

        Straight parts get only their ends; arcs a vertex every ``max_angle`` rad
        (at most ``step`` m apart).
        """
        if s1 <= s0:
            return np.array([s0, s1])
        starts = self._starts()
        pts = [s0, s1]
        for i, seg in enumerate(self.segments):
            a, b = starts[i][0], starts[i + 1][0]
            pts += [a, b]
            if abs(seg.curvature) > 1e-12:
                lo, hi = max(a, s0), min(b, s1)
                if hi > lo:
                    ds = min(step, max_angle / abs(seg.curvature))
                    n = int(np.ceil((hi - lo) / ds))
                    pts += list(np.linspace(lo, hi, n + 1))
        s = np.unique(np.clip(np.array(pts), s0, s1))
        return s

    def arcs(self) -> list[dict]:
        """The curved segments: start s, length, radius (m), turn angle (deg), direction."""
        out = []
        for (sa, *_), seg in zip(self._starts(), self.segments):
            if abs(seg.curvature) > 1e-12:
                out.append(
                    {
                        "s_start": float(sa),
                        "length": float(seg.length),
                        "radius": float(1.0 / abs(seg.curvature)),
                        "angle_deg": float(np.degrees(abs(seg.curvature) * seg.length)),
                        "direction": "left" if seg.curvature > 0 else "right",
                    }
                )
        return out
