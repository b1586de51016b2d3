"""The calibration stage: intrinsics, mount yaw/pitch (roll 0) and camera height of one clip.

Method (paper appendix A.2, "BDD-Map Annotation Pipeline"; the decisions are
recorded here, the output in ``data_spec/schemas/calibration.schema.json``):

1. **Intrinsics**: f = 700 px at 1280 px width, scaled with the width (``--focal``
   overrides; ``--focal auto``: step 10), principal point at the image centre, no
   distortion (``geometry.image_from_camera``).
2. **Key-frame candidates** (cheap on purpose: the stage may cost at most a fifth of
   one decode of the clip).  Frames where the trajectory says the car moves
   (speed >= ``min_speed_mps``) on a straight path (net heading change over
   +-``yaw_rate_window_s`` below ``max_yaw_rate_deg_s``: the 1 Hz GPS heading is too
   noisy for a frame-to-frame yaw rate).  The video is read with PyAV from its *key
   frames* (I-frames): one seek per group of pictures, B-frames skipped
   (``skip_frame = BIDIR``: no frame references them), I/P frames at least
   ``candidate_step`` apart as candidates, at most ``max_candidates`` spread over the
   groups and ``decode_budget`` x the clip's frames decoded.  Grey (Y plane) frames
   only: no colour conversion.  With ``--lanes FILE`` nothing is decoded: the file's
   frames (``candidate_step`` apart, spread over the clip) are the candidates.  Too few
   key frames from the video: a second look at ``candidates_retry`` x as many
   candidates and budget (:func:`_calibrate`; kept only where step 9 does not
   contradict it, :func:`_trusted`).
3. **Lane lines** per candidate: :class:`bddmap.calibration.lane_detector.LaneDetector` (or the file),
   the ego lane's left and right line, each fitted by a straight image line.  The
   built-in detector's road rows start below the horizon its first six frames show,
   and above the hood (:func:`bddmap.calibration.hood.estimate_hood` on candidates spread over the clip).
4. **Key frames**: both lines confident, one on each side of the image centre,
   straight (largest deviation of the polyline from its line fit), meeting in a
   vanishing point in the plausible range; the lane as wide (relative to the
   vanishing point's height above the bottom row) as the narrowest width that
   recurs among the candidates (a missed dashed line, replaced by the next line out,
   makes a pair span two lanes: ``key_frames._ego_lane_width``); and the car's lateral
   position in its lane stable over neighbouring candidates (no lane change).  Pairs of a
   painted line and the road's edge (the built-in detector's fallback on a side without
   paint: a lane bounded by a curb) count only when the painted key frames are too few
   and agree with them (:func:`_key_frames`).
5. **Per key frame: the paper's procedure.**  Start from yaw = pitch = 0; cast both
   lines into the BEV (ground plane, ``image_from_ego_ground``); yaw = the rotation
   that turns the lines' axis of symmetry (the bisector of their directions) onto
   the vertical (ego x) axis; then adjust pitch (a 1-D root finder, Brent) until the
   two lines are parallel; repeat the yaw step at the new pitch until nothing changes
   (2-3 rounds).  At convergence the two lines are parallel and symmetric about the
   vertical axis in the BEV.  This equals the closed form of the lines' vanishing
   point (u, v): pitch = atan((cy - v) / f), yaw = atan((u - cx) cos(pitch) / f) --
   :func:`bddmap.calibration.bev_solve.solve_closed_form` is kept to test that.
6. **Car heading in its lane.**  The lines give the camera's yaw relative to the
   *lane*; the mount yaw is relative to the *car*, which wanders in its lane.  The
   car's heading relative to the lane is the slope of its lateral offset against
   the distance travelled (``key_frames._heading_correction``: key frames within
   +-``heading_window_s``, distances from the trajectory's speed); it is subtracted
   from each key frame's yaw (``heading_correction``).
   **Combine**: the median over key frames, after rejecting key frames farther than
   ``mad_k`` robust standard deviations (1.4826 MAD, at least ``mad_floor_deg``)
   from it in yaw or pitch; spread = 1.4826 MAD of the inliers.
7. **Camera height**, in this order: given (``--height``); else *from motion*
   (:mod:`bddmap.calibration.motion_height`): the decoded candidates come in runs a few frames
   apart, and between two of them the road's edges across the track (dash ends,
   stop lines, crossing stripes) move in the BEV at height 1 by the distance driven
   (the trajectory's speed) over the height, so the shift that matches them gives the
   height, used when enough pairs agree in every part of the clip
   (``MotionHeight.ok``, recorded in ``method.motion_height``; not with a lanes
   file, where nothing is decoded, nor without a trajectory); else the BEV lane
   width at height 1 under the combined yaw/pitch (median over inliers) against the
   lane-width prior (default 3.6 m).  Lanes vary (3.0-3.7 m in the US), so the prior
   alone is off by several percent, and every map with it.  Where most key frames pair a
   painted line with the road's edge, that width is no lane's: the scale check (step 9)
   then gives the height (``_road_edge_height``) and its range is checked after it.
   Where the lane is painted and the prior's height stays, the scale check's ratio gives
   the height too when it agrees with the prior (``_scale_check_height``,
   ``height_from_scale_check``): that height agrees with the GPS, so the map's frames
   agree with one another.
8. **Reject** (``RejectedClip``, reasons in ``data_spec/rejections.md``):
   ``no_key_frames``, ``calibration_disagreement``, ``implausible_extrinsic``.
9. **Scale check** (:mod:`bddmap.calibration.odometry`, ``scale_check``; ``docs/calibration.md``):
   the car's motion between frame pairs measured on the road in the BEV (runs of
   I/P frames from the key frames of the moving part, and the frames decoded
   above), against the trajectory's speed: the median GPS / visual speed ratio in
   ``quality.gps_to_visual_speed``.  It is measured at the height the calibration
   has *without* the height from motion (``--height``, else the lane-width
   prior): the height from motion is fitted to make that ratio 1.  Off by more
   than ``max_ratio_error`` (10 %): the commands warn; with ``strict`` the clip
   is rejected (``scale_disagreement``).  Not with a lanes file (nothing is
   decoded) nor without a trajectory.
10. **Focal length** (``--focal auto``, ``_auto_focal``): at a focal length f0 off the
   true f the ground runs f / f0 x too slow in the BEV while the lane's width (the
   lateral scale, fixed by the lane-width prior or ``--height``) does not change,
   so the scale check's ratio r gives f = f0 r; repeated from there until r is
   within 1 %, within 400-1400 px at 1280 width, then calibrated at that f.  Its
   error is the lane-width prior's (or the height's) plus the scale check's: on
   synthetic clips about that of the prior's height.  In ``method.focal_auto``.

Residuals reported per key frame under the combined calibration: the BEV angle
between the two lines (``parallel_deg``) and the angle of their axis of symmetry
from the vertical (``axis_deg``, the asymmetry); both are 0 for a perfect fit.

Convention:
    Frames of ``data_spec/frames.md``: ego x forward / y left / z up on the ground;
    ``ego_from_body = Rz(yaw) Ry(pitch) Rx(roll)``, positive pitch looks down,
    positive yaw looks left.  Image lines are homogeneous 3-vectors ``l`` with
    ``l . (u, v, 1) = 0``; ground lines likewise on ego ``(x, y, 1)``.
"""

