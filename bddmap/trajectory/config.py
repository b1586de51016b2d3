"""The trajectory stage's settings: acceptance thresholds and the smoother's noise model."""

from __future__ import annotations

from dataclasses import asdict, dataclass

__all__ = ["TrajectoryConfig"]


@dataclass(frozen=True)
class TrajectoryConfig:
    """Thresholds and noise model of the trajectory stage (all SI units)."""

    # ---- acceptance (each failed test rejects the clip with the reason in brackets)
    min_duration_s: float = 10.0  # [too_short] video shorter than this (BDD clips last 40 s, some 20 s)
    min_fixes: int = 5  # [too_few_fixes] valid fixes needed within the video's time span
    fix_margin_s: float = 2.0  # fixes up to this long before the first / after the last frame are used
    max_gap_s: float = 2.0  # [gps_gap] longest time between consecutive fixes, or between a video end and its nearest fix
    reorder_tolerance_s: float = 1.0  # a timestamp at most this much before its predecessor is reordered; more is a backward jump
    max_repair_fraction: float = 0.2  # [bad_timestamps] repaired fixes (duplicates, reorders, conflicts, jumps) / valid fixes
    max_median_accuracy_m: float = 20.0  # [poor_accuracy] median reported horizontal accuracy
    max_implied_speed_mps: float = 50.0  # [implausible_speed] distance / time between consecutive fixes (180 km/h)
    speed_mismatch_mps: float = 3.0  # [speed_mismatch] allowed median |reported - position-derived speed| ...
    speed_mismatch_rel: float = 0.3  # ... plus this fraction of the median reported speed
    min_distance_m: float = 10.0  # [stationary] smoothed path length over the video below this: nothing to map
    gps_lag_s: float = 0.0  # the receiver's lag: a fix stamped t describes t - gps_lag_s (calibration.json quality.gps_lag estimates it)
    # ---- smoother
    default_accuracy_m: float = 10.0  # accuracy assumed for a fix that reports none
    sigma_per_accuracy: float = 1.0  # position sigma (m) per metre of reported accuracy (iOS: a ~68 % radius, quantised)
    accel_psd: float = 1.0  # spectral density of the white acceleration, m^2/s^3 (tuned on simulated drives: 0.5-2 is flat)
    course_min_speed_mps: float = 4.0  # course is trusted (sigma_course_deg) where the reported speed is at least this
    sigma_course_deg: float = 2.0  # course noise above course_min_speed_mps
    course_low_speed_mps: float = 2.0  # between this and course_min_speed_mps course is used loosely ...
    sigma_course_low_deg: float = 10.0  # ... with this sigma; below it only the speed (phone course freezes when stopped)
    sigma_speed_mps: float = 0.5  # reported-speed noise
    stopped_speed_mps: float = 0.3  # reported speed below this -> zero-velocity measurement
    sigma_stopped_mps: float = 0.1  # noise of the zero-velocity measurement
    outlier_gate: float = 13.8  # chi-square (2 dof, 99.9 %) beyond which a position fix is down-weighted
    moving_speed_mps: float = 1.0  # smoothed speed above this = moving: yaw from the velocity; else yaw held ...
    hold_chord_m: float = 10.0  # ... at the direction of the path's last this many metres before the stop (0: the velocity's) ...
    hold_max_turn_deg: float = 8.0  # ... unless the path turns more than this over them (then the velocity's)

    def to_json(self) -> dict:
        return asdict(self)
