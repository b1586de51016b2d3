"""Ground-plane visual odometry: the car's motion between two frames, measured on the road.

Given the calibration (K, ``camera_from_ego``, hood rows), both frames are warped
onto the ego ground plane (the BEV patches of :mod:`bddmap.pixelmap.registration`:
band-passed grey, ego x forward in columns, y left in rows).  For a pair ``(a, b)``,
``b`` later, a ground point seen at ego ``x`` in ``a`` is at ``x - D`` in ``b``:

1. **coarse**: the phase correlation of the two patches as they are (2x downsampled; no prior:
   the GPS is what this measures against), searched within +-``max_shift_m``,
   gives the translation ``D0``;
2. **fine**: ``b``'s patch is carried onto ``a``'s grid by that motion (so that
   their common footprint is right) and registered again
   (:func:`bddmap.pixelmap.registration.register_pair`: phase correlation within
   +-``fine_shift_m``, then ECC for rotation + translation).

The result, per pair, is the pose of ``b`` in ``a``'s ego frame: ``forward`` and
``lateral`` (m), ``yaw`` (deg, CCW), with the fine match's peak-to-sidelobe ratio
``psr`` as its confidence.  Metric motion scales with the camera height the
calibration assumes (the IPM at height ``h`` is the one at height 1 times ``h``).

Frames: :func:`read_runs` decodes short runs of I/P frames from the video's key
frames (the calibration's ``_FrameSampler``: one seek per group of pictures,
B-frames skipped, grey), spread over the moving part of the trajectory, within a
decode budget; :func:`frame_pairs` pairs each frame with the first later one far
enough on.  The frames the calibration already decoded are used as well.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from ..core.geometry import parabola_peak_offset
from ..core.progress import progress
from ..pixelmap.registration import BevCamera, RefineConfig, ego_from_bev, feather, phase_correlate, register_pair

__all__ = ["OdometryConfig", "PairMotion", "GroundOdometry", "frame_pairs", "gps_lag", "lag_warning", "measure_pairs", "quality_warnings",
           "read_runs", "run_starts", "scale_check", "scale_summary", "scale_warning", "speed_ratio"]


@dataclass(frozen=True)
class OdometryConfig:
    enabled: bool = True  # measure the scale check (calibration step 9)
    pairs: int = 60  # frame pairs wanted, spread over the moving part of the clip ...
    runs: int = 10  # ... read in at most this many runs (one per group of pictures, from its key frame)
    decode_budget: float = 0.06  # at most this fraction of the clip's frames decoded for them (I/P frames; at least pairs + runs)
    min_speed_mps: float = 3.0  # frames where the trajectory says the car moves at least this fast
    min_motion_m: float = 1.0  # a frame's partner: the first later frame at least this far on (trajectory speed) ...
    max_gap: int = 8  # ... within this many frames
    min_background_frames: int = 6  # in runs of this many frames, the median of their BEV patches (what does not move) is removed
    resolution: float = 0.05  # BEV cell (m)
    x_min: float = 3.0  # BEV patch: ego x in [x_min, x_max] ...
    x_max: float = 16.0
    y_max: float = 6.0  # ... and y in [-y_max, y_max] (m)
    max_shift_m: float = 4.5  # coarse search window (+-): the most the car moves between the frames of a pair ...
    min_shift_m: float = 0.2  # ... and the least (what does not move in the BEV is not the road)
    fine_shift_m: float = 0.15  # fine search window after the coarse motion
    min_psr: float = 7.0  # a match's peak-to-sidelobe ratio at least this
    max_yaw_deg: float = 3.0  # ECC rotations beyond this are not believed
    min_pairs: int = 10  # fewer measured pairs: no verdict
    max_ratio_error: float = 0.10  # |GPS / visual speed - 1| beyond this: a warning (--strict: scale_disagreement)
    # ---- the GPS lag (gps_lag): the time shift that best lines the GPS speed up with the visual one
    max_lag_s: float = 4.0  # searched within +-this
    lag_step_s: float = 0.02  # in steps of this
    min_lag_runs: int = 2  # pairs from at least this many runs (times spread over the clip) ...
    min_lag_sharpness: float = 1.3  # ... and the misfit 0.5 s either side of the best shift at least this x the best: else unobservable
    warn_lag_s: float = 0.5  # an observable lag at least this large: a warning (rerun with --gps-lag)

    def to_json(self) -> dict:
        return asdict(self)

    def registration(self, fine: bool) -> RefineConfig:
        """The :class:`RefineConfig` of the coarse or the fine registration."""
        return RefineConfig(resolution=self.resolution, x_min=self.x_min, x_max=self.x_max, y_max=self.y_max,
                            max_shift_m=self.fine_shift_m if fine else self.max_shift_m, min_psr=self.min_psr,
                            estimate_yaw=fine, max_yaw_deg=self.max_yaw_deg, min_overlap_m2=10.0)


@dataclass(frozen=True)
class PairMotion:
    """The pose of frame ``b`` in frame ``a``'s ego frame, measured on the road."""

    a: int
    b: int
    forward: float  # m
    lateral: float  # m (left)
    yaw: float  # deg (CCW)
    psr: float  # the fine match's peak-to-sidelobe ratio (confidence)
    rotation: bool  # the yaw was measured (ECC converged), else 0 was assumed

    @property
    def distance(self) -> float:
        return math.hypot(self.forward, self.lateral)


