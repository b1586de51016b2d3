"""The trajectory stage: one smoothed pose per video frame from the phone's 1 Hz GPS.

Method (decisions recorded here and in ``data_spec/rejections.md``):

1. **Clean the fixes** (``fixes.clean_fixes``).  Invalid fixes (NaN, out of range,
   (0, 0), negative accuracy) are dropped; a reported speed above
   ``max_implied_speed_mps`` (or negative) counts as unknown, and accuracies are
   capped at ``MAX_ACCURACY_M``.  Timestamps are repaired: fixes are
   sorted by time (a step back of at most ``reorder_tolerance_s`` is a tiny
   reordering; a larger one is a backward jump and that fix is dropped), exact
   duplicates are dropped, fixes sharing a timestamp with a different position
   (conflicts) keep the most accurate one.  Too many repairs reject the clip
   (``bad_timestamps``).  A fix that repeats the previous position exactly while
   the phone reports motion is *stale*: its position is not used; its speed and
   course are, unless they repeat the previous fix's too (a fully repeated
   record carries nothing new but its timestamp, which still counts for gaps).
2. **World frame**: ENU (pymap3d via ``GeoOrigin``) about the first valid fix
   (height 0).
3. **Smooth** (``smooth.smooth``): a Kalman filter + Rauch-Tung-Striebel smoother on a
   2-D constant-velocity model (white acceleration of spectral density
   ``accel_psd``) with state (x, y, vx, vy), evaluated at the fix times and at
   the first and last frame.  Measurements per fix:

   * position, sigma = ``sigma_per_accuracy`` x accuracy, with a soft outlier
     gate (innovations beyond ``outlier_gate`` are down-weighted);
   * velocity from speed and course where the reported speed is at least
     ``course_min_speed_mps`` (4 m/s): along-track sigma ``sigma_speed_mps``,
     cross-track speed x ``sigma_course_deg``.  Phone course degrades at low
     speed and freezes when stopped, so between ``course_low_speed_mps`` (2 m/s)
     and 4 m/s it enters with the loose ``sigma_course_low_deg`` (10 deg), and
     below 2 m/s not at all;
   * zero velocity where the reported speed is below ``stopped_speed_mps``;
   * speed magnitude alone where the course is not used, linearised about a
     first pass's velocity direction (a second pass).

   Between those times the smoothed mean of this model is exactly the cubic
   Hermite interpolant of the smoothed positions and velocities, which gives
   every frame (``t = i / fps`` after ``startTime``) a position and a velocity.
4. **Yaw** (``smooth.yaw_from_velocity``) is the direction of the smoothed velocity where the smoothed speed
   exceeds ``moving_speed_mps``; while stopped it is held at the direction of the path's last
   ``hold_chord_m`` (10 m) before the stop, and frames before the first motion take that of its
   first 10 m (a slowing car's velocity direction is poorly known, and the frames standing still
   draw the ground ahead again and again with it); where the path turns by more than
   ``hold_max_turn_deg`` (8 deg) over those metres, the velocity's.  (Reversing is not modelled.)
5. **Validate** (the report in ``trajectory.json``) and reject the clip with a
   reason code when it cannot be mapped (``data_spec/rejections.md``).

Convention:
    world = clip-local ENU (m), origin = first valid fix; yaw CCW from east (rad);
    frame times ``t`` in seconds after the first frame (``start_ms`` = BDD
    ``startTime``).  Arrays are (N,) over frames unless stated.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.clipdir import ClipDir
from ..core.errors import InputError, RejectedClip
from ..core.geometry import GeoOrigin, wrap_angle, yaw_from_course
from ..core.products import Trajectory
from ..core.stage import ClipStage, StageResult, downstream_files, run_clip_stage
from ..ingest.info import BddInfo, read_info
from .config import TrajectoryConfig
from .fixes import CleanFixes, clean_fixes
from .smooth import smooth, yaw_from_velocity
from .visual import ODOMETRY, VisualConfig, visual_trajectory

__all__ = [
    "REASONS",
    "VISUAL_REASONS",
    "world_moved_warning",
    "STAGE",
    "compute_trajectory",
    "run_stage",
]

STAGE = "trajectory"

#: Rejection reason codes of this stage (meanings in ``data_spec/rejections.md``).
REASONS = (
    "too_short",
    "bad_timestamps",
    "too_few_fixes",
    "gps_gap",
    "stationary",
    "poor_accuracy",
    "implausible_speed",
    "speed_mismatch",
)
#: ... and of a trajectory from the camera (``--no-gps``, ``bddmap.trajectory.visual``)
VISUAL_REASONS = ("too_short", "no_visual_motion", "stationary")


# =========================================================================== result
def _reject(reason: str, message: str, report: dict) -> RejectedClip:
    return RejectedClip(message, reason=reason, stage=STAGE, details=report)


def _thin(t: np.ndarray, min_dt: float) -> np.ndarray:
    """Indices of a subsequence whose consecutive times are at least ``min_dt`` apart."""
    keep, last = [], -np.inf
    for i, ti in enumerate(t):
        if ti - last >= min_dt:
            keep.append(i)
            last = ti
    return np.asarray(keep, dtype=int)


def _r(v, nd=3):
    return None if v is None or not np.isfinite(v) else round(float(v), nd)


def compute_trajectory(
    info: BddInfo,
    fps: float,
    frame_count: int,
    config: TrajectoryConfig = TrajectoryConfig(),
    start_ms: float | None = None,
) -> Trajectory:
    """Poses for ``frame_count`` frames at ``start_ms + 1000 i / fps`` (``start_ms``
    defaults to the info's ``startTime``).  Raises ``RejectedClip`` (stage
    ``trajectory``) with a reason of ``REASONS`` and the report as details."""
    cfg = config
    t0 = info.reference_ms() if start_ms is None else float(start_ms)
    duration = frame_count / fps if fps > 0 else 0.0
    report: dict = {"duration_s": round(duration, 3), "fix_source": info.fix_source, "gps_lag_s": cfg.gps_lag_s}
    if frame_count < 2 or duration < cfg.min_duration_s:
        raise _reject("too_short", f"the video lasts {duration:.1f} s, less than {cfg.min_duration_s:g} s", report)

    fx = clean_fixes(info, cfg)
    report.update(fx.stats)
    _check_timestamps(fx, t0, cfg, report)
    origin = GeoOrigin(float(fx.lat[0]), float(fx.lon[0]), 0.0)
    t_frames = np.arange(frame_count) / fps
    fw, tf = _fixes_during_video(fx, t0, float(t_frames[-1]), cfg, report)
    _check_gaps(tf, float(t_frames[-1]), cfg, report)
    track = _smooth_track(fw, tf, origin, t_frames, cfg)
    figures = _validation_report(track, cfg, report)
    _check_plausible(track, figures, cfg, report)
    return Trajectory(
        fps=float(fps),
        start_ms=float(t0),
        origin=origin,
        t=t_frames,
        x=track.pos[:, 0],
        y=track.pos[:, 1],
        yaw=track.yaw,
        speed=track.speed,
        moving=track.moving,
        report=report,
        fixes={
            "t": tf,
            "x": track.xy[:, 0],
            "y": track.xy[:, 1],
            "accuracy": track.acc,
            "speed": np.nan_to_num(fw.speed, nan=-1.0),
            "used": track.use_pos,
        },
    )


# ---------------------------------------------------------------- checks before smoothing
def _check_timestamps(fx: CleanFixes, t0: float | None, cfg: TrajectoryConfig, report: dict) -> None:
    """Reject a clip without a valid fix (``too_few_fixes``) or with too many timestamp repairs."""
    if t0 is None or len(fx) == 0:
        raise _reject("too_few_fixes", "no valid GPS fix in the info JSON", report)
    if fx.stats["n_repaired"] > cfg.max_repair_fraction * max(fx.stats["n_valid"], 1):
        s = fx.stats
        raise _reject(
            "bad_timestamps",
            f"{s['n_repaired']} of {s['n_valid']} fixes have duplicated or backward timestamps "
            f"({s['n_duplicates']} duplicates, {s['n_conflicting']} conflicting, "
            f"{s['n_reordered']} reordered, {s['n_backward']} jumping back)",
            report,
        )


def _fixes_during_video(fx: CleanFixes, t0: float, t_last: float, cfg: TrajectoryConfig,
                        report: dict) -> tuple[CleanFixes, np.ndarray]:
    """The fixes within ``fix_margin_s`` of the video and their times (s after the first
    frame); ``too_few_fixes`` when fewer than ``min_fixes``."""
    t_fix_all = (fx.t_ms - t0) / 1000.0 - cfg.gps_lag_s  # a lagging receiver stamps late: its fixes belong earlier
    win = (t_fix_all >= -cfg.fix_margin_s) & (t_fix_all <= t_last + cfg.fix_margin_s)
    fw = fx.take(win)
    n_used = len(fw)
    report["n_used"] = n_used
    if n_used < cfg.min_fixes:
        raise _reject(
            "too_few_fixes",
            f"{n_used} valid GPS fixes during the video, fewer than {cfg.min_fixes}",
            report,
        )
    return fw, t_fix_all[win]


def _check_gaps(tf: np.ndarray, t_last: float, cfg: TrajectoryConfig, report: dict) -> None:
    """Report the longest gaps between fixes and at the video's ends; ``gps_gap`` beyond ``max_gap_s``."""
    gaps = np.diff(tf)
    lead, trail = max(float(tf[0]), 0.0), max(float(t_last - tf[-1]), 0.0)
    max_gap = float(gaps.max()) if gaps.size else 0.0
    report.update(max_gap_s=_r(max_gap), lead_gap_s=_r(lead), trail_gap_s=_r(trail))
    # a lag the user gave moves every fix: the end it moves away from has that much less GPS by design
    # (the smoother carries the last motion on), so that end may lack fixes for that much longer
    lead_ok = cfg.max_gap_s + max(-cfg.gps_lag_s, 0.0)
    trail_ok = cfg.max_gap_s + max(cfg.gps_lag_s, 0.0)
    if max_gap > cfg.max_gap_s:
        k = int(np.argmax(gaps))
        worst, where, allowed = max_gap, f"between {tf[k]:.1f} s and {tf[k + 1]:.1f} s", cfg.max_gap_s
    elif lead > lead_ok:
        worst, where, allowed = lead, "before the first fix", lead_ok
        if trail <= cfg.max_gap_s and cfg.gps_lag_s == 0:  # fixes that start late but reach the end
            where += f" (if the GPS runs late, --gps-lag {lead:.1f} shifts its fixes that much earlier)"
    elif trail > trail_ok:
        worst, where, allowed = trail, "after the last fix", trail_ok
    else:
        return
    raise _reject("gps_gap", f"no GPS fix for {worst:.1f} s {where} (at most {allowed:g} s allowed)", report)