from __future__ import annotations


from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ..core.errors import RejectedClip
from ..core.geometry import camera_from_ego, image_from_camera
from ..core.products import Calibration
from ..core.stage import ClipStage, StageResult, downstream_files, run_clip_stage
from ..core.video import probe
from .candidates import _FrameSampler, candidate_mask, motion_partner, read_candidates, spread_order
from .config import CalibrationConfig
from .key_frames import LinePairs, combine, detect_candidates, residual_summary, residuals_under, robust_sigma, select_key_frames
from .lanes import FrameLanes, default_focal, load_lanes
from .motion_height import height_from_motion
from .odometry import scale_check

__all__ = ["CALIBRATION", "REASONS", "STAGE", "calibrate", "run_stage"]

STAGE = "calibration"
METHOD = "lane_bev_parallel"

#: Rejection reason codes of this stage (meanings in ``data_spec/rejections.md``).
REASONS = ("no_key_frames", "calibration_disagreement", "implausible_extrinsic", "scale_disagreement")


@dataclass
class _Candidates:
    """What reading the candidates gave (steps 2-3)."""

    source: str  # "file" (a lanes file) or "builtin" (decoded, the built-in detector)
    frames: list = field(default_factory=list)  # (index, grey frame) decoded by the built-in detector
    hood_v: int | None = None
    decoded: int = 0  # frames decoded
    n_frames: int = 0  # the clip's frames
    detect_seconds: float = 0.0


# =========================================================================== the method
def calibrate(
    video,
    image_size=None,
    trajectory=None,
    config: CalibrationConfig = CalibrationConfig(),
    lanes: dict[int, FrameLanes] | None = None,
    rotation: int = 0,
    frame_count: int | None = None,
    fps: float | None = None,
    quiet: bool = True,
) -> Calibration:
    """Calibrate one clip (see the module docstring) -> :class:`Calibration`.

    ``video`` the clip's video file (not read when ``lanes`` is given);
    ``image_size`` (W, H) upright (probed when None); ``trajectory`` a
    ``bddmap.trajectory.stage.Trajectory`` (None: every frame is a candidate); ``lanes``
    per-frame detections from a file (``bddmap.calibration.lanes.load_lanes``).  Raises
    ``RejectedClip`` with a reason of ``REASONS``.
    """
    cfg = config.check()
    args = (video, image_size, trajectory)
    rest = (lanes, rotation, frame_count, fps, quiet)
    if not cfg.focal_auto:
        return _trusted(_calibrate(*args, cfg, *rest), cfg)
    return _trusted(_auto_focal(args, rest, cfg), cfg)


