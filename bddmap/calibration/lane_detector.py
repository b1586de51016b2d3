"""The built-in lane-line detector: the ego lane's lines in one perspective frame, without trained weights.

:class:`LaneDetector` is a classical detector (paper appendix A.2 uses "a
well-trained PV lane detection model"; bddmap ships this one): a row-adaptive
ridge filter (a bright stripe about as wide as a painted marking, darker on both
sides) on the road rows of a downscaled grey frame, sub-pixel ridge centres, then
sequential RANSAC line fits on each side of the image centre and a quadratic
refinement.  When one side has a painted ego line and the other none (an urban
lane bounded by a curb, a road without edge lines), that side takes the road's
edge instead: the best-supported straight step from the asphalt up to brighter
ground (a curb, a sidewalk, a light shoulder), found by the same RANSAC on a step
filter (type ``"boundary"``).  Any pair of lines parallel to the lane serves the
calibration's geometry.  It returns image-pixel polylines with a confidence
(:class:`bddmap.calibration.lanes.FrameLanes`), and marks the ego vehicle's left
and right lines.  Conventions as in :mod:`bddmap.calibration.lanes`.

Example:
    >>> import numpy as np
    >>> det = LaneDetector((1280, 720))
    >>> det.detect(np.zeros((720, 1280, 3), np.uint8)).confidence   # nothing to find
    0.0
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .lanes import FrameLanes, LaneLine, default_focal

__all__ = ["DetectorConfig", "LaneDetector"]


@dataclass(frozen=True)
class DetectorConfig:
    """Parameters of the classical detector (defaults suit 720p dashcam video)."""

    work_width: int = 400  # frames are downscaled by an integer factor to about this width
    marking_width_m: float = 0.15  # expected width of a painted line on the ground (m)
    prior_height_m: float = 1.4  # camera height used only to size the ridge filter (m)
    horizon_search_deg: float = 5.0  # without a horizon prior it lies within cy -+ f*tan(this)
    min_depth_rows: float = 0.03  # ROI starts this fraction of the image height below the horizon
    hood_fraction: float = 0.04  # bottom rows ignored when the hood line is not given
    min_contrast: float = 10.0  # grey levels a ridge must rise above both sides
    relative_threshold: float = 0.2  # ... and this fraction of the frame's strong ridges
    ransac_iterations: int = 64  # line hypotheses per side and line
    inlier_tol_px: float = 1.2  # inlier distance at the working size (px), grows with row
    max_lines_per_side: int = 3  # lines extracted per side before choosing the ego line
    min_slope: float = 0.3  # |du/dv| of an ego-lane line: lateral offset >= ~0.4 m
    max_slope: float = 8.0
    min_rows: int = 12  # a line needs ridge points on at least this many rows
    road_edges: bool = True  # a side without a painted ego line: the road's edge (a step to brighter ground)
    min_edge_contrast: float = 20.0  # grey levels the outer side of a road edge must rise above the road
    seed: int = 0  # RANSAC sampling is deterministic


class LaneDetector:
    """Classical ego-lane line detector for frames of one size.

    ``image_size`` = (W, H) of the full frames; ``focal`` in full-size pixels
    (default 700 * W / 1280); ``horizon_v`` the expected horizon row (default the
    image centre, i.e. pitch 0); ``hood_v`` the first row of the car's hood (rows
    at and below it are ignored; default: the bottom ``hood_fraction``).

    :meth:`detect` takes a BGR or grey ``(H, W[, 3])`` uint8 frame and returns
    :class:`FrameLanes` in full-size pixels.  It costs about 1-3 ms for a
    1280x720 frame on one core.
    """

    def __init__(self, image_size, focal: float | None = None, config: DetectorConfig | None = None,
                 horizon_v: float | None = None, hood_v: float | None = None):
        self.cfg = cfg = config or DetectorConfig()
        self.W, self.H = int(image_size[0]), int(image_size[1])
        self.f = default_focal(self.W) if focal is None else float(focal)
        # integer downscale factor k: work pixel j covers full pixels [k j, k j + k - 1]
        self.k = k = max(1, int(round(self.W / cfg.work_width)))
        self.s = 1.0 / k  # work pixels per full pixel
        self.ww = self.W // k
        self.cx = (self.W - 1) / 2.0
        self.cy = (self.H - 1) / 2.0
        self.hood_v = (self.H * (1.0 - cfg.hood_fraction)) if hood_v is None else float(hood_v)
        if horizon_v is None:
            self.horizon_v = self.cy
            highest = self.cy - self.f * math.tan(math.radians(cfg.horizon_search_deg))
        else:
            self.horizon_v = highest = float(horizon_v)
        # ROI in full-size rows: from a little below the highest plausible horizon
        # to just above the hood.
        top = highest + cfg.min_depth_rows * self.H
        self.v0 = int(max(0, math.floor(top)))
        self.v1 = int(min(self.H, math.floor(self.hood_v)))
        self.ok = self.v1 - self.v0 >= 8
        if not self.ok:
            return
        # work-size rows of the ROI and their full-size v (pixel-centre convention)
        self.rows = (self.v1 - self.v0) // k
        self.v1 = self.v0 + self.rows * k
        self.ok = self.rows >= 8
        if not self.ok:
            return
        self.row_v = self.v0 + k * np.arange(self.rows) + (k - 1) / 2.0
        # expected marking width per row (work px): w = mw * (v - v_h) / h  (full px) * s
        dv = np.maximum(self.row_v - highest, 1.0)
        wexp = cfg.marking_width_m * dv / cfg.prior_height_m * self.s
        # the ridge filter compares a centre box (2*half+1 px) with a box of 2*m+1 px
        # on each side; rows with the same sizes form one band (rows are contiguous)
        half = np.clip(np.round(wexp / 2.0), 1, 40).astype(int)
        m = np.clip(np.round(wexp / 2.0), 1, 40).astype(int)
        self._bands = []
        r0 = 0
        for r in range(1, self.rows + 1):
            if r == self.rows or half[r] != half[r0] or m[r] != m[r0]:
                self._bands.append((r0, r, int(half[r0]), int(m[r0])))
                r0 = r
        self._wexp = wexp
        self._rng_seed = cfg.seed

    # ------------------------------------------------------------------ filtering
    def _gray_roi(self, frame: np.ndarray) -> np.ndarray:
        if frame.shape[0] != self.H or frame.shape[1] != self.W:
            raise ValueError(f"frame is {frame.shape[1]}x{frame.shape[0]}, detector expects {self.W}x{self.H}")
        roi = frame[self.v0 : self.v1]  # whole rows: contiguous, fast colour conversion
        if roi.ndim == 3:
            roi = cv2.cvtColor(roi, cv2.COLOR_BGR2GRAY)
        roi = roi[:, : self.ww * self.k]
        if self.k > 1:  # integer factor: INTER_AREA is an exact box average (and fast)
            roi = cv2.resize(roi, (self.ww, self.rows), interpolation=cv2.INTER_AREA)
        return roi.astype(np.float32)

    def ridge(self, frame: np.ndarray, gray: np.ndarray | None = None) -> np.ndarray:
        """Ridge response (rows, work_width) float32: min(centre - left, centre - right)."""
        g = self._gray_roi(frame) if gray is None else gray
        resp = np.zeros_like(g)
        W = self.ww
        for r0, r1, half, m in self._bands:
            band = g[r0:r1]
            cm = cv2.blur(band, (2 * half + 1, 1), borderType=cv2.BORDER_REPLICATE)
            sm = cm if m == half else cv2.blur(band, (2 * m + 1, 1), borderType=cv2.BORDER_REPLICATE)
            d = half + m + 1
            if W <= 2 * d:
                continue
            c = cm[:, d : W - d]
            resp[r0:r1, d : W - d] = np.minimum(c - sm[:, : W - 2 * d], c - sm[:, 2 * d :])
        return resp

    def ridge_points(self, frame: np.ndarray, gray: np.ndarray | None = None):
        """Sub-pixel ridge centres: (u, v) full-size pixels (N, 2) and weights (N,)."""
        return self._peaks(self.ridge(frame, gray), self.cfg.min_contrast)

    def step(self, gray: np.ndarray, sign: float, floor: float) -> np.ndarray:
        """Road-edge response (rows, work_width) float32 for lines on side ``sign`` (-1 left, +1 right):
        the mean grey of a box just outside (away from the image centre) less that of a box just inside,
        each twice a marking's width, so a step from the asphalt up to a curb or sidewalk peaks at the step;
        0 where the outside is darker than ``floor`` (a shadow's edge rises only to the asphalt)."""
        resp = np.zeros_like(gray)
        W = self.ww
        for r0, r1, half, _m in self._bands:
            b = 2 * half + 1  # a box of about two marking widths
            box = cv2.blur(gray[r0:r1], (2 * b + 1, 1), borderType=cv2.BORDER_REPLICATE)
            d = b + 1
            if W <= 2 * d:
                continue
            out, inn = (box[:, 2 * d :], box[:, : W - 2 * d]) if sign > 0 else (box[:, : W - 2 * d], box[:, 2 * d :])
            resp[r0:r1, d : W - d] = np.where(out >= floor, out - inn, 0.0)
        return resp

    def _peaks(self, resp: np.ndarray, min_contrast: float):
        """Sub-pixel peaks along the rows of a response above its threshold: (u, v) (N, 2), weights (N,)."""
        cfg = self.cfg
        strong = resp[resp > min_contrast]
        if strong.size < cfg.min_rows:
            return np.zeros((0, 2)), np.zeros(0)
        k = int(0.9 * (strong.size - 1))
        thr = max(min_contrast, cfg.relative_threshold * float(np.partition(strong, k)[k]))
        mid = resp[:, 1:-1]
        peak = (mid > thr) & (mid >= resp[:, :-2]) & (mid > resp[:, 2:])
        r, c = np.nonzero(peak)
        if r.size == 0:
            return np.zeros((0, 2)), np.zeros(0)
        c = c + 1
        y0, y1, y2 = resp[r, c - 1], resp[r, c], resp[r, c + 1]
        den = y0 - 2.0 * y1 + y2
        curved = den < -1e-6
        off = np.zeros_like(den)
        off[curved] = np.clip(0.5 * (y0 - y2)[curved] / den[curved], -0.5, 0.5)
        u_work = c + off
        u = self.k * u_work + (self.k - 1) / 2.0
        v = self.row_v[r]
        return np.c_[u, v], resp[r, c]

    # ------------------------------------------------------------------ fitting
    def detect(self, frame: np.ndarray, index: int = 0) -> FrameLanes:
        """Lane lines of one frame; the ego pair (if found) carries ``side``."""
        if not self.ok:
            return FrameLanes(index=int(index))
        gray = self._gray_roi(frame)
        pts, w = self.ridge_points(frame, gray)
        rng = np.random.default_rng(self._rng_seed + int(index))
        used = np.zeros(len(pts), bool)
        fits = []
        if len(pts) >= 2 * self.cfg.min_rows:
            for sign in (-1.0, 1.0):  # left lines have du/dv < 0, right lines > 0
                fits += self._fit_side(pts, w, sign, rng, used)
        vp = self._vanishing_point(fits)
        if vp is not None:
            fits += self._vp_pass(pts, w, used, fits, vp)
        lanes = self._assemble(int(index), fits, vp)
        missing = [s for s, ln in zip((-1.0, 1.0), lanes.ego_lines()) if ln is None] if self.cfg.road_edges else []
        if len(missing) != 1:  # the road's edge pairs with a painted line: a road without paint stays without
            return lanes
        sign = missing[0]  # the road's edge where no painted ego line is: the best-supported step line
        # the asphalt's grey: the bottom third of the road rows, the middle fifth of the columns
        road = float(np.median(gray[2 * self.rows // 3 :, 2 * self.ww // 5 : 3 * self.ww // 5]))
        ep, ew = self._peaks(self.step(gray, sign, road + self.cfg.min_edge_contrast), self.cfg.min_edge_contrast)
        fits += [f + ("boundary",) for f in self._fit_side(ep, ew, sign, rng, np.zeros(len(ep), bool), max_lines=1)]
        return self._assemble(int(index), fits, vp)

    def _vanishing_point(self, fits):
        """(u, v) where the best-supported left and right lines meet, or None."""
        best = {}
        for f in fits:
            if f[3] >= 2 * self.cfg.min_rows and (f[0] not in best or f[3] > best[f[0]][3]):
                best[f[0]] = f
        if len(best) < 2:
            return None
        ql, qr = best[-1.0][1], best[1.0][1]
        if ql[1] == qr[1]:
            return None
        dv_vp = (qr[0] - ql[0]) / (ql[1] - qr[1])  # straight parts' intersection
        return float(ql[0] + ql[1] * dv_vp), float(self.horizon_v + dv_vp)

    def _fit_side(self, pts, w, sign, rng, used, max_lines: int | None = None):
        """Sequential RANSAC of lines u = a + b (v - v_h) with sign(b) = sign, the best-supported first,
        in ``max_lines_per_side`` rounds; it stops at ``max_lines`` accepted lines when given.

        ``used`` (N,) bool is updated with the points the accepted lines took.
        """
        cfg = self.cfg
        u_all = pts[:, 0]
        dv_all = pts[:, 1] - self.horizon_v
        # points of this side: left of the centre for left lines, with a margin near the horizon
        idx = np.flatnonzero((sign * (u_all - self.cx) > -0.12 * self.W) & ~used)
        out = []
        tol_full = cfg.inlier_tol_px / self.s
        for _ in range(cfg.max_lines_per_side):
            if max_lines is not None and len(out) >= max_lines:
                break
            n = len(idx)
            if n < cfg.min_rows:
                break
            u, dv, ww = u_all[idx], dv_all[idx], w[idx]
            i = rng.integers(0, n, cfg.ransac_iterations)
            j = rng.integers(0, n, cfg.ransac_iterations)
            ddv = dv[j] - dv[i]
            good = np.abs(ddv) > 4.0 / self.s
            i, j, ddv = i[good], j[good], ddv[good]
            if len(i) == 0:
                break
            b = (u[j] - u[i]) / ddv
            a = u[i] - b * dv[i]
            ok = (sign * b >= cfg.min_slope) & (sign * b <= cfg.max_slope)
            a, b = a[ok], b[ok]
            if len(a) == 0:
                break
            tol = tol_full * np.sqrt(1.0 + np.abs(b))
            res = np.abs(u[None, :] - (a[:, None] + b[:, None] * dv[None, :]))
            score = (res < tol[:, None]).astype(np.float32) @ ww.astype(np.float32)
            k = int(np.argmax(score))
            if score[k] < cfg.min_rows * cfg.min_contrast:
                break  # nothing line-like left on this side
            inl = res[k] < tol[k] * 1.5
            fit = self._refine(u, dv, ww, inl, tol[k])
            if fit is None:
                idx = idx[~inl]  # drop the hypothesis' support and try again
                continue
            q, inl2, rms, rows_hit, span = fit
            taken = idx[inl2]
            idx = idx[~inl2]
            if sign * q[1] < cfg.min_slope or sign * q[1] > cfg.max_slope:
                continue
            used[taken] = True
            out.append((sign, q, rms, rows_hit, span, float(w[taken].sum()) / len(taken), True))
        return out

    def _refine(self, u, dv, w, inl, tol, min_rows=None):
        """Weighted LS line then quadratic over inliers -> (q, inliers, rms, rows, span) or None."""
        min_rows = self.cfg.min_rows if min_rows is None else min_rows
        for _ in range(2):
            if inl.sum() < min_rows:
                return None
            coef = _wls(dv[inl], u[inl], w[inl], 1)
            if coef is None:
                return None
            inl = np.abs(u - (coef[0] + coef[1] * dv)) < tol * 1.5
        # distinct rows hit (points come row by row, so a change of row is a new row)
        x = dv[inl]
        n_rows = 1 + int(np.count_nonzero(np.diff(x) != 0.0)) if x.size else 0
        if n_rows < min_rows:
            return None
        # quadratic (captures curvature; ~0 on straight roads); a short line stays straight
        q = _wls(x, u[inl], w[inl], 2) if n_rows >= 2 * min_rows else np.r_[coef, 0.0]
        if q is None:
            return None
        r = u[inl] - (q[0] + q[1] * x + q[2] * x**2)
        rms = math.sqrt(float(r @ r) / len(r))
        return q, inl, rms, n_rows, (float(x.min()), float(x.max()))

    def _vp_pass(self, pts, w, used, fits, vp):
        """Lines through the vanishing point of the strongest left and right lines.

        Short dashes (one or two visible) have too few rows for a free fit; every
        ridge point not yet used is mapped along its ray from the vanishing point to
        the bottom row, and peaks of that 1-D histogram are lines through the point
        (refit freely when they have rows enough).
        """
        cfg = self.cfg
        u_vp, v_vp = vp
        vb = float(self.row_v[-1])
        free = ~used & (pts[:, 1] > v_vp + 2.0 / self.s)
        if free.sum() < 5:
            return []
        u, v, ww = pts[free, 0], pts[free, 1], w[free]
        ratio = (vb - v_vp) / (v - v_vp)
        ub = u_vp + (u - u_vp) * ratio
        # bins ~ 0.1 m of lateral offset at the bottom row
        px_per_m = (vb - v_vp) / cfg.prior_height_m
        bw = max(1.0, 0.1 * px_per_m)
        lo, hi = -0.5 * self.W, 1.5 * self.W
        nb = int((hi - lo) / bw) + 1
        keep = (ub > lo) & (ub < hi)
        hist = np.bincount(((ub[keep] - lo) / bw).astype(int), weights=ww[keep], minlength=nb)
        sm = np.convolve(hist, [1.0, 1.0, 1.0], mode="same")
        existing = []
        for f in fits:
            q = f[1]
            dvb = vb - self.horizon_v
            existing.append(q[0] + q[1] * dvb + q[2] * dvb**2)
        out = []
        tol_full = cfg.inlier_tol_px / self.s
        min_rows = max(4, cfg.min_rows // 2)
        thr = cfg.min_contrast * min_rows
        for _ in range(4):
            k = int(np.argmax(sm))
            if sm[k] < thr:
                break
            peak = lo + (k + 0.5) * bw
            sm[max(0, k - 3) : k + 4] = 0.0
            if any(abs(peak - e) < 0.5 * px_per_m for e in existing):
                continue
            # points whose distance from the line VP -> peak is within tolerance
            b = (peak - u_vp) / (vb - v_vp)
            sign = -1.0 if b < 0 else 1.0
            if not (cfg.min_slope <= abs(b) <= cfg.max_slope):
                continue
            tol = tol_full * math.sqrt(1.0 + abs(b))
            inl = np.abs(u - (u_vp + b * (v - v_vp))) < 1.5 * tol
            dvp = v - self.horizon_v
            fit = self._refine(u, dvp, ww, inl, tol, min_rows=cfg.min_rows)
            if fit is None:  # few rows: keep the line through the vanishing point
                x = dvp[inl]
                n_rows = 1 + int(np.count_nonzero(np.diff(x) != 0.0)) if x.size else 0
                if n_rows < min_rows:
                    continue
                q = np.array([u_vp + b * (self.horizon_v - v_vp), b, 0.0])
                r = u[inl] - (q[0] + q[1] * x)
                fit = (q, inl, math.sqrt(float(r @ r) / max(len(r), 1)), n_rows, (float(x.min()), float(x.max())))
            q, inl2, rms, rows_hit, span = fit
            if (q[1] < 0) != (sign < 0):
                continue
            existing.append(peak)
            out.append((sign, q, rms, rows_hit, span, float(ww[inl2].sum()) / max(int(inl2.sum()), 1), False))
        return out

    def _assemble(self, index, fits, vp=None) -> FrameLanes:
        cfg = self.cfg
        if not fits:
            return FrameLanes(index=index)
        bottom = self.v1 - 1 - self.horizon_v
        dvs = self.row_v - self.horizon_v
        cands = {-1.0: [], 1.0: []}
        for sign, q, rms, rows_hit, (d0, d1), contrast, _free, *kind in fits:
            # rows of the ROI where the line is inside the image
            uu = q[0] + q[1] * dvs + q[2] * dvs**2
            n_inside = max(int(((uu >= 0) & (uu <= self.W - 1)).sum()), 1)
            cover = rows_hit / n_inside
            # evidence: rows with ridge points on the line, their contrast, the fit residual
            conf = float(
                np.clip(rows_hit / (1.5 * cfg.min_rows), 0.0, 1.0)
                * np.clip(contrast / (3 * cfg.min_contrast), 0.0, 1.0)
                * math.exp(-rms * self.s / (2.0 * cfg.inlier_tol_px))
            )
            u_bottom = q[0] + q[1] * bottom + q[2] * bottom**2
            cands[sign].append({"ub": u_bottom, "conf": conf, "q": q, "span": (d0, min(bottom, d1)),
                                "type": kind[0] if kind else ("solid" if cover > 0.75 else "dashed"),
                                "contrast": contrast, "edge": bool(kind)})
        # two stripes a few decimetres apart are one double line (its centre counts):
        # lateral separation at the bottom row ~ du * height / (rows below the horizon)
        v_h = vp[1] if vp is not None else self.horizon_v
        dvb = max(self.v1 - 1 - v_h, 1.0)
        for sign in cands:
            c = sorted(cands[sign], key=lambda x: x["ub"])
            merged = []
            for x in c:
                if merged:
                    y = merged[-1]
                    sep_m = abs(x["ub"] - y["ub"]) * cfg.prior_height_m / dvb
                    d_top = 0.5 * (max(x["span"][0], y["span"][0]) + bottom)  # half-way up the shorter line
                    ut = lambda z: z["q"][0] + z["q"][1] * d_top + z["q"][2] * d_top**2  # noqa: E731
                    alike = 0.6 <= x["contrast"] / max(y["contrast"], 1e-6) <= 1.0 / 0.6  # not paint + curb
                    if (sep_m < 0.42 and alike and not (x["edge"] or y["edge"])
                            and (ut(x) - ut(y)) * (x["ub"] - y["ub"]) >= 0):  # close, not crossing
                        merged[-1] = {"ub": 0.5 * (x["ub"] + y["ub"]), "conf": max(x["conf"], y["conf"]),
                                      "q": 0.5 * (x["q"] + y["q"]), "type": "double",
                                      "contrast": 0.5 * (x["contrast"] + y["contrast"]), "edge": False,
                                      "span": (min(x["span"][0], y["span"][0]), max(x["span"][1], y["span"][1]))}
                        continue
                merged.append(x)
            cands[sign] = merged
        ego = {}
        for sign, name in ((-1.0, "left"), (1.0, "right")):
            c = [x for x in cands[sign] if x["conf"] >= 0.2 and not x["edge"]]
            c = c or [x for x in cands[sign] if x["conf"] >= 0.2]  # no painted line: the road's edge
            if c:  # the innermost line (closest to the image centre at the bottom row)
                ego[name] = min(c, key=lambda x: abs(x["ub"] - self.cx))
        lines = []
        for sign in (-1.0, 1.0):
            for x in cands[sign]:
                side = next((name for name in ("left", "right") if ego.get(name) is x), None)
                q = x["q"]
                dd = np.linspace(x["span"][1], x["span"][0], 8)
                uv = np.c_[q[0] + q[1] * dd + q[2] * dd**2, dd + self.horizon_v]
                lines.append(LaneLine(points=uv, confidence=x["conf"], type=x["type"], side=side))
        conf = min(ego["left"]["conf"], ego["right"]["conf"]) if len(ego) == 2 else 0.0
        return FrameLanes(index=index, lines=tuple(lines), confidence=float(conf))


def _wls(x, y, w, degree):
    """Weighted least-squares polynomial ``y = sum_k c_k x^k`` (k <= degree <= 2) from the
    normal equations (x scaled to [-1, 1] for conditioning); None when singular."""
    sc = max(float(np.abs(x).max()), 1.0)
    t = x / sc
    wt = w * t
    s0, s1 = float(w.sum()), float(wt.sum())
    wt2 = wt * t
    s2 = float(wt2.sum())
    b0, b1 = float(w @ y), float(wt @ y)
    if degree == 1:
        det = s0 * s2 - s1 * s1
        if abs(det) < 1e-12 * max(s0 * s2, 1e-300):
            return None
        c0 = (b0 * s2 - b1 * s1) / det
        c1 = (s0 * b1 - s1 * b0) / det
        return np.array([c0, c1 / sc])
    s3, s4, b2 = float(wt2 @ t), float(wt2 @ (t * t)), float(wt2 @ y)
    A = np.array([[s0, s1, s2], [s1, s2, s3], [s2, s3, s4]])
    try:
        c = np.linalg.solve(A, np.array([b0, b1, b2]))
    except np.linalg.LinAlgError:
        return None
    if not np.all(np.isfinite(c)):
        return None
    return c / np.array([1.0, sc, sc * sc])