# ---------------------------------------------------------------- the smoothed track
@dataclass(frozen=True, eq=False)
class _Track:
    """The fixes used, in the world frame, and the smoothed poses at the frames.

    Per fix (M,): ``fw`` (the fixes), ``tf`` (s), ``xy`` (M, 2), ``acc`` (accuracy with
    the default filled in), ``use_pos`` (position used: not stale); ``fit`` is
    ``smooth``'s result.  Per frame (N,): ``pos`` (N, 2), ``vel`` (N, 2), ``speed``,
    ``moving``, ``yaw``."""

    fw: CleanFixes
    tf: np.ndarray
    xy: np.ndarray
    acc: np.ndarray
    use_pos: np.ndarray
    fit: dict
    pos: np.ndarray
    vel: np.ndarray
    speed: np.ndarray
    moving: np.ndarray
    yaw: np.ndarray


def _smooth_track(fw: CleanFixes, tf: np.ndarray, origin: GeoOrigin, t_frames: np.ndarray,
                  cfg: TrajectoryConfig) -> _Track:
    """World positions of the fixes, smoothed and resampled to the frames, and the yaw
    (the module docstring, steps 2-4)."""
    ex, ny, _ = origin.world_from_geo(fw.lat, fw.lon)
    xy = np.stack([ex, ny], axis=1)
    acc = np.where(np.isfinite(fw.accuracy) & (fw.accuracy > 0), fw.accuracy, cfg.default_accuracy_m)
    use_pos = ~fw.stale
    sm = smooth(tf, xy, cfg.sigma_per_accuracy * acc, fw.speed, fw.course, use_pos, t_frames, cfg)
    pos, vel = sm["xy"], sm["v"]
    speed = np.hypot(vel[:, 0], vel[:, 1])
    moving = speed > cfg.moving_speed_mps
    fallback_course = fw.course[np.isfinite(fw.course)]
    fallback = float(yaw_from_course(fallback_course[0])) if fallback_course.size else 0.0
    yaw = wrap_angle(yaw_from_velocity(vel, moving, fallback, pos, cfg.hold_chord_m, cfg.hold_max_turn_deg))
    return _Track(fw=fw, tf=tf, xy=xy, acc=acc, use_pos=use_pos, fit=sm, pos=pos, vel=vel, speed=speed,
                  moving=moving, yaw=yaw)