def _trusted(cal: Calibration, cfg: CalibrationConfig) -> Calibration:
    """``cal``, unless its key frames came from the second look at the candidates and its scale
    check disagrees with the GPS speed: the wider look finds more pairs that are not the ego
    lane's (a bright curb taken for paint), and a clip rejected at the first look is not
    accepted on a calibration that the GPS contradicts (``no_key_frames``)."""
    retry = cal.method.get("candidates_retry")
    sc = (cal.quality or {}).get("gps_to_visual_speed") or {}
    if not retry or sc.get("agrees") is not False:
        return cal
    n = retry["first_look_key_frames"]
    raise RejectedClip(
        f"only {n} key frames with two straight ego-lane lines (need {cfg.min_key_frames}); a second look found "
        f"{cal.spread['n_key_frames']}, but its GPS / visual speed {sc['median']:.2f} says they are not the ego lane's",
        reason="no_key_frames", stage=STAGE,
        details={"key_frames": n, "min_key_frames": cfg.min_key_frames, "first_look_key_frames": n,
                 "second_look_key_frames": int(cal.spread["n_key_frames"]), "second_look_gps_to_visual_speed": sc["median"],
                 **{k: v for k, v in cal.candidates.items() if isinstance(v, int) and k != "key_frames"}},
    )


def _auto_focal(args, rest, cfg: CalibrationConfig) -> Calibration:
    """Step 10 (``--focal auto``): the lane's width fixes the lateral scale (the lane-width prior's
    height, or ``--height``), the GPS the longitudinal one; a focal length f0 off the true f makes
    the road run f / f0 x too slow in the camera, so the scale check's GPS / visual speed ratio r
    gives f = f0 r.  Repeated from there (the pitch moves a little with f) until r is within 1 %,
    at most ``focal_rounds`` times; f stays within ``focal_range`` (px at 1280 width).  Without
    what it needs (a trajectory, decoded frames) or when a round finds no ratio, the last focal
    length that had one (else the default) is kept, and the record says why.  The ratio is spent on
    the focal length, so it does not give the height here (``height_from_scale_check`` off)."""
    plain = replace(cfg, focal_auto=False, height_from_scale_check=False)
    video, size, trajectory = args
    W = int(size[0]) if size is not None else int(probe(video).width)
    rec = {"rounds": [], "range_px": [round(v * W / 1280.0, 1) for v in cfg.focal_range], "estimated": False,
           "clamped": False, "why": "no GPS trajectory to compare with" if trajectory is None else
           "a lanes file: no frames decoded for the scale check" if rest[0] is not None else None}
    f = None
    if rec["why"] is None:
        f, rec = _focal_rounds(args, rest, replace(plain, strict=False, motion=replace(cfg.motion, enabled=False)), W, rec)
    final = _calibrate(*args, replace(plain, focal=f), *rest)
    method = {**final.method, "focal_source": "auto" if f is not None else "default_700_at_1280", "focal_auto": rec}
    return replace(final, method=method)


def _focal_rounds(args, rest, probe_cfg: CalibrationConfig, W: int, rec: dict) -> tuple[float | None, dict]:
    """The rounds of step 10 -> (the focal length, None without an estimate; the record)."""
    lo, hi = rec["range_px"]
    f, good = default_focal(W), None
    for _ in range(max(1, probe_cfg.focal_rounds)):
        try:
            cal = _calibrate(*args, replace(probe_cfg, focal=f), *rest)
        except RejectedClip as r:  # (the probe has no height from motion: its prior height may be implausible)
            rec["rounds"].append({"focal_px": round(f, 2), "ratio": None, "why": r.reason})
            break
        sc = cal.quality.get("gps_to_visual_speed") or {}
        r = sc.get("median")
        rec["rounds"].append({"focal_px": round(f, 2), "ratio": r})
        if r is None:
            rec["rounds"][-1]["why"] = sc.get("why") or "no scale check verdict"
            break
        good = f_next = float(np.clip(f * r, lo, hi))
        if abs(r - 1.0) < 0.01 or f_next == f:
            break
        f = f_next
    if good is None:
        return None, {**rec, "why": "no scale check verdict: the default focal length is kept"}
    return good, {**rec, "estimated": True, "clamped": good <= lo or good >= hi, "why": "ok"}