class GroundOdometry:
    """The ego motion between frames of one camera (BEV patches cached by frame index)."""

    def __init__(self, K, cam_from_ego, size, hood_rows: int, config: OdometryConfig = OdometryConfig()):
        self.cfg = config
        self.coarse, self.fine = config.registration(False), config.registration(True)
        W, H = int(size[0]), int(size[1])
        self.cam = BevCamera(np.asarray(K, float), np.asarray(cam_from_ego, float), W, H, int(hood_rows), self.coarse)
        self._patches: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._weight = None
        self.background: np.ndarray | None = None  # what does not move in the BEV (set by measure_pairs)
        self.static_weight: np.ndarray | None = None  # 0 where that is strong (a line the car follows), else 1

    def patch(self, index: int, frame: np.ndarray):
        """The BEV patch of frame ``index`` (band-passed grey, valid), computed once."""
        p = self._patches.get(index)
        if p is None:
            p = self._patches[index] = self.cam.patch(frame)
        return p

    def forget(self, before: int) -> None:
        """Drop the patches of frames before ``before``."""
        self._patches = {i: p for i, p in self._patches.items() if i >= before}

    def measure(self, a: int, frame_a: np.ndarray, b: int, frame_b: np.ndarray, yaws=(0.0,)) -> PairMotion | None:
        """The motion from frame ``a`` to the later frame ``b`` (see the module docstring), or None.

        ``yaws``: the rotations (deg, b's heading in a) tried for the coarse match, each on
        ``b``'s patch turned back by it (the coarse match finds translations only: a turn
        of half a degree already blurs its peak); the match with the highest
        peak-to-sidelobe ratio is refined.  The calibration's scale check tries 0 only;
        the visual trajectory (:mod:`bddmap.trajectory.visual`) the turn rate so far and
        its neighbours."""
        pa, pb = self.patch(a, frame_a), self.patch(b, frame_b)
        if self.background is not None:
            pa, pb = (pa[0] - self.background, pa[1]), (pb[0] - self.background, pb[1])
        if self.static_weight is not None:
            pa, pb = (pa[0] * self.static_weight, pa[1]), (pb[0] * self.static_weight, pb[1])
        tried = [(float(y), self._coarse(pa, pb, float(y))) for y in yaws]
        ok = [(y, c) for y, c in tried if c is not None]
        if not ok:
            return None
        y_best, best = max(ok, key=lambda t: t[1][1])
        k = [y for y, _ in tried].index(y_best)
        if 0 < k < len(tried) - 1 and tried[k - 1][1] is not None and tried[k + 1][1] is not None:
            # evenly spaced turns: the peak of the parabola through the best ratio and its neighbours
            step = tried[k + 1][0] - y_best
            if step > 0 and abs(y_best - tried[k - 1][0] - step) < 1e-9:
                off = parabola_peak_offset(tried[k - 1][1][1], best[1], tried[k + 1][1][1])
                refined = self._coarse(pa, pb, y_best + off * step) if abs(off) > 0.05 else None
                best = refined if refined is not None and refined[1] >= best[1] else best
        P = best[0]
        m1 = register_pair(b, a, pb, pa, P, np.zeros(3), self.fine)
        if m1 is None:
            return None
        # b's patch, carried by P, matches a's after the rigid map W(x) = R(th)(x - c) + c + s (metric, a's
        # ego frame): b's true pose T = W^-1 P, i.e. T(0) = R(-th)(P(0) - c - s) + c, heading P's - th
        th = float(m1.yaw) if m1.yaw is not None else 0.0
        c, s = m1.centre_world, m1.shift_world
        ct, st = math.cos(th), math.sin(th)
        d = P[:2] - c - s
        t = np.array([ct * d[0] + st * d[1], -st * d[0] + ct * d[1]]) + c
        return PairMotion(a=a, b=b, forward=float(t[0]), lateral=float(t[1]), yaw=math.degrees(P[2] - th),
                          psr=float(m1.psr), rotation=m1.yaw is not None)

    def _coarse(self, pa, pb, yaw_deg: float):
        """The coarse pose (x, y, yaw rad) of b in a with b's heading ``yaw_deg``, and its
        peak-to-sidelobe ratio; None without a clear peak inside the search window."""
        cfg = self.cfg
        r = 2.0 * cfg.resolution  # the coarse match on 2x downsampled patches (4x cheaper)
        if self._weight is None:
            self._weight = cv2.pyrDown(feather(self.cam.valid, 0.5 / cfg.resolution))
        img_b = pb[0]
        th = math.radians(yaw_deg)
        if th:  # b's patch as seen with a's heading (turned by th about b's ego origin)
            E = ego_from_bev(self.coarse)
            c, s = math.cos(th), math.sin(th)
            M = np.linalg.inv(E) @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ E
            img_b = cv2.warpAffine(img_b, M[:2], (img_b.shape[1], img_b.shape[0]), flags=cv2.INTER_LINEAR)
        m0 = phase_correlate(cv2.pyrDown(pa[0]), cv2.pyrDown(img_b), cfg.max_shift_m / r, self._weight,
                             min_shift=cfg.min_shift_m / r)
        if m0 is None or m0.psr < cfg.min_psr:
            return None
        norm, lim = float(np.hypot(*m0.shift)), cfg.max_shift_m / r - 1.0
        if norm < cfg.min_shift_m / r + 1.0 or np.abs(m0.shift).max() > lim:  # on the edge of the search: no peak
            return None
        # pb(p) ~ pa(p - shift): the road came shift (cells, x forward / y left) nearer
        return np.array([-m0.shift[0] * r, -m0.shift[1] * r, th]), float(m0.psr)


