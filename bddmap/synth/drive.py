"""The ego's drive: a speed profile along the spine, lane keeping and lane changes.

Convention:
    Times ``t`` in seconds since the clip's ``startTime`` (frame i is at t = i / 30).
    The drive is simulated from ``-EXT_S`` to ``duration + EXT_S`` so GPS fixes and
    IMU samples just outside the video have a truth too.  ``s`` is arc length along
    the spine (m, s(0) = 0); ``d`` the lateral offset (m, left positive) of the ego
    origin (the ground point under the camera) from the spine's centre line.
    Poses are (x, y, yaw) in the synthetic world's internal frame (``world.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .world import Road

SIM_HZ = 120  # simulation rate of the speed profile
EXT_S = 3.0  # simulated margin before 0 and after the end (s)
STOP_PROB = {"straight": 0.25, "curve": 0.1, "intersection": 0.6, "mixed": 0.45}


@dataclass(frozen=True)
class Longitudinal:
    t: np.ndarray  # (N,) s
    s: np.ndarray  # (N,) m
    v: np.ndarray  # (N,) m/s
    a: np.ndarray  # (N,) m/s^2
    start_from_rest: bool
    stop: dict | None  # a stop during the clip: t_brake, t_stop, t_go, s_stop

    def s_at(self, t):
        return np.interp(t, self.t, self.s)

    def v_at(self, t):
        return np.interp(t, self.t, self.v)

    def a_at(self, t):
        return np.interp(t, self.t, self.a)

    def summary(self) -> dict:
        return {
            "start_from_rest": self.start_from_rest,
            "stop": None if self.stop is None else {k: round(float(v), 4) for k, v in self.stop.items()},
            "distance_m": round(float(self.s_at(self.t[-1] - EXT_S) - self.s_at(0.0)), 3),
            "max_speed": round(float(self.v.max()), 4),
        }


def plan_longitudinal(
    rng: np.random.Generator, duration: float, scenario: str, stops: bool | None, v_cap: float
) -> Longitudinal:
    """Speed profile 0-20 m/s with smooth accelerations (jerk-limited), maybe one stop."""
    dt = 1.0 / SIM_HZ
    n = int(np.ceil((duration + 2 * EXT_S) * SIM_HZ)) + 1
    t = -EXT_S + np.arange(n) * dt
    v_cap = float(min(20.0, v_cap))
    cruise = float(min(rng.uniform(7.0, 15.0), v_cap))
    a_acc, a_brk, jerk = float(rng.uniform(1.0, 2.0)), float(rng.uniform(1.5, 2.8)), 2.5

    # piecewise-constant target speed (traffic), changing every 4-10 s
    target = np.empty(n)
    tk, vk = t[0], cruise
    i = 0
    while i < n:
        tn = tk + rng.uniform(4.0, 10.0)
        j = int(np.searchsorted(t, tn))
        target[i:j] = vk
        i, tk = j, tn
        vk = float(np.clip(cruise + rng.normal(0.0, 2.0), 3.0, v_cap))

    want_stop = stops if stops is not None else bool(rng.random() < STOP_PROB[scenario])
    stop_event = want_stop and duration >= 15.0
    start_from_rest = (want_stop and not stop_event) or (stops is not False and bool(rng.random() < 0.2))
    t_go0 = float(rng.uniform(0.5, 3.0)) if start_from_rest else -np.inf
    t_brake = float(rng.uniform(0.15, 0.5) * duration) if stop_event else np.inf
    hold = float(rng.uniform(3.0, 8.0))

    v = np.zeros(n)
    a = np.zeros(n)
    vc = 0.0 if start_from_rest else float(target[0])
    ac = 0.0
    t_stop = None
    for k in range(n):
        tt = t[k]
        zero = tt < t_go0 or (t_brake <= tt and (t_stop is None or tt < t_stop + hold))
        if zero:
            a_des = -a_brk if vc > 0 else 0.0
        else:
            a_des = float(np.clip(0.8 * (target[k] - vc), -a_brk, a_acc))
        ac += float(np.clip(a_des - ac, -jerk * dt * 2.0, jerk * dt))
        vc += ac * dt
        if vc <= 0.0:
            vc, ac = 0.0, 0.0 if zero else max(ac, 0.0)
            if zero and t_brake <= tt and t_stop is None:
                t_stop = tt
        v[k], a[k] = vc, ac
    s = np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) * 0.5 * dt)])
    s -= np.interp(0.0, t, s)
    stop = None
    if stop_event and t_stop is not None:
        stop = {"t_brake": t_brake, "t_stop": t_stop, "t_go": t_stop + hold, "s_stop": float(np.interp(t_stop, t, s))}
    return Longitudinal(t=t, s=s, v=v, a=a, start_from_rest=bool(start_from_rest), stop=stop)


@dataclass(frozen=True)
class Lateral:
    """Lateral offset d(s): a lane centre, a slow in-lane wander and lane changes."""

    d0: float
    wander_amp: float
    wander_wavelength: float
    wander_phase: float
    changes: tuple  # (s_start, s_end, delta_d, t_start, t_end)

    def d(self, s):
        s = np.asarray(s, dtype=float)
        out = self.d0 + self.wander_amp * np.sin(2 * np.pi * s / self.wander_wavelength + self.wander_phase)
        for sa, sb, dd, *_ in self.changes:
            x = np.clip((s - sa) / (sb - sa), 0.0, 1.0)
            out = out + dd * (1.0 - np.cos(np.pi * x)) / 2.0
        return out

    def dd(self, s):
        """d'(s) = dd/ds."""
        s = np.asarray(s, dtype=float)
        k = 2 * np.pi / self.wander_wavelength
        out = self.wander_amp * k * np.cos(k * s + self.wander_phase)
        for sa, sb, dd, *_ in self.changes:
            x = (s - sa) / (sb - sa)
            inside = (x > 0) & (x < 1)
            out = out + np.where(inside, dd * np.pi / (2.0 * (sb - sa)) * np.sin(np.pi * np.clip(x, 0, 1)), 0.0)
        return out

    def lane_at(self, s) -> np.ndarray:
        """The lane centre offset (without wander) at ``s``."""
        out = np.full(np.shape(s), self.d0, dtype=float)
        for sa, sb, dd, *_ in self.changes:
            out = out + np.where(np.asarray(s) >= (sa + sb) / 2.0, dd, 0.0)
        return out

    def summary(self) -> dict:
        return {
            "lane_offset_start": round(self.d0, 4),
            "wander_amplitude": round(self.wander_amp, 4),
            "lane_changes": [
                {"s_start": round(sa, 3), "s_end": round(sb, 3), "delta_offset": round(dd, 4), "t_start": round(ta, 3), "t_end": round(tb, 3)}
                for sa, sb, dd, ta, tb in self.changes
            ],
        }