def _calibrate(video, image_size, trajectory, cfg: CalibrationConfig, lanes, rotation: int, frame_count, fps,
               quiet: bool) -> Calibration:
    """One calibration at ``cfg.focal`` (``calibrate`` without step 10; the same arguments).

    With too few key frames from the video (``no_key_frames``), the candidates are read once
    more, ``candidates_retry`` x as many within as many x the decode budget (a short clip, a
    lane bounded by a curb, few straight stretches): the clips that calibrate at the first
    look are untouched, and only those that would be rejected pay for the second.  The
    second look's calibration or rejection is the result; ``method.candidates_retry`` (or
    the rejection's ``first_look_key_frames``) says it took place."""
    args = (video, image_size, trajectory)
    rest = (lanes, rotation, frame_count, fps, quiet)
    try:
        return _calibrate_once(*args, cfg, *rest)
    except RejectedClip as first:
        k = float(cfg.candidates_retry)
        if first.reason != "no_key_frames" or lanes is not None or k <= 1:
            raise
        n_first = int((first.details or {}).get("key_frames", 0))
    wide = replace(cfg, max_candidates=int(round(cfg.max_candidates * k)), decode_budget=min(1.0, cfg.decode_budget * k))
    try:
        cal = _calibrate_once(*args, wide, *rest)
    except RejectedClip as second:
        second.details["first_look_key_frames"] = n_first
        raise
    retry = {"factor": k, "first_look_key_frames": n_first, "max_candidates": wide.max_candidates,
             "decode_budget": round(wide.decode_budget, 4)}
    return replace(cal, method={**cal.method, "candidates_retry": retry})


def _calibrate_once(video, image_size, trajectory, cfg: CalibrationConfig, lanes, rotation: int, frame_count, fps,
                    quiet: bool) -> Calibration:
    """One look at the candidates of ``cfg`` (see :func:`_calibrate`)."""
    t0 = time.perf_counter()
    if image_size is None or fps is None or frame_count is None:
        meta = probe(video)
        image_size = image_size or (meta.width, meta.height)
        fps = fps or meta.fps
        frame_count = frame_count or meta.frame_count
        rotation = meta.rotation
    W, H = int(image_size[0]), int(image_size[1])
    f = float(cfg.focal) if cfg.focal else default_focal(W)
    if trajectory is not None:
        fps = float(trajectory.fps)
        frame_count = frame_count or trajectory.frame_count
    fps = float(fps or 30.0)
    n_frames = int(frame_count or 0)
    counts: dict[str, int] = {}
    good = candidate_mask(trajectory, cfg, max(n_frames, 1))
    counts["good_trajectory_frames"] = int(good.sum())
    found = LinePairs((W, H), cfg, counts)
    sampler = _FrameSampler(video, rotation) if lanes is None else None
    try:
        if sampler is None:
            read = _pairs_from_file(lanes, good, n_frames, cfg, found, counts)
        else:
            read = _pairs_from_video(sampler, good, n_frames, trajectory, fps, f, cfg, found, counts, quiet)
        counts["candidates"] = found.examined
        K = image_from_camera(f, W, H)
        estimates = _key_frames(found.pairs, read, K, fps, trajectory, cfg, counts)
        method = _method(read, cfg)
        if len(estimates) < cfg.min_key_frames:
            raise RejectedClip(
                f"only {len(estimates)} key frames with two straight ego-lane lines (need {cfg.min_key_frames})",
                reason="no_key_frames",
                stage=STAGE,
                details={"key_frames": len(estimates), "min_key_frames": cfg.min_key_frames, **counts},
            )
        cal = _fit(estimates, K, (W, H), trajectory, read, method, counts, cfg, t0)
        return _check_scale(cal, sampler, read, trajectory, cfg, quiet)
    finally:
        if sampler is not None:
            sampler.close()


def _key_frames(pairs, read: _Candidates, K, fps: float, trajectory, cfg: CalibrationConfig, counts: dict):
    """Step 4-5: the key frames of the line pairs.  With the built-in detector, those of two painted lines
    first; only when they are too few, also those pairing a painted line with the road's edge (a lane
    bounded by a curb; ``road_edge`` key frames).  A lanes file's pairs are taken as they are."""
    painted = [p for p in pairs if not p[6]] if read.source == "builtin" else pairs
    counts["line_pairs"] = len(painted)
    estimates = select_key_frames(painted, K, fps, trajectory, cfg, counts)
    if len(estimates) < cfg.min_key_frames and len(painted) < len(pairs):
        counts["road_edge_pairs"] = len(pairs) - len(painted)
        edge_counts: dict = {}
        with_edges = select_key_frames(pairs, K, fps, trajectory, cfg, edge_counts)
        counts.update({f"road_edge_{k}": v for k, v in edge_counts.items()})
        if _agree(estimates, with_edges, cfg):
            estimates = with_edges
        else:  # a road edge that is not parallel to the painted lines (a shadow, a junction): not used
            counts["road_edge_disagrees"] = 1
    counts["key_frames"] = len(estimates)
    return estimates