def frame_pairs(indices, speed, fps: float, config: OdometryConfig = OdometryConfig()) -> list[tuple[int, int]]:
    """Pairs ``(a, b)`` of the given frame indices: each frame whose trajectory speed is at
    least ``min_speed_mps`` with the first later frame at least ``min_motion_m`` on (by
    that speed) and at most ``max_gap`` frames away."""
    idx = sorted(set(int(i) for i in indices))
    speed = np.asarray(speed, float)
    out = []
    for k, a in enumerate(idx):
        v = float(speed[min(a, len(speed) - 1)]) if len(speed) else 0.0
        if not v >= config.min_speed_mps:
            continue
        gap = max(1, math.ceil(config.min_motion_m * fps / v))
        for b in idx[k + 1:]:
            if b - a > config.max_gap:
                break
            if b - a >= gap:
                out.append((a, b))
                break
    return out


def measure_pairs(frames: dict, pairs, odometry: GroundOdometry, quiet: bool = True) -> list[PairMotion]:
    """Measure ``pairs`` ((a, b) frame indices) on ``frames`` {index: image}.

    The frames come in runs (indices at most ``max_gap`` apart); in a run of at least
    ``min_background_frames`` frames, the median of their BEV patches is what does
    not move with the road (H.264 skip blocks on faint asphalt, a lead car at constant
    distance, the hood's edge): it is removed from each before matching.
    """
    cfg = odometry.cfg
    runs: list[list[int]] = []
    for i in sorted({i for p in pairs for i in p}):
        if runs and i - runs[-1][-1] <= cfg.max_gap:
            runs[-1].append(i)
        else:
            runs.append([i])
    run_of = {i: k for k, run in enumerate(runs) for i in run}
    out = []
    with progress(total=len(pairs), desc="odometry", quiet=quiet, unit="pair") as bar:
        for k, run in enumerate(runs):
            odometry.forget(before=run[0])
            odometry.background = None
            if cfg.min_background_frames and len(run) >= cfg.min_background_frames:
                odometry.background = np.median([odometry.patch(i, frames[i])[0] for i in run], axis=0)
            for a, b in pairs:
                if run_of[a] == k and run_of[b] == k:
                    m = odometry.measure(a, frames[a], b, frames[b])
                    bar.update(1)
                    if m is not None:
                        out.append(m)
    return sorted(out, key=lambda m: m.a)


