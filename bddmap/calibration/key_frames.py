"""Key frames: the candidates whose ego-lane lines are fit to calibrate on, and the robust fit over them.

Lane lines on the decoded candidates (:func:`detect_candidates`, the detector's
road rows below the horizon its first frames show), a frame's line pair
(:class:`LinePairs`: both lines confident, straight, one on each side, a plausible
vanishing point), the pairs of the ego lane without lane changes, each solved by
:func:`bddmap.calibration.bev_solve.solve_key_frame` and corrected for the car's
heading in its lane (:func:`select_key_frames`); then the median over them after
MAD rejection (:func:`combine`) and the residuals under it.  Steps 3-6 of
:mod:`bddmap.calibration.stage`.
"""

from __future__ import annotations

import math

import numpy as np

from ..core.products import KeyFrameEstimate
from .bev_solve import bev_residuals, solve_key_frame
from .candidates import spread_order
from .config import CalibrationConfig
from .hood import estimate_hood
from .lane_detector import LaneDetector
from .lanes import FrameLanes, default_focal, ego_pair, fit_image_line

__all__ = ["LinePairs", "combine", "detect_candidates", "residual_summary", "residuals_under", "robust_sigma",
           "select_key_frames"]


class LinePairs:
    """The line pairs of the candidates examined so far; calling it with one frame's
    :class:`FrameLanes` examines that frame (reasons for no pair are counted in ``counts``)."""

    def __init__(self, size, cfg: CalibrationConfig, counts: dict):
        self.size, self.cfg, self.counts = size, cfg, counts
        self.pairs = []  # (index, left line, right line, confidence, lateral offset, width ratio, road edge)
        self.examined = 0

    def __call__(self, fl: FrameLanes):
        self.examined += 1
        p = _line_pair(fl, self.size, self.cfg, self.counts)
        if p is not None:
            self.pairs.append((fl.index,) + p)


def detect_candidates(frames, extra, size, f: float, cfg: CalibrationConfig, consider) -> int | None:
    """Detect the lane lines of the decoded candidates (``frames`` sorted by index, less
    the ``extra`` ones) and pass each frame's to ``consider`` -> the hood row (or None).

    The hood comes from up to 12 candidates spread evenly over the list; the first six
    in :func:`bddmap.calibration.candidates.spread_order` fix the horizon, the rest use it.
    """
    cands = [fr for fr in frames if fr[0] not in extra]
    pick = np.unique(np.linspace(0, len(cands) - 1, min(12, len(cands))).astype(int))
    hood_v = estimate_hood([cands[k][1] for k in pick])
    # the first frames (spread over the clip) fix the horizon, the rest use it
    first = [cands[k] for k in spread_order(len(cands))[:6]]
    detector = _first_detector(first, size, f, cfg, hood_v, consider)
    done = {i for i, _ in first}
    for i, img in cands:
        if i not in done:
            consider(detector.detect(img, i))
    return hood_v


def _line_pair(frame: FrameLanes, size, cfg: CalibrationConfig, counts: dict):
    """(left line, right line, confidence, lateral, width ratio, road edge) of a frame, or None (counted by
    reason; a pair with the road's edge counts as ``no_line_pair`` of painted lines, and its own reasons
    under ``road_edge_...``)."""
    pair = ego_pair(frame, size, cfg.min_line_confidence)
    edge = pair is not None and has_road_edge(pair)
    if pair is None or edge:
        counts["no_line_pair"] = counts.get("no_line_pair", 0) + 1
    if pair is None:
        return None
    if not edge:
        return _line_pair_checks(pair, size, cfg, counts, False)
    edge_counts: dict = {}
    p = _line_pair_checks(pair, size, cfg, edge_counts, True)
    for k, v in edge_counts.items():
        counts[f"road_edge_{k}"] = counts.get(f"road_edge_{k}", 0) + v
    return p


def has_road_edge(pair) -> bool:
    """Whether a line of the pair is the road's edge (a curb, a shoulder: type ``boundary``), not paint."""
    return any(ln.type == "boundary" for ln in pair)