def _agree(painted, with_edges, cfg: CalibrationConfig) -> bool:
    """Whether the key frames with road edges give the mount yaw and pitch of the painted ones (when there
    are at least 2 of those) within half of ``max_spread_deg``."""
    if len(painted) < 2 or not with_edges:
        return True
    lim = math.radians(0.5 * cfg.max_spread_deg)
    med = lambda es, f: float(np.median([f(e) for e in es]))  # noqa: E731
    return all(abs(med(painted, f) - med(with_edges, f)) <= lim for f in (lambda e: e.yaw - e.heading, lambda e: e.pitch))


def _pairs_from_file(lanes: dict[int, FrameLanes], good, n_frames: int, cfg: CalibrationConfig, found: LinePairs,
                     counts: dict) -> _Candidates:
    """Step 2-3 with a lanes file: its good frames ``candidate_step`` apart, spread over the
    clip, until ``max_key_frames`` line pairs are found."""
    idx = sorted(i for i in lanes if 0 <= i < len(good) and good[i]) if n_frames else sorted(lanes)
    counts["frames_in_lanes_file"] = len(lanes)
    # thin to candidate_step, keep the spread-out order, stop when enough pairs
    thinned, last = [], -10**9
    for i in idx:
        if i - last >= cfg.candidate_step:
            thinned.append(i)
            last = i
    order = [thinned[j] for j in spread_order(len(thinned))]
    for i in order:
        found(lanes[i])
        if len(found.pairs) >= cfg.max_key_frames:
            break
    return _Candidates("file", n_frames=n_frames)


def _pairs_from_video(sampler: _FrameSampler, good, n_frames: int, trajectory, fps: float, f: float,
                      cfg: CalibrationConfig, found: LinePairs, counts: dict, quiet: bool) -> _Candidates:
    """Steps 2-3 with the built-in detector: decode the candidates (and the partner frames
    for the height from motion), find the hood, detect the lane lines."""
    n = len(sampler)
    if len(good) < n:
        good = np.r_[good, np.zeros(n - len(good), bool)]
    counts["video_key_frames"] = int(len(sampler.keyframes))
    partner = motion_partner(trajectory, fps, cfg) if cfg.height is None else None
    frames, extra = read_candidates(sampler, good, partner, cfg, quiet)
    td = time.perf_counter()
    frames.sort(key=lambda x: x[0])
    hood_v = detect_candidates(frames, extra, found.size, f, cfg, found) if frames else None
    return _Candidates("builtin", frames, hood_v, sampler.decoded, n_frames or n, time.perf_counter() - td)


def _method(read: _Candidates, cfg: CalibrationConfig) -> dict:
    """The calibration's ``method`` record (``seconds`` filled in at the end)."""
    return {
        "name": METHOD,
        "description": "paper A.2: per key frame, yaw aligns the BEV symmetry axis of the ego lines with the vertical, "
        "pitch makes them parallel (roll 0); median over key frames after MAD rejection",
        "lanes": read.source,
        "height_source": "user" if cfg.height is not None else "lane_width",
        "lane_width": None if cfg.height is not None else cfg.lane_width,
        "focal_source": "user" if cfg.focal else "default_700_at_1280",
        "frames_decoded": int(read.decoded),
        "frame_count": int(read.n_frames),
        "seconds": None,
    }


def _fit(estimates, K, size, trajectory, read: _Candidates, method: dict, counts: dict, cfg: CalibrationConfig,
         t0: float) -> Calibration:
    """Steps 6-8: combine the key frames, the camera height, the residuals; reject an
    inconsistent or implausible result."""
    W, H = size
    yaw, pitch, inl, spread = combine(estimates, cfg)
    # residuals under the combined calibration, lane width at height 1
    final, widths = residuals_under(estimates, inl, K, yaw, pitch)
    w1 = float(np.median(widths))
    cam_h, lane_width = _camera_height(w1, K, yaw, pitch, trajectory, read, method, cfg)
    spread["height_rel"] = round(robust_sigma(widths) / w1, 5) if w1 > 0 else None
    residuals = residual_summary(final, lane_width)
    method["seconds"] = round(time.perf_counter() - t0, 4)
    method["detect_seconds"] = round(read.detect_seconds, 4)
    quality = {}
    n_edge = sum(k.road_edge for k in final if k.inlier)
    if n_edge:
        method["road_edge_key_frames"] = int(n_edge)  # inliers whose ego lane has a road edge for one line
        if road_edge_lane(final) and method["height_source"] == "lane_width":
            quality["height"] = {"source": "lane_width", "road_edge": True, "warning": (
                f"the camera height ({cam_h:.2f} m) comes from the lane-width prior, but the ego lane is bounded by a "
                "road edge (a curb or shoulder) on one side, so its width is not a lane's: give --height")}
    cal = Calibration(
        width=W, height_px=H, focal=float(K[0, 0]), yaw=yaw, pitch=pitch, roll=0.0, camera_height=cam_h,
        key_frames=tuple(final), spread=spread, residuals=residuals, method=method, candidates=counts, hood_v=read.hood_v,
        quality=quality,
    )
    # a road-edge lane's prior height is no height: the scale check may give it (step 9), checked after that
    _check(yaw, pitch, cam_h, spread, cfg, height="height" not in quality)
    return cal


