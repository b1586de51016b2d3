"""Smoothing the fixes: a constant-velocity Kalman filter + RTS smoother, Hermite resampling, yaw.

Steps 3 and 4 of the trajectory method (``bddmap.trajectory.stage``): positions
and velocities at the fix times, the cubic Hermite interpolant of them at the
frame times, and the yaw from the smoothed velocity.
"""

from __future__ import annotations

import numpy as np

from ..core.geometry import yaw_from_course
from .config import TrajectoryConfig

__all__ = ["hermite", "smooth", "standing_runs", "yaw_from_velocity"]


def _transition(dt: float, q: float):
    """Constant-velocity transition F (4x4) and process noise Q for a step of dt seconds."""
    F = np.eye(4)
    F[0, 2] = F[1, 3] = dt
    Q = np.zeros((4, 4))
    q11, q12, q22 = q * dt**3 / 3.0, q * dt**2 / 2.0, q * dt
    for a in (0, 1):
        Q[a, a], Q[a, a + 2], Q[a + 2, a], Q[a + 2, a + 2] = q11, q12, q12, q22
    return F, Q


def _rts(times: np.ndarray, meas: list[list[tuple]], q: float, gate: float, x0: np.ndarray, p0: np.ndarray):
    """Kalman filter + RTS smoother.  ``meas[k]`` = list of (H (m, 4), z (m,), R (m, m), gated).

    Returns smoothed means (K, 4), covariances (K, 4, 4) and the number of gated
    (down-weighted) measurements."""
    K = times.size
    xf = np.zeros((K, 4))
    pf = np.zeros((K, 4, 4))
    xp = np.zeros((K, 4))
    pp = np.zeros((K, 4, 4))
    Fs = np.zeros((K, 4, 4))
    x, P = x0.astype(float).copy(), p0.astype(float).copy()
    n_gated = 0
    I4 = np.eye(4)
    for k in range(K):
        if k > 0:
            F, Q = _transition(times[k] - times[k - 1], q)
            Fs[k] = F
            x = F @ x
            P = F @ P @ F.T + Q
        xp[k], pp[k] = x, P
        for H, z, R, gated in meas[k]:
            y = z - H @ x
            S = H @ P @ H.T + R
            if gated:
                nis = float(y @ np.linalg.solve(S, y))
                if nis > gate:
                    n_gated += 1
                    R = R * (nis / gate)
                    S = H @ P @ H.T + R
            G = np.linalg.solve(S, H @ P).T  # Kalman gain P H^T S^-1
            x = x + G @ y
            A = I4 - G @ H
            P = A @ P @ A.T + G @ R @ G.T
        xf[k], pf[k] = x, P
    xs, ps = xf.copy(), pf.copy()
    for k in range(K - 2, -1, -1):
        C = np.linalg.solve(pp[k + 1].T, (pf[k] @ Fs[k + 1].T).T).T  # pf F^T pp^-1
        xs[k] = xf[k] + C @ (xs[k + 1] - xp[k + 1])
        ps[k] = pf[k] + C @ (ps[k + 1] - pp[k + 1]) @ C.T
    return xs, ps, n_gated