# ---------------------------------------------------------------- validation report
@dataclass(frozen=True, eq=False)
class _Figures:
    """What the plausibility checks test: path length (m), median accuracy (m), speeds
    implied by consecutive (thinned: ``th``) fixes, and the reported speed's agreement."""

    distance: float
    med_acc: float | None
    implied: np.ndarray
    th: np.ndarray
    agreement: float | None
    med_speed: float | None


def _implied_speeds(track: _Track) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the used fixes thinned to 0.5 s apart, and the speeds (m/s) between consecutive ones."""
    tf, xy = track.tf, track.xy
    pos_idx = np.flatnonzero(track.use_pos)
    th = pos_idx[_thin(tf[pos_idx], 0.5)]
    d_th = np.hypot(*np.diff(xy[th], axis=0).T)
    dt_th = np.diff(tf[th])
    implied = d_th / dt_th if th.size > 1 else np.zeros(0)
    return th, implied


def _speed_agreement(track: _Track, th: np.ndarray, cfg: TrajectoryConfig) -> float | None:
    """Median |centred difference of positions (2 s baselines) - reported speed|; None below 3 samples."""
    tf, xy, speed = track.tf, track.xy, track.fw.speed
    diffs = []
    for a in range(1, th.size - 1):
        i0, i, i1 = th[a - 1], th[a], th[a + 1]
        dt = tf[i1] - tf[i0]
        if np.isfinite(speed[i]) and dt <= 2 * cfg.max_gap_s:
            diffs.append(abs(np.hypot(*(xy[i1] - xy[i0])) / dt - speed[i]))
    return float(np.median(diffs)) if len(diffs) >= 3 else None


def _course_residual_deg(track: _Track, cfg: TrajectoryConfig) -> float | None:
    """RMS (deg) of smoothed heading - reported course at the fixes where the course is trusted."""
    fw = track.fw
    course_ok = np.isfinite(fw.course) & (np.nan_to_num(fw.speed) >= cfg.course_min_speed_mps)
    if not course_ok.any():
        return None
    v_fix = track.fit["v_fix"][course_ok]
    dyaw = wrap_angle(np.arctan2(v_fix[:, 1], v_fix[:, 0]) - yaw_from_course(fw.course[course_ok]))
    return float(np.degrees(np.sqrt(np.mean(dyaw**2))))


def _validation_report(track: _Track, cfg: TrajectoryConfig, report: dict) -> _Figures:
    """Add the validation figures to ``report`` (the module docstring, step 5)."""
    fw, pos, speed, use_pos = track.fw, track.pos, track.speed, track.use_pos
    step = np.hypot(*np.diff(pos, axis=0).T)
    distance = float(step.sum())
    displacement = float(np.hypot(*(pos - pos[0]).T).max())
    th, implied = _implied_speeds(track)
    agreement = _speed_agreement(track, th, cfg)
    spd = fw.speed[np.isfinite(fw.speed)]
    med_speed = float(np.median(spd)) if spd.size else None
    acc_known = fw.accuracy[np.isfinite(fw.accuracy)]
    med_acc = float(np.median(acc_known)) if acc_known.size else None
    resid = np.hypot(*(track.fit["xy_fix"][use_pos] - track.xy[use_pos]).T)
    course_rms = _course_residual_deg(track, cfg)
    report.update(
        median_accuracy_m=_r(med_acc, 2),
        max_implied_speed_mps=_r(float(implied.max()) if implied.size else 0.0),
        median_reported_speed_mps=_r(med_speed),
        speed_agreement_mps=_r(agreement),
        distance_travelled_m=_r(distance, 2),
        max_displacement_m=_r(displacement, 2),
        mean_speed_mps=_r(float(speed.mean())),
        max_speed_mps=_r(float(speed.max())),
        moving_fraction=_r(float(track.moving.mean())),
        n_outliers=track.fit["n_outliers"],
        position_residual_rms_m=_r(float(np.sqrt(np.mean(resid**2))) if resid.size else None),
        course_residual_rms_deg=_r(course_rms),
    )
    return _Figures(distance=distance, med_acc=med_acc, implied=implied, th=th, agreement=agreement,
                    med_speed=med_speed)


# ---------------------------------------------------------------- rejections after smoothing
def _check_plausible(track: _Track, f: _Figures, cfg: TrajectoryConfig, report: dict) -> None:
    """Reject a track that does not move (``stationary``) or whose fixes are not to be trusted."""
    if f.distance < cfg.min_distance_m:
        raise _reject(
            "stationary",
            f"the car travels {f.distance:.1f} m during the clip (less than {cfg.min_distance_m:g} m): nothing to map",
            report,
        )
    if f.med_acc is not None and f.med_acc > cfg.max_median_accuracy_m:
        raise _reject(
            "poor_accuracy",
            f"median GPS accuracy is {f.med_acc:.0f} m (more than {cfg.max_median_accuracy_m:g} m)",
            report,
        )
    if f.implied.size and f.implied.max() > cfg.max_implied_speed_mps:
        k = int(np.argmax(f.implied))
        raise _reject(
            "implausible_speed",
            f"consecutive fixes imply {f.implied[k]:.0f} m/s at {track.tf[f.th[k]]:.1f} s "
            f"(more than {cfg.max_implied_speed_mps:g} m/s)",
            report,
        )
    if f.agreement is not None and f.med_speed is not None:
        allowed = cfg.speed_mismatch_mps + cfg.speed_mismatch_rel * f.med_speed
        if f.agreement > allowed:
            raise _reject(
                "speed_mismatch",
                f"reported speed differs from the speed of the GPS positions by {f.agreement:.1f} m/s "
                f"(median; at most {allowed:.1f} m/s allowed)",
                report,
            )


# =========================================================================== the stage
#: the trajectory stage's files: ``trajectory.json`` carries its record
TRAJECTORY = ClipStage(STAGE, "trajectory")
#: ... and without GPS, where it comes after the calibration (a rejection keeps calibration.json)
VISUAL_TRAJECTORY = ClipStage(STAGE, "trajectory", remove_on_reject=tuple(
    f for f in downstream_files(STAGE) if f != "calibration"), reject_details=True)


def run_stage(clip: ClipDir, config: TrajectoryConfig = TrajectoryConfig(), force: bool = False,
              quiet: bool = True) -> StageResult:
    """The trajectory stage of an ingested clip folder: writes ``trajectory.json``.

    Skips when the file is up to date (same config, frame timing and info file).
    A rejection is recorded in ``clip.json`` (a stale ``trajectory.json`` is
    removed) and raised as ``RejectedClip``.  A clip ingested without GPS
    (``clip.json`` ``info`` null) takes its trajectory from the camera
    (``bddmap.trajectory.visual``), after the calibration.
    """

    manifest = clip.load_manifest()
    video, info_path = clip.source_paths(manifest)
    if info_path is None:
        return _run_visual(clip, manifest, video, config, force, quiet)
    timing = {"fps": manifest["fps"], "frame_count": manifest["frame_count"], "start_ms": manifest["start_ms"]}
    stage_cfg = {"trajectory": config.to_json(), **timing}

    def compute() -> Trajectory:
        info = read_info(info_path)
        return compute_trajectory(info, manifest["fps"], manifest["frame_count"], config, manifest["start_ms"])

    return run_clip_stage(clip, TRAJECTORY, stage_cfg, {"info": info_path}, compute=compute, save=_saver(clip, manifest),
                          load=clip.load_trajectory, report=_report, force=force, blame=info_path)


def _saver(clip: ClipDir, manifest: dict):
    def save(traj: Trajectory, record: dict) -> Trajectory:
        clip.save_json("trajectory", traj.to_json(manifest["clip_id"]), record, indent=None, schema="trajectory")
        return traj
    return save


def _report(traj: Trajectory, seconds: float) -> dict:
    return {"status": "accepted", "seconds": round(seconds, 3), "frames": traj.frame_count,
            "fixes_used": traj.report.get("n_used"), "source": traj.report.get("source", "gps")}


def _run_visual(clip: ClipDir, manifest: dict, video, config: TrajectoryConfig, force: bool, quiet: bool) -> StageResult:
    """The trajectory of a clip without GPS: the camera's motion on the road (needs ``calibration.json``)."""
    if not clip.exists("calibration"):
        raise InputError("this clip was ingested without GPS (--no-gps): its trajectory comes from the camera and "
                         "needs calibration.json first (bddmap calibrate --no-gps, or bddmap build-pixelmap --no-gps)",
                         clip.path("clip"))
    used = {k: getattr(config, k) for k in ("min_duration_s", "min_distance_m", "moving_speed_mps")}  # (no GPS fields)
    stage_cfg = {"trajectory": used, "visual": VisualConfig().to_json(), "odometry": ODOMETRY.to_json(),
                 "fps": manifest["fps"], "frame_count": manifest["frame_count"]}

    def compute() -> Trajectory:
        before = _previous_visual(clip)
        traj = visual_trajectory(video, clip.load_calibration(), float(manifest["fps"]), int(manifest["frame_count"]),
                                 config, quiet=quiet)
        if before is not None and before.frame_count == traj.frame_count:
            moved = float(np.hypot(traj.x - before.x, traj.y - before.y).max())
            if moved > 0.05:  # the world frame is this trajectory: what was drawn in the old one moved with it
                traj.report["world_moved_m"] = round(moved, 3)
        return traj

    return run_clip_stage(clip, VISUAL_TRAJECTORY, stage_cfg, {"video": video, "calibration": clip.path("calibration")},
                          compute=compute, save=_saver(clip, manifest), load=clip.load_trajectory, report=_report,
                          force=force, blame=video)


def _previous_visual(clip: ClipDir) -> Trajectory | None:
    """The visual trajectory a reviewed ``annotation.json`` of the clip was drawn on, if both exist."""
    if not (clip.exists("annotation") and clip.exists("trajectory")):
        return None
    try:
        old = clip.load_trajectory()
    except InputError:
        return None
    return old if old.origin is None else None


def world_moved_warning(clip: ClipDir, traj: Trajectory) -> str | None:
    """The warning for a clip without GPS whose trajectory, rebuilt, moved the world under its annotation."""
    moved = traj.report.get("world_moved_m")
    if moved is None or not clip.exists("annotation"):
        return None
    return (f"the trajectory from the camera was rebuilt and its world moved by up to {moved:.2f} m (without GPS the "
            f"trajectory is the world frame): annotation.json was drawn in the old one and no longer lines up with "
            f"the map; review it again (bddmap review {clip.root})")