def run_starts(keyframes, n_frames: int, moving: np.ndarray, config: OdometryConfig = OdometryConfig()):
    """(start, stop) of the groups of pictures to read runs from: those holding moving
    frames, at most ``runs`` of them spread over the clip."""
    kf = sorted(int(k) for k in keyframes) or [0]
    if kf[0] != 0:
        kf = [0] + kf
    gops = [(k, e) for k, e in zip(kf, kf[1:] + [n_frames]) if moving[k:e].any()]
    if len(gops) > config.runs:
        sel = np.unique(np.linspace(0, len(gops) - 1, config.runs).round().astype(int))
        gops = [gops[j] for j in sel]
    return gops


def read_runs(sampler, trajectory, n_frames: int, config: OdometryConfig = OdometryConfig(), have=()):
    """Decode runs of moving I/P frames for the odometry -> ({index: grey frame}, frames decoded).

    ``sampler`` a ``bddmap.calibration.candidates._FrameSampler``; ``trajectory`` its
    ``speed`` and ``moving`` per frame; ``have`` frames already decoded (index, image),
    used too.  Each run starts at the key frame of a group of pictures with moving
    frames (no seek beyond it), and yields about ``pairs / runs + 1`` frames; all runs
    together decode at most ``decode_budget`` x the clip's frames.
    """
    n = min(n_frames, len(sampler))
    speed = np.asarray(trajectory.speed, float)[:n]
    moving = np.zeros(n, bool)
    moving[: len(speed)] = (speed >= config.min_speed_mps) & np.asarray(trajectory.moving, bool)[: len(speed)]
    frames = {int(i): img for i, img in have if 0 <= int(i) < n}
    gops = run_starts(sampler.keyframes, n, moving, config)
    if not gops:
        return frames, 0
    budget = max(config.pairs + len(gops), int(config.decode_budget * n))
    per_run = math.ceil(config.pairs / len(gops)) + 1
    start_decoded = sampler.decoded
    for left, (k, e) in zip(range(len(gops), 0, -1), gops):
        share = max(2, (budget - (sampler.decoded - start_decoded)) // left)
        for i, img, _ in sampler.read_chunk(k, e, moving, 1, per_run, share):
            frames.setdefault(int(i), img.copy())
    return frames, sampler.decoded - start_decoded


# =========================================================================== the scale check
def speed_ratio(motions, speed, fps: float, config: OdometryConfig = OdometryConfig()) -> dict:
    """GPS against visual ground speed over the measured pairs.

    Per pair: the trajectory's mean speed over its frames (trapezoid) over the visual
    speed (distance / time).  Returns the record of ``calibration.json``'s
    ``quality.gps_to_visual_speed`` without the height and cost fields: ``median``,
    ``iqr`` (75th - 25th percentile), ``mad`` (1.4826 MAD) of the ratio, the median GPS
    and visual speeds, ``pairs``, ``agrees`` (|median - 1| <= ``max_ratio_error``; None
    with fewer than ``min_pairs`` pairs) and ``why``.
    """
    speed = np.asarray(speed, float)
    ratios, v_gps, v_vis = [], [], []
    for m in motions:
        gap = m.b - m.a
        if m.b >= len(speed) or gap <= 0 or m.distance <= 0:
            continue
        g = float(np.trapezoid(speed[m.a: m.b + 1]) / gap)
        v = m.distance * fps / gap
        ratios.append(g / v)
        v_gps.append(g)
        v_vis.append(v)
    n = len(ratios)
    out = {"median": None, "iqr": None, "mad": None, "gps_speed_mps": None, "visual_speed_mps": None, "pairs": n,
           "max_error": config.max_ratio_error, "agrees": None}
    if n < config.min_pairs:
        return {**out, "why": f"only {n} frame pairs measured (need {config.min_pairs})"}
    r = np.asarray(ratios)
    med = float(np.median(r))
    q25, q75 = np.percentile(r, [25, 75])
    out.update(median=round(med, 4), iqr=round(float(q75 - q25), 4), mad=round(float(1.4826 * np.median(np.abs(r - med))), 4),
               gps_speed_mps=round(float(np.median(v_gps)), 3), visual_speed_mps=round(float(np.median(v_vis)), 3),
               agrees=bool(abs(med - 1.0) <= config.max_ratio_error))
    return {**out, "why": "ok" if out["agrees"] else f"GPS / visual speed {med:.2f} is off by more than {100 * config.max_ratio_error:g} %"}


def gps_lag(motions, speed, fps: float, config: OdometryConfig = OdometryConfig()) -> dict:
    """The lag of the GPS behind the video, from the measured pairs: the shift ``d`` (s) for which the
    trajectory's speed at ``t + d`` best matches the visual speed at ``t`` (a lagging receiver stamps
    at ``t`` what happened at ``t - lag``, so ``d`` = lag > 0).

    For each ``d`` in +-``max_lag_s`` (steps of ``lag_step_s``): the mean absolute difference between
    each pair's visual speed and the trajectory's speed at the pair's middle + ``d`` (clamped at the
    clip's ends), the latter times their median ratio (a scale error is the scale check's, not a
    lag), over the median visual speed.  The best ``d`` counts only when the pairs come from at least
    ``min_lag_runs`` runs (times spread over the clip) and the misfit 0.5 s either side is at least
    ``min_lag_sharpness`` x the best: a speed that hardly changes over the pairs says nothing about a
    lag.  (The heading was tried as a second signal and made it worse: the trajectory smoother's own
    heading lag on curves dominates.)  Returns ``quality.gps_lag``: ``seconds`` (None when not
    observable), ``observable``, ``best_s``, ``sharpness``, ``pairs``, ``runs``, ``max_s``, ``why``.
    """
    cfg = config
    speed = np.asarray(speed, float)
    n = len(speed)
    ms = [m for m in motions if m.b < n and m.b > m.a and m.distance > 0]
    out = {"seconds": None, "observable": False, "best_s": None, "sharpness": None, "pairs": len(ms), "runs": 0,
           "max_s": cfg.max_lag_s}
    if len(ms) < cfg.min_pairs:
        return {**out, "why": f"only {len(ms)} frame pairs measured (need {cfg.min_pairs})"}
    a = np.array([m.a for m in ms], float)
    b = np.array([m.b for m in ms], float)
    v_vis = np.array([m.distance * fps / (m.b - m.a) for m in ms])  # m/s over each pair
    runs = int(np.count_nonzero(np.diff(np.sort(a)) > cfg.max_gap) + 1)
    out["runs"] = runs
    frames = np.arange(n, dtype=float)
    mid = (a + b) / 2.0
    shifts = np.arange(-cfg.max_lag_s, cfg.max_lag_s + 1e-9, cfg.lag_step_s)
    misfit = np.empty(len(shifts))
    v_scale = max(float(np.median(v_vis)), 0.5)
    for k, d in enumerate(shifts):
        g = np.interp(mid + d * fps, frames, speed)  # the GPS speed d later (clamped at the clip's ends)
        ratio = float(np.median(v_vis / np.maximum(g, 0.1)))
        misfit[k] = np.mean(np.abs(v_vis - ratio * g)) / v_scale
    i = int(np.argmin(misfit))
    half = int(round(0.5 / cfg.lag_step_s))
    side = min(misfit[max(i - half, 0)], misfit[min(i + half, len(misfit) - 1)])
    sharp = float(side / max(misfit[i], 1e-9))
    best = float(shifts[i])
    out.update(sharpness=round(sharp, 3), best_s=round(best, 2))
    if runs < cfg.min_lag_runs:
        return {**out, "why": f"pairs from {runs} runs only (need {cfg.min_lag_runs})"}
    if sharp < cfg.min_lag_sharpness:
        return {**out, "why": "not observable: the speed changes too little over the measured pairs"}
    if abs(best) >= cfg.max_lag_s - cfg.lag_step_s:
        return {**out, "why": f"no clear lag within +-{cfg.max_lag_s:g} s"}
    return {**out, "seconds": round(best, 2), "observable": True, "why": "ok"}


def lag_warning(rec: dict | None, config: OdometryConfig = OdometryConfig()) -> str | None:
    """The one-line warning of a ``quality.gps_lag`` record with a lag of at least ``warn_lag_s``, else None."""
    if not rec or not rec.get("observable") or rec.get("seconds") is None or abs(rec["seconds"]) < config.warn_lag_s:
        return None
    d, applied = rec["seconds"], float(rec.get("applied_s") or 0.0)
    done = f" beyond the --gps-lag {applied:g} given" if applied else ""
    return (f"the GPS {'lags' if d > 0 else 'leads'} the video by about {abs(d):.1f} s{done} (the speed of "
            f"{rec['pairs']} frame pairs against the camera's): every pose is off by that time along the track; "
            f"rerun with --gps-lag {round(applied + d, 2):g} --force")


def quality_warnings(quality: dict | None) -> list[str]:
    """The warnings of a calibration's ``quality`` block (height, scale, then lag), one line each."""
    q = quality or {}
    return [w for w in ((q.get("height") or {}).get("warning"), scale_warning(q.get("gps_to_visual_speed")),
                        lag_warning(q.get("gps_lag"))) if w]


def scale_check(sampler, trajectory, n_frames: int, K, cam_from_ego, size, hood_rows: int, have=(),
                config: OdometryConfig = OdometryConfig(), quiet: bool = True) -> tuple[dict, dict]:
    """Read the runs (:func:`read_runs`), measure the pairs at the camera height of
    ``cam_from_ego`` and compare with the trajectory: its speed (:func:`speed_ratio`, with
    ``frames_decoded`` and ``seconds``) and its timing (:func:`gps_lag`)."""
    t0 = time.perf_counter()
    frames, decoded = read_runs(sampler, trajectory, n_frames, config, have)
    fps = float(trajectory.fps)
    odo = GroundOdometry(K, cam_from_ego, size, hood_rows, config)
    motions = measure_pairs(frames, frame_pairs(frames, trajectory.speed, fps, config), odo, quiet)
    rec = speed_ratio(motions, trajectory.speed, fps, config)
    lag = gps_lag(motions, trajectory.speed, fps, config)
    return {**rec, "frames_decoded": int(decoded), "seconds": round(time.perf_counter() - t0, 4)}, lag


def scale_summary(rec: dict | None) -> str:
    """The summary-line words of a ``quality.gps_to_visual_speed`` record."""
    if not rec:
        return "no scale check"
    if rec.get("median") is None:
        return f"no scale check ({rec.get('why')})"
    return f"GPS / visual speed {rec['median']:.2f} (IQR {rec['iqr']:.2f}, {rec['pairs']} frame pairs)"


def scale_warning(rec: dict | None, strict: bool = False) -> str | None:
    """The one-line warning of a ``quality.gps_to_visual_speed`` record that disagrees, else None."""
    if not rec or rec.get("agrees") is not False:
        return None
    src = {"user": "--height", "lane_width": "the lane-width prior"}.get(rec.get("height_source"), rec.get("height_source"))
    text = (f"the GPS speed ({rec['gps_speed_mps']:.1f} m/s) is {rec['median']:.2f} x the road speed the camera sees "
            f"({rec['visual_speed_mps']:.1f} m/s at a camera height of {rec['height']:.2f} m from {src}): the focal length, "
            f"the camera height or the GPS speed is wrong, and maps drawn with it are off by that factor")
    return text if strict else text + " (--strict rejects such a clip)"