def smooth(
    t_fix: np.ndarray,
    xy: np.ndarray,
    sigma: np.ndarray,
    speed: np.ndarray,
    course: np.ndarray,
    use_position: np.ndarray,
    t_out: np.ndarray,
    config: TrajectoryConfig = TrajectoryConfig(),
) -> dict:
    """Smoothed positions and velocities at ``t_out`` from fixes (see ``bddmap.trajectory.stage``'s
    docstring, step 3).

    Args:
        t_fix: (M,) fix times, s, strictly increasing.
        xy: (M, 2) world positions of the fixes, m.
        sigma: (M,) position noise sigma, m.
        speed: (M,) reported speed, m/s (NaN unknown).
        course: (M,) reported course, degrees clockwise from north (NaN unknown).
        use_position: (M,) False for fixes whose position must not be used (stale).
        t_out: (N,) output times, s, increasing.

    Returns:
        dict with ``xy`` (N, 2), ``v`` (N, 2), ``xy_fix`` (M, 2) smoothed at the fixes,
        ``v_fix`` (M, 2) and ``n_outliers``.
    """
    cfg = config
    grid = np.unique(np.concatenate([t_fix, t_out[:1], t_out[-1:]]))
    at = np.searchsorted(grid, t_fix)
    s_course = np.radians(cfg.sigma_course_deg)
    s_course_low = np.radians(cfg.sigma_course_low_deg)

    def measurements(v_dir):
        meas = [[] for _ in grid]
        for j, k in enumerate(at):
            if use_position[j]:
                meas[k].append((np.eye(4)[:2], xy[j], np.eye(2) * sigma[j] ** 2, True))
            s = speed[j]
            if not np.isfinite(s):
                continue
            H = np.eye(4)[2:]
            if s < cfg.stopped_speed_mps:
                meas[k].append((H, np.zeros(2), np.eye(2) * cfg.sigma_stopped_mps**2, False))
            elif s >= cfg.course_low_speed_mps and np.isfinite(course[j]):
                yaw = float(yaw_from_course(course[j]))
                c, sn = np.cos(yaw), np.sin(yaw)
                Rot = np.array([[c, -sn], [sn, c]])
                sc = s_course if s >= cfg.course_min_speed_mps else s_course_low
                R = Rot @ np.diag([cfg.sigma_speed_mps**2, (s * sc) ** 2]) @ Rot.T
                meas[k].append((H, s * np.array([c, sn]), R, False))
            elif v_dir is not None:
                u = v_dir[k]
                n = np.hypot(*u)
                if n > 0.5:  # a direction to measure the speed along
                    meas[k].append((((u / n) @ H)[None, :], np.array([s]), np.eye(1) * cfg.sigma_speed_mps**2, False))
        return meas

    first = int(np.flatnonzero(use_position)[0]) if use_position.any() else 0
    x0 = np.array([xy[first, 0], xy[first, 1], 0.0, 0.0])
    p0 = np.diag([1e4, 1e4, 1e2, 1e2])
    xs, _, n_out = _rts(grid, measurements(None), cfg.accel_psd, cfg.outlier_gate, x0, p0)
    mid = np.isfinite(speed) & (speed >= cfg.stopped_speed_mps) & ~(
        (speed >= cfg.course_low_speed_mps) & np.isfinite(course)
    )
    if mid.any():
        xs, _, n_out = _rts(grid, measurements(xs[:, 2:]), cfg.accel_psd, cfg.outlier_gate, x0, p0)
    if grid.size == 1:
        pos = np.repeat(xs[:, :2], t_out.size, axis=0)
        vel = np.repeat(xs[:, 2:], t_out.size, axis=0)
    else:
        pos, vel = hermite(grid, xs[:, :2], xs[:, 2:], t_out)
    return {"xy": pos, "v": vel, "xy_fix": xs[at, :2], "v_fix": xs[at, 2:], "n_outliers": int(n_out)}