def _line_pair_checks(pair, size, cfg: CalibrationConfig, counts: dict, edge: bool):
    """:func:`_line_pair`'s checks of one pair of lines (``edge``: :func:`has_road_edge`)."""
    W, H = size
    lines = []
    sag_max = cfg.max_sagitta_px * W / 1280.0
    for ln in pair:
        p = np.asarray(ln.points, float)
        if len(p) < 2 or np.ptp(p[:, 1]) < 0.05 * H:
            counts["short_line"] = counts.get("short_line", 0) + 1
            return None
        l, rms, sag = fit_image_line(p)
        if len(p) > 2 and sag > sag_max:
            counts["curved_line"] = counts.get("curved_line", 0) + 1
            return None
        if l[0] < 0:  # orient: l . (u, v, 1) increases with u
            l = -l
        lines.append(l)
    ll, lr = lines
    vp = np.cross(ll, lr)
    if abs(vp[2]) < 1e-12:
        counts["no_vanishing_point"] = counts.get("no_vanishing_point", 0) + 1
        return None
    u_vp, v_vp = vp[0] / vp[2], vp[1] / vp[2]
    lowest = max(np.asarray(pair[0].points)[:, 1].max(), np.asarray(pair[1].points)[:, 1].max())
    # lines at the bottom row: left of the centre, right of it, the vanishing point between
    vb = H - 1.0
    ub_l = -(ll[1] * vb + ll[2]) / ll[0]
    ub_r = -(lr[1] * vb + lr[2]) / lr[0]
    cx = (W - 1) / 2.0
    if not (ub_l < cx < ub_r) or not (ub_l < u_vp < ub_r) or not v_vp < lowest:
        counts["not_ego_lane"] = counts.get("not_ego_lane", 0) + 1
        return None
    f = cfg.focal if cfg.focal else default_focal(W)
    lim_y = math.tan(math.radians(cfg.max_abs_yaw_deg + 5.0)) * f
    lim_p = math.tan(math.radians(cfg.max_abs_pitch_deg + 5.0)) * f
    if abs(u_vp - cx) > lim_y or abs(v_vp - (H - 1) / 2.0) > lim_p:
        counts["implausible_vanishing_point"] = counts.get("implausible_vanishing_point", 0) + 1
        return None
    lateral = ((ub_l + ub_r) / 2.0 - u_vp) / (ub_r - ub_l)  # lane widths, ~ -(offset of the car)
    width_ratio = (ub_r - ub_l) / (vb - v_vp)  # ~ lane width / camera height
    conf = min(pair[0].confidence, pair[1].confidence)
    return ll, lr, conf, lateral, width_ratio, edge


def _ego_lane_width(rho: np.ndarray, tol: float) -> np.ndarray:
    """(N,) bool: the pairs whose width ``rho`` (lane width / camera height, image
    estimate) belongs to the ego lane.

    The ego lane is the *narrowest* width that recurs: the detector takes the innermost
    line on each side, so a missed line only ever makes a pair wider (it spans two
    lanes).  The reference is the smallest width that at least a third of the pairs
    (and 2) share within ``tol``; the pairs within ``tol`` of the median of those are kept.
    """
    need = max(2, int(math.ceil(len(rho) / 3.0)))
    for r0 in np.sort(rho):
        near = np.abs(rho / r0 - 1.0) <= tol
        if near.sum() >= need:
            ref = float(np.median(rho[near]))
            return np.abs(rho / ref - 1.0) <= tol
    ref = float(np.median(rho))
    return np.abs(rho / ref - 1.0) <= tol


def _lateral_stable(items, fps: float, cfg: CalibrationConfig) -> list[bool]:
    """Per candidate (index, lateral offset in lane widths): False when a neighbour within
    +-``lateral_window_s`` saw the car elsewhere in its lane than a drift of
    ``max_lateral_rate`` allows (a lane change); True without neighbours.  (Pairs of
    the wrong lane are removed before, by their width.)"""
    out = []
    win = cfg.lateral_window_s * fps
    for fi, lat in items:
        excess = []
        for fj, latj in items:
            if fj != fi and abs(fj - fi) <= win:
                excess.append(abs(latj - lat) - (cfg.max_lateral_rate * abs(fj - fi) / fps + 0.03))
        out.append(not excess or max(excess) <= 0.0)
    return out