def road_edge_lane(key_frames) -> bool:
    """Whether most inlier key frames pair a painted line with the road's edge (a curb, a shoulder): their
    width is then no lane width, so neither the lane-width prior's height nor a scale check on it holds."""
    inl = [k for k in key_frames if k.inlier]
    return bool(inl) and 2 * sum(k.road_edge for k in inl) > len(inl)


def _camera_height(w1: float, K, yaw: float, pitch: float, trajectory, read: _Candidates, method: dict,
                   cfg: CalibrationConfig) -> tuple[float, float]:
    """Step 7 -> (camera height, lane width): given; else from motion when that is clear
    (recorded in ``method``); else from the lane-width prior and ``w1``, the median BEV
    lane width at height 1."""
    if cfg.height is not None:
        cam_h = float(cfg.height)
        return cam_h, cam_h * w1
    cam_h = cfg.lane_width / w1 if w1 > 0 else float("nan")
    lane_width = cfg.lane_width
    if cfg.motion.enabled and read.frames and trajectory is not None and math.isfinite(cam_h):
        tm = time.perf_counter()
        mh = height_from_motion(read.frames, K, yaw, pitch, trajectory, cam_h, read.hood_v, cfg.motion)
        method["motion_height"] = {**mh.to_json(), "seconds": round(time.perf_counter() - tm, 4)}
        if mh.ok:
            cam_h = float(mh.height)
            lane_width = cam_h * w1
            method["height_source"] = "motion"
    return cam_h, lane_width


def _check(yaw: float, pitch: float, cam_h: float, spread: dict, cfg: CalibrationConfig, height: bool = True) -> None:
    """Step 8: raise ``RejectedClip`` (``calibration_disagreement``, ``implausible_extrinsic``; the camera
    height's range only with ``height``)."""
    details = {"yaw_deg": round(math.degrees(yaw), 3), "pitch_deg": round(math.degrees(pitch), 3),
               "camera_height": round(cam_h, 3) if math.isfinite(cam_h) else None, **spread}
    n_in, n_key = spread["n_inliers"], spread["n_key_frames"]
    if n_in < cfg.min_inlier_fraction * n_key or max(spread["yaw_deg"], spread["pitch_deg"]) > cfg.max_spread_deg:
        raise RejectedClip(
            f"key frames disagree: spread yaw {spread['yaw_deg']:.2f} deg, pitch {spread['pitch_deg']:.2f} deg, "
            f"{n_in} of {n_key} agree",
            reason="calibration_disagreement", stage=STAGE, details=details,
        )
    if (
        abs(math.degrees(yaw)) > cfg.max_abs_yaw_deg
        or abs(math.degrees(pitch)) > cfg.max_abs_pitch_deg
        or (height and not (cfg.min_height <= cam_h <= cfg.max_height))
    ):
        raise RejectedClip(
            f"implausible extrinsic: yaw {math.degrees(yaw):.1f} deg, pitch {math.degrees(pitch):.1f} deg, "
            f"height {cam_h:.2f} m (limits +-{cfg.max_abs_yaw_deg:g}, +-{cfg.max_abs_pitch_deg:g} deg, "
            f"{cfg.min_height:g}-{cfg.max_height:g} m)",
            reason="implausible_extrinsic", stage=STAGE, details=details,
        )


