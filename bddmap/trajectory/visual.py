"""A trajectory from the camera alone, for clips without GPS (``--no-gps``).

The ground-plane visual odometry of :mod:`bddmap.calibration.odometry` chained over
the whole clip, at the calibration's camera (its height, so the map's scale, comes
from ``--height`` or the lane-width prior: nothing else measures it without GPS):

1. **Frames**: one decode of the video, every ``round(fps / rate_hz)``-th frame (the
   samples), each warped to its BEV patch (grey, band-passed), as the chain reaches it;
   patches behind the reference and the background window are dropped (memory does
   not grow with the clip).
2. **Pairs**: two patches ``max_hold_s`` apart or more that hardly differ
   (``_stillness`` below ``still_ratio``) are a camera standing still: zero motion,
   measured (over 0.1 s a creeping car looks still too).  Otherwise what does not move
   with the road (the hood's edge, H.264 skip blocks, a lead car, a line the car
   follows) is the median of ``background_window`` samples ``background_stride``
   apart about the later one; it is removed from both, and where it is strong
   (``static_level``) they are weighted down; then the pair is matched
   (:meth:`GroundOdometry.measure`) trying the turn so far and ``yaw_offsets_deg``
   about it for the coarse match.
3. **Chain**: each sample is matched against the last sample that was matched (the
   *reference*).  A match is believed only when it is a car's motion: forward,
   hardly sideways, its turn rate and speed changing smoothly (``_plausible``;
   a lead car, oncoming traffic at a stop, repeated patterns give false peaks).  A
   sample that does not match keeps the reference (a slow car moves too little to
   see) until the reference is ``max_hold_s`` old; then the span is carried on at
   the last measured velocity for at most ``max_carry_s`` after that match (at
   speed the road matches; a long run of misses is a stop), and counted as
   unmeasured.  Each matched pair's turn rate is then replaced by the median of
   ``smooth_pairs`` about it.
4. **Poses**: the chained poses at the samples, linearly interpolated to every frame
   (yaw unwrapped); speed = path length per time (centred over +-0.5 s); ``moving``
   above ``moving_speed_mps``.

World frame: the first frame's ego frame (x forward, y left, yaw 0), no geodetic
origin (``geo_origin`` null in every product).  The report says what was measured:
``source`` ``visual_odometry``, the pairs matched, the fraction of the clip's time
covered by matches, the height and where it came from.  A clip whose road gives
matches (or stillness) for less than ``min_measured_fraction`` of its time is
rejected ``no_visual_motion``; one that travels less than ``min_distance_m``
``stationary``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import cv2
import numpy as np

from ..calibration.odometry import GroundOdometry, OdometryConfig, PairMotion
from ..core.errors import RejectedClip
from ..core.products import Calibration, Trajectory
from ..core.progress import progress
from ..core.video import VideoReader
from .config import TrajectoryConfig

__all__ = ["VisualConfig", "chain_poses", "visual_summary", "visual_trajectory"]

STAGE = "trajectory"

#: the matcher's settings for the chain: a wider fine search and a lower peak ratio than the
#: calibration's scale check (which can afford to drop a pair; the chain has to carry a gap on),
#: tuned on synth seeds 50-53 (scripts/bench_odometry.py --no-gps)
ODOMETRY = OdometryConfig(fine_shift_m=0.3, min_psr=5.0)


@dataclass(frozen=True)
class VisualConfig:
    rate_hz: float = 10.0  # frames matched per second of video
    yaw_offsets_deg: tuple = (-1.0, -0.5, 0.0, 0.5, 1.0)  # coarse turns tried about the predicted one
    background_window: int = 15  # the median of this many samples about the one matched ...
    background_stride: int = 2  # ... this many apart (3 s: the road moves on between them) is what does not move with it
    background_every: int = 3  # recomputed every this many samples
    static_level: float = 10.0  # where the blurred |background| reaches this, the patches are weighted 0 (0: off)
    max_hold_s: float = 0.5  # an unmatched reference older than this: the span is carried on (or stopped)
    min_measured_fraction: float = 0.4  # [no_visual_motion] matched time / time of the clip
    min_background: int = 5  # fewer samples: no background removed
    # ---- a match is believed when it is a car's motion (else a false peak)
    max_reverse_m: float = 0.1  # backwards at most this (reversing is not modelled)
    max_lateral_ratio: float = 0.1  # |lateral| <= ratio x |forward| + max_lateral_m
    max_lateral_m: float = 0.1
    max_yaw_jump_deg: float = 0.4  # |yaw - the turn so far at its rate| <= this + max_yaw_accel_deg_s2 x the pair's
    max_yaw_accel_deg_s2: float = 30.0  # time x the time since the last match (a turn rate changes smoothly)
    max_yaw_rate_deg_s: float = 30.0  # the turn rate predicted for the next match at most this
    max_speed_jump_mps: float = 1.5  # |speed - the last measured| <= this + max_accel_mps2 x the time since that match
    max_accel_mps2: float = 4.0
    max_accel_s: float = 2.0  # ... checked up to this long after the last match (then the speed is not known)
    still_ratio: float = 0.3  # patches that differ less than this (_stillness): the camera stands still (0: off)
    smooth_pairs: int = 5  # each pair's turn rate: the median of this many matched pairs about it (1: as measured)
    max_carry_s: float = 2.0  # an unmatched span is carried at the last velocity for at most this long (then: stopped)

    def to_json(self) -> dict:
        return asdict(self)


def _compose(pose: np.ndarray, forward: float, lateral: float, yaw_deg: float) -> np.ndarray:
    """The world pose of a motion (forward, lateral m, yaw deg) made from ``pose`` (x, y, yaw rad)."""
    x, y, th = pose
    c, s = math.cos(th), math.sin(th)
    return np.array([x + c * forward - s * lateral, y + s * forward + c * lateral, th + math.radians(yaw_deg)])


def _plausible(m, predicted, dt: float, since: float | None, config: VisualConfig) -> bool:
    """A car moves forward, hardly sideways, turns smoothly and changes its speed by little: a match
    that says otherwise is a false peak (a lead car, cross traffic at a stop, a repeated pattern).
    ``predicted``: the motion over the pair at the last measured rate; ``dt`` the pair's time;
    ``since`` the time since the last match (None before the first)."""
    if m.forward < -config.max_reverse_m:
        return False
    if abs(m.lateral) > config.max_lateral_ratio * abs(m.forward) + config.max_lateral_m:
        return False
    # the speed's change: after a long gap nothing is known of it (and a wrong first match must not lock the chain)
    if since is not None and since <= config.max_accel_s and abs(m.forward - predicted[0]) / dt > (
            config.max_speed_jump_mps + config.max_accel_mps2 * since):
        return False
    turn = config.max_yaw_jump_deg + config.max_yaw_accel_deg_s2 * dt * min(since if since is not None else 1.0,
                                                                           config.max_accel_s)
    return abs(m.yaw - predicted[2]) <= turn


def chain_poses(indices, measure, fps: float, config: VisualConfig = VisualConfig()):
    """Chain the pair motions of the sample frames ``indices`` (increasing).

    ``measure(ref, i, yaws)`` returns a ``PairMotion`` of frame ``i`` in frame ``ref`` or
    None.  Returns (poses {index: (x, y, yaw)}, {"pairs", "tried", "measured_s"}).
    """
    idx = [int(i) for i in indices]
    ref, rate = idx[0], np.zeros(3)  # the last measured motion per frame (forward, lateral, yaw deg)
    last = None  # the frame of the last match
    pairs = tried = 0
    measured = 0.0
    hold = max(1, int(round(config.max_hold_s * fps)))
    carry = int(round(config.max_carry_s * fps))

    def carried(a: int, b: int) -> np.ndarray:
        """The motion from a to b at the last rate, for at most max_carry_s after the last match."""
        if last is None:
            return np.zeros(3)
        return rate * max(0, min(b, last + carry) - max(a, last))

    steps = []  # (from, to, forward, lateral, yaw deg, measured)
    for i in idx[1:]:
        gap = i - ref
        tried += 1
        m = measure(ref, i, tuple(rate[2] * gap + o for o in config.yaw_offsets_deg))
        since = None if last is None else (i - last) / fps
        if m is not None and not _plausible(m, rate * gap, gap / fps, since, config):
            m = None
        if m is not None:
            steps.append((ref, i, m.forward, m.lateral, m.yaw, True))
            rate = np.array([m.forward, m.lateral, m.yaw]) / gap
            lim = config.max_yaw_rate_deg_s / fps
            rate[2] = float(np.clip(rate[2], -lim, lim))
            pairs += 1
            measured += gap / fps
            ref = last = i
        elif gap >= hold:  # carried on at the last velocity for a while (then stopped)
            steps.append((ref, i, *carried(ref, i), False))
            ref = i
    if ref != idx[-1]:
        steps.append((ref, idx[-1], *carried(ref, idx[-1]), False))
    return _recompose(steps, idx[0], config.smooth_pairs), {"pairs": pairs, "tried": tried, "measured_s": measured}


def _recompose(steps, first: int, k: int) -> dict:
    """The poses of the chained steps, each measured step's turn rate replaced by the median of
    the ``k`` measured steps about it (a car's turn rate changes smoothly; one pair's rotation,
    measured on a few metres of road, is the noisiest of its three figures)."""
    rates = np.array([s[4] / (s[1] - s[0]) for s in steps if s[5]])
    j = 0
    poses = {first: np.zeros(3)}
    for a, b, fwd, lat, yaw, measured in steps:
        if measured:
            if k > 1 and len(rates):
                lo, hi = max(0, j - k // 2), min(len(rates), j + k // 2 + 1)
                yaw = float(np.median(rates[lo:hi])) * (b - a)
            j += 1
        poses[b] = _compose(poses[a], fwd, lat, yaw)
    return poses


def _stillness(pa, pb) -> float:
    """How much two BEV patches differ where both see the road: the median |difference| over the median
    |value| (band-passed grey).  A camera that stands still sees the same road (about 0.1, the codec's
    noise); one that moves sees it move (over 0.1 s: 0.2-0.4 at 1-3 m/s, 0.45 and more from 5 m/s on
    synthetic clips; over the 0.5 s a still verdict needs, more).  ``static_weight`` is not applied: the
    median is robust to a hood edge or an overlay."""
    m = pa[1] & pb[1]
    if not m.any():
        return float("inf")
    return float(np.median(np.abs(pa[0][m] - pb[0][m])) / max(float(np.median(np.abs(pa[0][m]))), 1e-6))


class _Samples:
    """The samples' BEV patches, decoded as the chain needs them and dropped behind it: a clip of any
    length holds only the background window and the reference (``GroundOdometry`` keeps them)."""

    def __init__(self, reader: VideoReader, n: int, step: int, odo: GroundOdometry):
        self.idx = list(range(0, n, step))
        self.pos = {i: k for k, i in enumerate(self.idx)}
        self._frames = reader.iter_frames(0, n, step)
        self._next = 0  # the next sample to decode
        self.odo = odo

    def need(self, k: int) -> None:
        """Decode the samples up to position ``k`` (clamped to the last)."""
        k = min(k, len(self.idx) - 1)
        while self._next <= k:
            i, frame = next(self._frames)
            self.odo.patch(i, cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
            self._next += 1

    def patch(self, i: int):
        return self.odo.patch(i, None)


def visual_trajectory(video, cal: Calibration, fps: float, frame_count: int,
                      config: TrajectoryConfig = TrajectoryConfig(), visual: VisualConfig = VisualConfig(),
                      odometry: OdometryConfig = ODOMETRY, quiet: bool = True) -> Trajectory:
    """The trajectory of a clip without GPS (module docstring).  Raises ``RejectedClip``
    (stage ``trajectory``: ``too_short``, ``no_visual_motion``, ``stationary``)."""
    n = int(frame_count)
    duration = n / fps if fps > 0 else 0.0
    report: dict = {"source": "visual_odometry", "duration_s": round(duration, 3), "gps_lag_s": 0.0,
                    "height_m": round(float(cal.camera_height), 4),
                    "height_source": cal.method.get("height_source", "lane_width")}
    if n < 2 or duration < config.min_duration_s:
        raise RejectedClip(f"the video lasts {duration:.1f} s, less than {config.min_duration_s:g} s",
                           reason="too_short", stage=STAGE, details=report)
    step = max(1, int(round(fps / visual.rate_hz)))
    hood = 0 if cal.hood_v is None else cal.height_px - int(cal.hood_v)
    odo = GroundOdometry(cal.K, cal.camera_from_ego, (cal.width, cal.height_px), hood, odometry)
    with VideoReader(video, frame_count=n) as reader:
        samples = _Samples(reader, n, step, odo)
        measure = _pair_measure(samples, visual, max(1, int(round(visual.max_hold_s * fps))))
        with progress(total=len(samples.idx) - 1, desc="visual odometry", quiet=quiet, unit="pair") as bar:
            def counted(a, b, yaws):
                bar.update(1)
                return measure(a, b, yaws)
            poses, stats = chain_poses(samples.idx, counted, fps, visual)
    return _trajectory(poses, n, fps, stats, duration, report, config, visual)


def _pair_measure(samples: _Samples, visual: VisualConfig, hold: int):
    """``measure(a, b, yaws)`` of the chain: stillness over a held reference, else the background about
    ``b`` removed and the pair matched (module docstring, step 2)."""
    odo, idx, pos = samples.odo, samples.idx, samples.pos
    half = visual.background_window // 2 * visual.background_stride
    backgrounds: dict[int, tuple] = {}

    def background(k0: int):
        """(median, static weight) of the samples ``background_stride`` apart within the window about k0."""
        if k0 not in backgrounds:
            win = idx[max(0, k0 - half): k0 + half + 1: visual.background_stride]
            bg = np.median(np.stack([samples.patch(i)[0] for i in win]), axis=0) if len(win) >= visual.min_background else None
            w = None
            if bg is not None and visual.static_level:  # a line the car follows: no evidence of motion, only of standing still
                strong = cv2.GaussianBlur(np.abs(bg), (0, 0), 2.0)
                w = np.clip(1.0 - strong / visual.static_level, 0.0, 1.0).astype(np.float32)
            backgrounds.clear()  # (the chain only moves on)
            backgrounds[k0] = (bg, w)
        return backgrounds[k0]

    def measure(a, b, yaws):
        kb = pos[b]
        k0 = kb - kb % visual.background_every
        samples.need(max(kb, k0 + half))
        # nothing before the reference or the window is needed again (both only move on)
        odo.forget(before=idx[max(0, min(pos[a], k0 - half))])
        # standing still: judged over a held reference only (0.1 s of a creeping car look still too)
        if visual.still_ratio and b - a >= hold and _stillness(samples.patch(a), samples.patch(b)) < visual.still_ratio:
            return PairMotion(a=a, b=b, forward=0.0, lateral=0.0, yaw=0.0, psr=float("inf"), rotation=True)
        odo.background, odo.static_weight = background(k0)
        return odo.measure(a, None, b, None, yaws=yaws)

    return measure


def _trajectory(poses: dict, n: int, fps: float, stats: dict, duration: float, report: dict,
                config: TrajectoryConfig, visual: VisualConfig) -> Trajectory:
    """Interpolate the chained poses to every frame, check and report them."""
    k = np.array(sorted(poses), float)
    P = np.array([poses[int(i)] for i in k])
    f = np.arange(n, dtype=float)
    x, y, yaw = (np.interp(f, k, P[:, j]) for j in range(3))
    step = np.hypot(np.diff(x), np.diff(y))
    s = np.concatenate([[0.0], np.cumsum(step)])
    half = max(1, int(round(0.5 * fps)))
    lo, hi = np.clip(np.arange(n) - half, 0, n - 1), np.clip(np.arange(n) + half, 0, n - 1)
    speed = (s[hi] - s[lo]) * fps / np.maximum(hi - lo, 1)
    moving = speed > config.moving_speed_mps
    distance = float(s[-1])
    frac = stats["measured_s"] / max(duration, 1e-9)
    report.update(pairs_matched=stats["pairs"], pairs_tried=stats["tried"], measured_fraction=round(frac, 3),
                  distance_travelled_m=round(distance, 2), mean_speed_mps=round(float(speed.mean()), 3),
                  max_speed_mps=round(float(speed.max()), 3), moving_fraction=round(float(moving.mean()), 3),
                  max_displacement_m=round(float(np.hypot(x - x[0], y - y[0]).max()), 2))
    if frac < visual.min_measured_fraction:
        raise RejectedClip(
            f"the road's texture gave the camera's motion for {100 * frac:.0f} % of the clip ({stats['pairs']} of "
            f"{stats['tried']} frame pairs matched, at least {100 * visual.min_measured_fraction:g} % needed): the "
            f"camera sees no road texture, or what it sees moves on its own", reason="no_visual_motion", stage=STAGE, details=report)
    if distance < config.min_distance_m:
        raise RejectedClip(f"the camera travels {distance:.1f} m during the clip (less than {config.min_distance_m:g} m): "
                           "nothing to map", reason="stationary", stage=STAGE, details=report)
    return Trajectory(fps=float(fps), start_ms=0.0, origin=None, t=f / fps, x=x, y=y,
                      yaw=np.arctan2(np.sin(yaw), np.cos(yaw)), speed=speed, moving=moving, report=report)


def visual_summary(report: dict) -> str:
    """The summary words of a visual trajectory's report."""
    src = {"user": "--height", "lane_width": "the lane-width prior"}.get(report.get("height_source"), report.get("height_source"))
    return (f"trajectory from the camera: {report.get('distance_travelled_m', 0):.0f} m travelled, "
            f"{report.get('pairs_matched')} of {report.get('pairs_tried')} frame pairs matched "
            f"({100 * report.get('measured_fraction', 0):.0f} % of the clip), scale from a camera height of "
            f"{report.get('height_m', float('nan')):.2f} m ({src}); no geographic position")