def plan_lateral(
    rng: np.random.Generator,
    road: Road,
    lon: Longitudinal,
    duration: float,
    avoid: list[tuple[float, float]],
    lane_changes: bool | None,
) -> Lateral:
    """Start in a random forward lane; maybe change to a neighbour lane (3-5 s, moving > 4 m/s,
    away from the spine intervals in ``avoid``)."""
    lanes = road.fwd_lanes()
    cur = int(rng.integers(len(lanes)))
    wander = (float(rng.uniform(0.0, 0.15)), float(rng.uniform(80.0, 200.0)), float(rng.uniform(0, 2 * np.pi)))
    want = lane_changes if lane_changes is not None else bool(rng.random() < 0.55)
    n_want = 0 if (not want or len(lanes) < 2) else (2 if rng.random() < 0.3 else 1)
    changes = []
    t_free = 0.5
    for _ in range(n_want):
        for _try in range(30):
            T = float(rng.uniform(3.0, 5.0))
            if duration - 0.5 - T <= t_free:
                break
            t0 = float(rng.uniform(t_free, duration - 0.5 - T))
            tt = np.linspace(t0, t0 + T, 20)
            if lon.v_at(tt).min() < 4.0:
                continue
            sa, sb = float(lon.s_at(t0)), float(lon.s_at(t0 + T))
            if any(sa < b + 15.0 and sb > a - 15.0 for a, b in avoid):
                continue
            nxt = cur + (1 if rng.random() < 0.5 else -1)
            if not 0 <= nxt < len(lanes):
                nxt = cur - (nxt - cur)
            changes.append((sa, sb, lanes[nxt] - lanes[cur], t0, t0 + T))
            cur = nxt
            t_free = t0 + T + 5.0
            break
    d0 = lanes[cur] - sum(c[2] for c in changes)
    return Lateral(d0=float(d0), wander_amp=wander[0], wander_wavelength=wander[1], wander_phase=wander[2], changes=tuple(changes))


@dataclass(frozen=True)
class Drive:
    road: Road
    lon: Longitudinal
    lat: Lateral

    def poses(self, t) -> dict:
        """Ego state at times ``t`` (s): x, y, yaw (internal world), speed, s, d, accel."""
        t = np.asarray(t, dtype=float)
        s = self.lon.s_at(t)
        d = self.lat.d(s)
        dd = self.lat.dd(s)
        P = self.road.path
        x, y, th, kap = P.eval(s)
        xy = P.offset_points(s, d)
        yaw = th + np.arctan2(dd, 1.0 - kap * d)
        speed = self.lon.v_at(t) * np.hypot(1.0 - kap * d, dd)
        return {"x": xy[:, 0], "y": xy[:, 1], "yaw": yaw, "speed": speed, "s": s, "d": d, "accel": self.lon.a_at(t)}

    def yaw_rate(self, t) -> np.ndarray:
        """d yaw / dt (rad/s) at times ``t`` (from the simulation grid)."""
        g = self.lon.t
        yaw = np.unwrap(self.poses(g)["yaw"])
        return np.interp(t, g, np.gradient(yaw, g))