def _check_scale(cal: Calibration, sampler, read: _Candidates, trajectory, cfg: CalibrationConfig,
                 quiet: bool) -> Calibration:
    """Step 9: the GPS / visual speed ratio at the height without the height from motion
    (``--height``, else the lane-width prior) -> ``cal`` with ``quality``; raise
    ``RejectedClip`` (``scale_disagreement``) when it disagrees and ``strict``."""
    sc = cfg.scale_check
    if cfg.height is not None:
        h_ref, source = float(cfg.height), "user"
    else:  # the lane-width prior's height: prior / BEV lane width at height 1
        h_ref, source = cfg.lane_width * cal.camera_height / float(cal.residuals["lane_width_m"]), "lane_width"
    head = {"height": round(h_ref, 4), "height_source": source}
    if not sc.enabled or sampler is None or trajectory is None or not math.isfinite(h_ref):
        if "height" in cal.quality:  # (the road-edge lane's prior height, unchecked in step 8: no scale check to give one)
            _check(cal.yaw, cal.pitch, cal.camera_height, cal.spread, cfg)
        why = "off" if not sc.enabled else "no GPS trajectory to compare with" if trajectory is None else "no frames decoded (lanes file)"
        return replace(cal, quality={**cal.quality,
                                     "gps_to_visual_speed": {**head, "pairs": 0, "median": None, "agrees": None, "why": why}})
    hood_rows = 0 if cal.hood_v is None else cal.height_px - int(cal.hood_v)
    T = camera_from_ego(cal.yaw, cal.pitch, cal.roll, h_ref)
    rec, lag = scale_check(sampler, trajectory, read.n_frames, cal.K, T, (cal.width, cal.height_px), hood_rows,
                           have=read.frames, config=sc, quiet=quiet)
    rec = {**head, **rec}
    if source == "lane_width" and road_edge_lane(cal.key_frames):  # the lag holds (the ratio divides out)
        measured = rec
        rec = {**head, "pairs": rec["pairs"], "median": None, "agrees": None,
               "why": "the ego lane is bounded by a road edge: its width is no lane's (give --height to check)",
               "frames_decoded": rec["frames_decoded"], "seconds": rec["seconds"]}
        cal = _road_edge_height(cal, measured, h_ref, rec, read, trajectory, cfg)
    elif source == "lane_width" and cfg.height_from_scale_check and cal.method.get("height_source") == "lane_width":
        cal = _scale_check_height(cal, rec, h_ref, cfg)
    lag["applied_s"] = float(trajectory.report.get("gps_lag_s", 0.0))  # the --gps-lag the trajectory was built with
    cal = replace(cal, quality={**cal.quality, "gps_to_visual_speed": rec, "gps_lag": lag})
    if cfg.strict and rec["agrees"] is False:
        raise RejectedClip(
            f"GPS speed {rec['gps_speed_mps']:.1f} m/s is {rec['median']:.2f} x the road speed the camera sees "
            f"({rec['visual_speed_mps']:.1f} m/s at a camera height of {h_ref:.2f} m): focal length, camera height "
            f"or GPS wrong (at most {100 * sc.max_ratio_error:g} % allowed)",
            reason="scale_disagreement", stage=STAGE, details=rec,
        )
    return cal


#: the scale check gives a road-edge lane's height only when its ratio is this consistent (IQR / median) ...
ROAD_EDGE_MAX_RATIO_SPREAD = 0.15
#: ... and the line-to-edge width it then implies is that of one or two lanes (m)
ROAD_EDGE_WIDTH_M = (2.0, 8.0)


def _scale_check_height(cal: Calibration, rec: dict, h_ref: float, cfg: CalibrationConfig) -> Calibration:
    """Where the height from motion was not clear and the lane-width prior's height ``h_ref`` stayed,
    the scale check measured the road's speed at it: its GPS / visual ratio r gives the height at
    which the camera sees the road move as fast as the GPS says, ``r h_ref`` (the visual speed grows
    with the height), when r agrees with the prior (``agrees``: within ``max_ratio_error``) and is
    consistent over the pairs (IQR at most ``ROAD_EDGE_MAX_RATIO_SPREAD`` x r).  The lanes' own
    widths (3.0-3.7 m) put the prior several percent off; a height that agrees with the GPS makes
    every frame of the map agree with its neighbours (a frame drawn with a height 9 % high puts the
    ground 18 m ahead 1.6 m farther than the frame that passes over it).  A ratio that disagrees keeps
    the prior, and its warning says so; so does a height it would put outside the plausible range."""
    r, iqr = rec.get("median"), rec.get("iqr")
    if r is None or iqr is None or rec.get("agrees") is not True or iqr > ROAD_EDGE_MAX_RATIO_SPREAD * r:
        return cal
    h = h_ref * float(r)
    if not cfg.min_height <= h <= cfg.max_height:
        return cal
    res = {**cal.residuals, "lane_width_m": round(float(cal.residuals["lane_width_m"]) * h / float(cal.camera_height), 4)}
    height = {"source": "scale_check", "road_edge": False, "gps_to_visual_speed": round(float(r), 4), "iqr": iqr,
              "pairs": rec.get("pairs"), "prior_height": round(h_ref, 4)}
    return replace(cal, camera_height=h, residuals=res, method={**cal.method, "height_source": "scale_check"},
                   quality={**cal.quality, "height": height})