def hermite(t: np.ndarray, p: np.ndarray, m: np.ndarray, t_out: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cubic Hermite interpolation: values (N, D) and first derivatives (N, D) at ``t_out``
    of the piecewise cubic through ``p`` (M, D) with slopes ``m`` (M, D) at knots ``t``
    (M,), strictly increasing, M >= 2; the end pieces extrapolate (as
    ``scipy.interpolate.CubicHermiteSpline``, without its import cost).

    >>> hermite(np.array([0.0, 1.0]), np.array([[0.0], [1.0]]), np.array([[1.0], [1.0]]), np.array([0.5]))
    (array([[0.5]]), array([[1.]]))
    """
    t, t_out = np.asarray(t, float), np.asarray(t_out, float)
    k = np.clip(np.searchsorted(t, t_out, side="right") - 1, 0, len(t) - 2)
    h = (t[k + 1] - t[k])[:, None]
    s = (t_out - t[k])[:, None] / h
    p0, p1, m0, m1 = p[k], p[k + 1], m[k] * h, m[k + 1] * h
    s2, s3 = s * s, s * s * s
    pos = (2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * m0 + (3 * s2 - 2 * s3) * p1 + (s3 - s2) * m1
    vel = ((6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * m0 + (6 * s - 6 * s2) * p1 + (3 * s2 - 2 * s) * m1) / h
    return pos, vel


def standing_runs(moving: np.ndarray) -> list[slice]:
    """The runs of frames not moving: those before the first motion (if any), then each stop after it."""
    moving = np.asarray(moving, bool)
    edges = np.flatnonzero(np.diff(np.r_[False, ~moving, False].astype(np.int8)))
    return [slice(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]


def _chord(xy: np.ndarray, s: np.ndarray, end: int, length: float, back: bool, max_turn: float) -> float | None:
    """The direction of the path's ``length`` metres before (``back``) or after frame ``end``;
    None when the path there is shorter than half of it (also as the crow flies: a car that
    reversed), or when it turns by more than ``max_turn`` rad over that length (the previous or
    next ``length`` metres against these: on a tight turn a chord lags the heading by half of it)."""
    step = -length if back else length

    def on(i: int) -> int:  # the frame ``step`` metres of path on from frame i (within the clip)
        return min(int(np.searchsorted(s, s[i] + step)), len(s) - 1)

    def direction(i: int, j: int) -> float | None:  # of the path from frame i to j (either order of time)
        a, b = (j, i) if back else (i, j)
        d = xy[b] - xy[a]
        long_enough = s[b] - s[a] >= 0.5 * length and np.hypot(*d) >= 0.5 * length
        return float(np.arctan2(d[1], d[0])) if long_enough else None

    k = on(end)
    c = direction(end, k)
    other = direction(k, on(k)) if c is not None else None
    if other is not None and abs(float(np.angle(np.exp(1j * (c - other))))) > max_turn:
        return None
    return c


def yaw_from_velocity(v: np.ndarray, moving: np.ndarray, fallback: float, xy: np.ndarray | None = None,
                      hold_chord_m: float = 0.0, hold_max_turn_deg: float = 8.0) -> np.ndarray:
    """Velocity direction where moving; held while stopped; leading frames take the
    first moving heading; ``fallback`` when never moving.

    With ``xy`` (the frames' positions, finite) and ``hold_chord_m`` > 0, the heading held over a
    stop is the direction of the path's last ``hold_chord_m`` metres before it (and the leading
    frames' that of its first metres after the start), not the velocity's at the last moving frame:
    a slowing car's velocity direction is poorly known (the phone's course is not used below 2 m/s
    and the positions wander by about a metre), while the frames standing still draw the ground
    ahead of the stop again and again with it.  A stop whose path before it is too short takes the
    path after it (a standing car that crept).  Where the path turns by more than
    ``hold_max_turn_deg`` over the chord (a stop just after a turn: the chord would lag the heading
    by half the turn), or is shorter than half the chord, the velocity's direction stays.  The held
    yaw may step at the stop's first frame by the velocity's error."""
    n = v.shape[0]
    if not moving.any():
        return np.full(n, fallback)
    idx = np.where(moving, np.arange(n), -1)
    idx = np.maximum.accumulate(idx)
    idx[idx < 0] = np.flatnonzero(moving)[0]
    yaw = np.arctan2(v[idx, 1], v[idx, 0])
    if xy is None or not hold_chord_m > 0:
        return yaw
    xy = np.asarray(xy, float)
    s = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(xy, axis=0).T))])
    turn = np.radians(hold_max_turn_deg)
    for run in standing_runs(moving):
        # before: from the last moving frame back; else (or at the clip's start) after: from the next one on
        c = _chord(xy, s, run.start - 1, hold_chord_m, True, turn) if run.start > 0 else None
        if c is None and run.stop < n:
            c = _chord(xy, s, run.stop, hold_chord_m, False, turn)
        if c is not None:
            yaw[run] = c
    return yaw