def _first_detector(first, size, f: float, cfg: CalibrationConfig, hood_v, consider) -> LaneDetector:
    """Detect on the first frames with the default search range, then return a detector
    whose road rows start just below the horizon those frames show (fewer rows: faster,
    and no clutter above the horizon)."""
    det = LaneDetector(size, f, cfg.detector, hood_v=hood_v)
    vps = []
    for j, im in first:
        fl = det.detect(im, j)
        consider(fl)
        pair = ego_pair(fl, size, cfg.min_line_confidence)
        if pair is not None and not has_road_edge(pair):  # painted pairs fix the horizon
            ll, _, _ = fit_image_line(np.asarray(pair[0].points))
            lr, _, _ = fit_image_line(np.asarray(pair[1].points))
            vp = np.cross(ll, lr)
            if abs(vp[2]) > 1e-12:
                vps.append(vp[1] / vp[2])
    if len(vps) >= 3:
        v_h = float(np.median(vps))
        margin = f * math.tan(math.radians(1.0))  # the horizon may sit 1 deg higher elsewhere
        if 0 < v_h - margin < size[1] * 0.9:
            return LaneDetector(size, f, cfg.detector, horizon_v=v_h - margin, hood_v=hood_v)
    return det


def _heading_correction(estimates, trajectory, fps: float, cfg: CalibrationConfig):
    """Set each key frame's ``heading``: the car's heading relative to its lane.

    The lane lines give the camera's yaw relative to the *lane*; the mount yaw is
    relative to the *car*.  A car that drifts sideways in its lane at ``dd/ds`` (m of
    lateral offset per m travelled) heads ``atan(dd/ds)`` off the lane direction.  The
    slope is a least-squares line through the lateral offsets (lane widths x the lane
    width) of the key frames within +-``heading_window_s`` against the distance the
    trajectory travelled; frames with fewer than 3 such neighbours over less than
    ``heading_min_span_m`` keep heading 0.
    """
    speed = np.asarray(trajectory.speed, float)
    s_cum = np.concatenate([[0.0], np.cumsum(speed[:-1]) / fps]) if len(speed) else np.zeros(1)
    lw = cfg.lane_width  # lateral offsets are in lane widths; the prior's error scales a small correction
    win = cfg.heading_window_s * fps
    idx = np.array([e.index for e in estimates])
    lat = np.array([e.lateral for e in estimates]) * lw
    out = []
    for e in estimates:
        nb = np.abs(idx - e.index) <= win
        heading = 0.0
        if nb.sum() >= 3 and e.index < len(s_cum):
            sx = s_cum[np.minimum(idx[nb], len(s_cum) - 1)]
            if np.ptp(sx) >= cfg.heading_min_span_m:
                A = np.c_[np.ones(nb.sum()), sx - sx.mean()]
                slope = float(np.linalg.lstsq(A, lat[nb], rcond=None)[0][1])
                heading = math.atan(slope)
        out.append(KeyFrameEstimate(**{**e.__dict__, "heading": heading}))
    return out

def robust_sigma(x: np.ndarray) -> float:
    """1.4826 x the median absolute deviation of ``x`` (0 when empty): a robust standard deviation."""
    return float(1.4826 * np.median(np.abs(x - np.median(x)))) if len(x) else 0.0