def _road_edge_height(cal: Calibration, measured: dict, h_ref: float, rec: dict, read: _Candidates, trajectory,
                      cfg: CalibrationConfig) -> Calibration:
    """Where the ego lane is bounded by a road edge and the height from motion was not clear, the height
    ``h_ref`` is the lane-width prior's on a width that is no lane's; the scale check measured the road's
    speed at it, so the GPS / visual ratio r gives the height ``r h_ref`` (the visual speed grows with
    the height), when r is consistent over the pairs and the width it implies is that of a lane or two.
    The height from motion, whose search spans only +-35 % about the height it starts from, is tried
    again from there (it is the finer measure).  Without either the prior's height stays, with its
    warning.  Then the height's plausibility (step 8, deferred for this case)."""
    q = cal.quality.get("height")
    r = measured.get("median")
    iqr = measured.get("iqr")
    if q is not None and r is not None and iqr is not None and iqr <= ROAD_EDGE_MAX_RATIO_SPREAD * r:
        h = h_ref * float(r)
        w = float(cal.residuals["lane_width_m"]) * float(r)
        if ROAD_EDGE_WIDTH_M[0] <= w <= ROAD_EDGE_WIDTH_M[1]:
            source, method = "scale_check", dict(cal.method)
            if cfg.motion.enabled and read.frames:
                tm = time.perf_counter()
                mh = height_from_motion(read.frames, cal.K, cal.yaw, cal.pitch, trajectory, h, read.hood_v, cfg.motion)
                method["motion_height"] = {**mh.to_json(), "seconds": round(time.perf_counter() - tm, 4),
                                           "started_from": "scale_check"}
                if mh.ok:
                    h, w, source = float(mh.height), float(cal.residuals["lane_width_m"]) * float(mh.height) / h_ref, "motion"
            res = {**cal.residuals, "lane_width_m": round(w, 4)}
            height = {"source": "scale_check", "road_edge": True, "gps_to_visual_speed": round(float(r), 4), "iqr": iqr,
                      "pairs": measured.get("pairs"), "prior_height": round(h_ref, 4)}
            if source == "motion":
                height = {**height, "source": "motion", "scale_check_height": round(h_ref * float(r), 4)}
            cal = replace(cal, camera_height=h, residuals=res, method={**method, "height_source": source},
                          quality={**cal.quality, "height": height})
            rec["why"] = ("the ego lane is bounded by a road edge: its width is no lane's, and the GPS / visual "
                          "speed ratio gave the camera height (quality.height)")
    if q is not None:
        _check(cal.yaw, cal.pitch, cal.camera_height, cal.spread, cfg)
    return cal


# =========================================================================== the stage
#: the calibration stage's files: ``calibration.json`` carries its record
CALIBRATION = ClipStage(STAGE, "calibration", reject_details=True)
#: ... of a clip without GPS, whose trajectory comes after it: a rejection removes that too
CALIBRATION_BEFORE_TRAJECTORY = ClipStage(STAGE, "calibration", reject_details=True,
                                          remove_on_reject=(*downstream_files(STAGE), "trajectory"))


def run_stage(clip, config: CalibrationConfig = CalibrationConfig(), lanes_path=None, force: bool = False, quiet: bool = True) -> StageResult:
    """The calibration stage of a clip folder (after ingest and trajectory): writes
    ``calibration.json``.  Skips when up to date (same config, video, trajectory and
    lanes file).  A rejection is recorded in ``clip.json`` (a stale ``calibration.json``
    is removed) and raised as ``RejectedClip``."""
    manifest = clip.load_manifest()
    video, _ = clip.source_paths(manifest)
    stage_cfg = {"calibration": config.check().to_json(), "lanes_file": str(lanes_path) if lanes_path else None}
    gps = manifest.get("info") is not None  # without GPS the trajectory comes after, from the camera
    stage = CALIBRATION if gps else CALIBRATION_BEFORE_TRAJECTORY
    inputs = {"video": video, "trajectory": clip.path("trajectory")} if gps else {"video": video}
    if lanes_path is not None:
        inputs["lanes"] = Path(lanes_path)

    def compute() -> Calibration:
        size = (int(manifest["width"]), int(manifest["height"]))
        lanes = load_lanes(lanes_path, size) if lanes_path is not None else None
        return calibrate(
            video, size, clip.load_trajectory() if gps else None, config, lanes=lanes, rotation=int(manifest.get("rotation", 0)),
            frame_count=int(manifest["frame_count"]), fps=float(manifest["fps"]), quiet=quiet,
        )

    def save(cal: Calibration, record: dict) -> Calibration:
        clip.save_json("calibration", cal.to_json(manifest["clip_id"]), record, schema="calibration")
        return cal

    def report(cal: Calibration, seconds: float) -> dict:
        return {
            "status": "accepted",
            "seconds": round(seconds, 3),
            "frames_decoded": cal.method.get("frames_decoded"),
            "key_frames": cal.spread.get("n_key_frames"),
            "inliers": cal.spread.get("n_inliers"),
            "candidates": cal.candidates,
        }

    return run_clip_stage(clip, stage, stage_cfg, inputs, compute=compute, save=save,
                          load=clip.load_calibration, report=report, force=force, blame=video)