def select_key_frames(pairs, K, fps: float, trajectory, cfg: CalibrationConfig, counts: dict) -> list[KeyFrameEstimate]:
    """The key frames of the line pairs (``LinePairs.pairs``), each solved -> estimates.

    The same lane everywhere (a pair far off the ego lane's width is dropped), no lane
    change over neighbouring candidates, a pitch that makes the lines parallel; then
    the car's heading in its lane (``heading_correction``, with a trajectory).
    Dropped pairs are counted in ``counts``.
    """
    # the same lane everywhere: the lane's width at the bottom row over the height of the
    # vanishing point above it is ~ lane width / camera height; a pair far off the median
    # is not the ego lane (a missed dashed line replaced by the next line out)
    pairs = sorted(pairs, key=lambda p: p[0])
    if len(pairs) >= 3:
        keep = _ego_lane_width(np.array([p[5] for p in pairs]), cfg.max_width_deviation)
        counts["lane_width_outlier"] = int((~keep).sum())
        pairs = [p for p, k in zip(pairs, keep) if k]
    # lateral stability (lane changes) over neighbouring candidates
    stable = _lateral_stable([(p[0], p[4]) for p in pairs], fps, cfg)
    counts["lane_change"] = int(len(stable) - sum(stable))
    estimates = []
    for p, ok in zip(pairs, stable):
        if not ok:
            continue
        i, ll, lr, conf, lat, _, edge = p
        try:
            yaw, pitch, rounds = solve_key_frame(ll, lr, K)
        except ValueError:
            counts["unsolvable"] = counts.get("unsolvable", 0) + 1
            continue
        estimates.append(KeyFrameEstimate(index=int(i), left=ll, right=lr, yaw=yaw, pitch=pitch, rounds=rounds,
                                          confidence=conf, lateral=lat, road_edge=bool(edge)))
    if cfg.heading_correction and trajectory is not None:
        estimates = _heading_correction(estimates, trajectory, fps, cfg)
    return estimates


def combine(estimates, cfg: CalibrationConfig) -> tuple[float, float, np.ndarray, dict]:
    """The robust combination of the key frames -> (yaw, pitch, inliers (N,) bool, spread).

    The median over key frames after rejecting those farther than ``mad_k`` robust
    sigmas (at least ``mad_floor_deg``) from it in yaw or pitch; the mount yaw of a key
    frame is its camera-to-lane yaw less the car-to-lane heading.
    """
    yaws = np.array([e.yaw - e.heading for e in estimates])  # mount yaw = camera-to-lane yaw - car-to-lane heading
    pitches = np.array([e.pitch for e in estimates])
    floor = math.radians(cfg.mad_floor_deg)
    my, mp = float(np.median(yaws)), float(np.median(pitches))
    sy, sp = max(robust_sigma(yaws), floor), max(robust_sigma(pitches), floor)
    inl = (np.abs(yaws - my) <= cfg.mad_k * sy) & (np.abs(pitches - mp) <= cfg.mad_k * sp)
    yaw, pitch = float(np.median(yaws[inl])), float(np.median(pitches[inl]))
    spread = {
        "yaw_deg": round(math.degrees(robust_sigma(yaws[inl])), 5),
        "pitch_deg": round(math.degrees(robust_sigma(pitches[inl])), 5),
        "yaw_std_deg": round(math.degrees(float(np.std(yaws[inl]))), 5),
        "pitch_std_deg": round(math.degrees(float(np.std(pitches[inl]))), 5),
        "n_key_frames": len(estimates),
        "n_inliers": int(inl.sum()),
    }
    return yaw, pitch, inl, spread


def residuals_under(estimates, inl, K, yaw: float, pitch: float) -> tuple[list[KeyFrameEstimate], np.ndarray]:
    """The key frames with their residuals under the combined calibration and inlier flag,
    and the inliers' BEV lane widths at height 1."""
    final = []
    widths = []
    for e, ok in zip(estimates, inl):
        r = bev_residuals(e.left, e.right, K, yaw, pitch)
        final.append(KeyFrameEstimate(**{**e.__dict__, "inlier": bool(ok), "residuals": r}))
        if ok:
            widths.append(r["width_h1"])
    return final, np.array(widths)


def residual_summary(final, lane_width: float) -> dict:
    """The calibration's ``residuals``: median and largest BEV angles of the inliers, and the lane width."""
    par = np.array([abs(k.residuals["parallel_deg"]) for k in final if k.inlier])
    axs = np.array([abs(k.residuals["axis_deg"]) for k in final if k.inlier])
    return {
        "parallel_deg_median": round(float(np.median(par)), 5),
        "parallel_deg_max": round(float(par.max()), 5),
        "axis_deg_median": round(float(np.median(axs)), 5),
        "axis_deg_max": round(float(axs.max()), 5),
        "lane_width_m": round(float(lane_width), 4),
    }
