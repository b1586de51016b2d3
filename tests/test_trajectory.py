import json
from pathlib import Path

import numpy as np
import pytest

from bddmap.core import schemas
from bddmap.core.errors import RejectedClip
from bddmap.core.geometry import GeoOrigin, course_from_yaw, wrap_angle
from bddmap.core.products import Trajectory
from bddmap.ingest.info import read_info
from bddmap.trajectory.config import TrajectoryConfig
from bddmap.trajectory.fixes import clean_fixes
from bddmap.trajectory.stage import REASONS, compute_trajectory
from conftest import BDD_MOVING, BDD_STATIONARY

START_MS = 1_500_000_000_000
ORIGIN = GeoOrigin(40.70, -73.80)
FPS = 10.0


def drive(duration=20.0, speed=10.0, yaw=0.3, t_stop=None, accuracy=5.0, start_offset=0.2):
    """Fixes (1 Hz) of a car driving straight at ``speed`` on heading ``yaw`` (world
    frame), stopped until ``t_stop`` when given.  Returns a list of BDD location dicts."""
    t = np.arange(start_offset, duration + 1.0, 1.0)
    moving_t = np.clip(t - (t_stop or 0.0), 0.0, None)
    s = speed * moving_t
    x, y = s * np.cos(yaw), s * np.sin(yaw)
    lat, lon, _ = ORIGIN.geo_from_world(x, y)
    v = np.where(t >= (t_stop or 0.0), speed, 0.0)
    course = float(course_from_yaw(yaw))
    return [
        {"timestamp": START_MS + int(round(1000 * ti)), "latitude": float(la), "longitude": float(lo),
         "speed": float(vi), "course": course, "accuracy": accuracy}
        for ti, la, lo, vi in zip(t, lat, lon, v)
    ]


def info_file(path: Path, locations, duration=20.0, **extra) -> Path:
    obj = {"rideID": "0123456789", "filename": "abcdef01-x.mov", "startTime": START_MS,
           "endTime": START_MS + int(duration * 1000), "locations": locations, **extra}
    path.write_text(json.dumps(obj))
    return path


def traj(path, duration=20.0, **cfg):
    return compute_trajectory(read_info(path), FPS, int(duration * FPS), TrajectoryConfig(**cfg))


# ------------------------------------------------------------------ a clean drive
def test_straight_drive(tmp_path):
    p = info_file(tmp_path / "i.json", drive())
    t = traj(p)
    assert t.frame_count == 200 and t.fps == FPS
    np.testing.assert_allclose(t.t[:3], [0.0, 0.1, 0.2])
    # truth: x = 10 (t - 0.2) along heading 0.3, relative to the first fix
    s = 10.0 * (t.t - 0.2)
    np.testing.assert_allclose(t.x, s * np.cos(0.3), atol=0.05)
    np.testing.assert_allclose(t.y, s * np.sin(0.3), atol=0.05)
    np.testing.assert_allclose(t.yaw, 0.3, atol=1e-3)
    np.testing.assert_allclose(t.speed, 10.0, atol=0.05)
    assert t.moving.all()
    r = t.report
    assert r["n_used"] == 21 and r["max_gap_s"] == 1.0 and r["median_accuracy_m"] == 5.0
    assert r["distance_travelled_m"] == pytest.approx(199.0, abs=0.5)
    assert r["speed_agreement_mps"] < 0.05 and r["max_implied_speed_mps"] == pytest.approx(10.0, abs=0.01)
    assert t.origin.latitude == pytest.approx(read_info(p).lat[0])


def test_stopped_at_start_takes_first_heading_and_holds_while_stopped(tmp_path):
    p = info_file(tmp_path / "i.json", drive(t_stop=6.0, yaw=-2.0))
    t = traj(p)
    stopped = t.t < 4.5  # the crafted car jumps from 0 to 10 m/s at 6.2 s: the smoother starts a little early
    assert not t.moving[stopped].any() and t.moving[t.t > 7.5].all()
    np.testing.assert_allclose(t.yaw, -2.0, atol=2e-3)  # the first moving heading, held from frame 0
    assert np.ptp(t.x[stopped]) < 0.1 and np.ptp(t.y[stopped]) < 0.1  # no creeping while stopped


def test_a_stop_holds_the_heading_of_the_path_before_it_not_of_the_last_velocity():
    """A car driving east, its velocity 5 deg off at the last moving frame (a slow car's noisy
    direction), then standing: the frames of the stop take the direction of the last 10 m of
    path (east), the frames before it started that of its first 10 m; without the chord, or on
    a path too short for half of it, the velocity's."""
    from bddmap.trajectory.smooth import yaw_from_velocity

    n = 60
    moving = np.zeros(n, bool)
    moving[10:40] = True  # standing 0-9, driving 10-39, stopped 40-59
    x = np.clip(np.arange(n) - 10.0, 0.0, 29.0)  # 1 m per frame while moving
    xy = np.c_[x, np.zeros(n)]
    off = np.radians(5.0)
    v = np.tile([1.0, 0.0], (n, 1))
    v[39] = [np.cos(off), np.sin(off)]  # the last moving frame's direction, 5 deg off
    v[10] = [np.cos(-off), np.sin(-off)]  # ... and the first's, -5 deg
    plain = yaw_from_velocity(v, moving, 0.0)
    assert np.allclose(plain[40:], off) and np.allclose(plain[:10], -off)
    chord = yaw_from_velocity(v, moving, 0.0, xy, 10.0)
    assert np.allclose(chord[40:], 0.0) and np.allclose(chord[:10], 0.0) and np.allclose(chord[10:40], plain[10:40])
    short = yaw_from_velocity(v, moving, 0.0, xy, 70.0)  # a 70 m chord: the 29 m path is under half of it
    assert np.allclose(short, plain)
    assert np.allclose(yaw_from_velocity(v, np.zeros(n, bool), 0.3, xy, 10.0), 0.3)  # never moving: the fallback


def test_a_stop_just_after_a_tight_turn_keeps_the_velocity_heading():
    """A 90 deg turn of 12 m radius, then a stop: a 10 m chord would lag the heading by some 24 deg,
    so where the path turns by more than hold_max_turn_deg over the chord the velocity's stays; a
    car that crept backwards (path length but no net displacement) keeps it too."""
    from bddmap.trajectory.smooth import yaw_from_velocity

    R, n = 12.0, 80
    th = np.linspace(-np.pi / 2, 0.0, 40)  # the quarter circle, heading from 0 to 90 deg
    xy = np.vstack([np.c_[np.linspace(-30.0, 0.0, 30), np.full(30, -R)],  # straight east ...
                    np.c_[R * np.cos(th), R * np.sin(th)],  # ... then turning left ...
                    np.tile([R, 0.0], (n - 70, 1))])  # ... then standing
    moving = np.r_[np.ones(70, bool), np.zeros(n - 70, bool)]
    v = np.gradient(xy, axis=0)
    v[70:] = 0.0
    yaw = yaw_from_velocity(v, moving, 0.0, xy, 10.0, 8.0)
    assert abs(np.degrees(yaw[75]) - 90.0) < 3.0  # the velocity's heading, not the chord's ~66 deg
    assert abs(np.degrees(yaw_from_velocity(v, moving, 0.0, xy, 10.0, 90.0)[75]) - 90.0) > 15.0  # ungated: the lag
    back = np.r_[np.arange(0.0, 6.0), np.arange(6.0, 0.0, -1.0), np.zeros(8)]  # 6 m on, 6 m back: 12 m of path
    mv = np.r_[np.ones(12, bool), np.zeros(8, bool)]
    vel = np.c_[np.gradient(back), np.full(20, 0.1)]  # the last velocity points west, a little north
    got = yaw_from_velocity(vel, mv, 0.0, np.c_[back, np.zeros(20)], 10.0)
    assert np.allclose(got[12:], np.arctan2(vel[11, 1], vel[11, 0]))


def test_timestamp_repairs(tmp_path):
    locs = drive()
    locs.insert(5, dict(locs[4]))  # exact duplicate
    locs[8], locs[9] = locs[9], locs[8]  # tiny reordering
    locs.append(dict(locs[0], latitude=float("nan")))  # invalid, NaN latitude
    p = info_file(tmp_path / "i.json", locs)
    fx = clean_fixes(read_info(p))
    assert np.all(np.diff(fx.t_ms) > 0)
    s = fx.stats
    assert (s["n_duplicates"], s["n_reordered"], s["n_invalid"], s["n_valid"]) == (1, 1, 1, 22)
    t = traj(p)
    np.testing.assert_allclose(t.yaw, 0.3, atol=1e-3)


def test_stale_repeats_are_not_positions(tmp_path):
    locs = drive()
    for k in (6, 7):  # the phone repeats fix 5 while the car keeps going
        locs[k] = dict(locs[5], timestamp=locs[k]["timestamp"])
    p = info_file(tmp_path / "i.json", locs)
    fx = clean_fixes(read_info(p))
    assert fx.stale.sum() == 2
    t = traj(p)
    s = 10.0 * (t.t - 0.2)
    np.testing.assert_allclose(t.x, s * np.cos(0.3), atol=0.1)  # speed and course bridge the stale fixes


def test_outlier_fix_is_down_weighted(tmp_path):
    locs = drive(accuracy=5.0)
    x, y, _ = ORIGIN.world_from_geo(locs[10]["latitude"], locs[10]["longitude"])
    lat, lon, _ = ORIGIN.geo_from_world(x, y + 25.0)  # one fix 25 m off (5 sigma)
    locs[10].update(latitude=float(lat), longitude=float(lon))
    t = traj(info_file(tmp_path / "i.json", locs))
    assert t.report["n_outliers"] >= 1
    s = 10.0 * (t.t - 0.2)
    assert np.max(np.hypot(t.x - s * np.cos(0.3), t.y - s * np.sin(0.3))) < 2.0


# ------------------------------------------------------------------ every rejection reason
def _gap(locs):
    return locs[:5] + locs[9:]


def _many_conflicts(locs):
    out = []
    for l in locs:
        out += [l, dict(l, latitude=l["latitude"] + 1e-4)]
    return out


def _jump(locs):
    locs[10] = dict(locs[10], latitude=locs[10]["latitude"] + 0.002)  # 220 m away for one second
    return locs


CASES = {
    "too_short": dict(duration=5.0),
    "too_few_fixes": dict(edit=lambda locs: []),
    "bad_timestamps": dict(edit=_many_conflicts),
    "gps_gap": dict(edit=_gap),
    "stationary": dict(drive=dict(speed=0.0)),
    "poor_accuracy": dict(drive=dict(accuracy=35.0)),
    "implausible_speed": dict(edit=_jump),
    "speed_mismatch": dict(edit=lambda locs: [dict(l, speed=30.0) for l in locs]),
}


def crafted_info(tmp_path, reason) -> tuple[Path, float]:
    case = CASES[reason]
    duration = case.get("duration", 20.0)
    locs = drive(duration=duration, **case.get("drive", {}))
    locs = case.get("edit", lambda l: l)(locs)
    return info_file(tmp_path / f"{reason}.json", locs, duration=duration), duration


def test_cases_cover_every_reason():
    assert set(CASES) == set(REASONS)


@pytest.mark.parametrize("reason", sorted(CASES))
def test_rejection_reasons(tmp_path, reason):
    p, duration = crafted_info(tmp_path, reason)
    with pytest.raises(RejectedClip) as e:
        traj(p, duration=duration)
    r = e.value
    assert r.reason == reason and r.stage == "trajectory"
    assert r.message and "\n" not in r.message
    json.dumps(r.details, allow_nan=False)  # machine-readable figures


def test_gap_at_the_start_of_the_video(tmp_path):
    locs = [l for l in drive() if l["timestamp"] >= START_MS + 3000]
    with pytest.raises(RejectedClip, match="before the first fix") as e:
        traj(info_file(tmp_path / "i.json", locs))
    assert e.value.reason == "gps_gap"


def test_fixes_that_start_late_map_with_the_gps_lag(tmp_path):
    """A receiver 3.3 s late (its fixes start 3.3 s into the video and end 2.3 s after it, as in a real
    BDD100K file): rejected with the hint, mapped with --gps-lag 3.3 at the true positions."""
    lag = 3.3
    true = drive(duration=25.0, start_offset=0.0)  # where the car was at 0, 1, 2 ... s
    locs = [{**l, "timestamp": l["timestamp"] + int(lag * 1000)} for l in true]  # stamped 3.3 s late
    locs = [l for l in locs if l["timestamp"] <= START_MS + 22_300]
    p = info_file(tmp_path / "i.json", locs)
    with pytest.raises(RejectedClip, match=r"before the first fix \(if the GPS runs late, --gps-lag 3.3") as e:
        traj(p)
    assert e.value.reason == "gps_gap"
    t = traj(p, gps_lag_s=lag)
    x = 10.0 * np.arange(t.frame_count) / FPS  # the true distance along the heading
    along = t.x * np.cos(0.3) + t.y * np.sin(0.3)
    assert np.max(np.abs(along - x)) < 1.0
    late = traj(info_file(tmp_path / "j.json", [l for l in locs if l["timestamp"] >= START_MS + 3300]),
                gps_lag_s=lag)  # the same, the fixes before the video dropped: still mapped
    assert late.frame_count == t.frame_count
    with pytest.raises(RejectedClip, match=r"after the last fix \(at most 5.3 s allowed\)"):  # 5.3 = 2 + the lag
        traj(info_file(tmp_path / "k.json", [l for l in locs if l["timestamp"] <= START_MS + 14_000]), gps_lag_s=lag)


def test_thresholds_are_configurable(tmp_path):
    p, duration = crafted_info(tmp_path, "gps_gap")
    t = traj(p, duration=duration, max_gap_s=6.0)
    assert t.report["max_gap_s"] == 5.0


# ------------------------------------------------------------------ real BDD100K files
def test_real_moving_clip(bdd_info_dir):
    t = compute_trajectory(read_info(bdd_info_dir / f"{BDD_MOVING}.json"), 30.0, 1200)
    r = t.report
    assert 150 < r["distance_travelled_m"] < 220 and r["n_used"] == 41 and r["n_stale"] >= 2
    # 5-20 s: straight at 7-8 m/s on course ~242.4 deg (yaw = 90 - 242.4 deg)
    seg = (t.t > 5) & (t.t < 20)
    assert np.all(t.speed[seg] > 5)
    assert np.degrees(np.abs(wrap_angle(t.yaw[seg] - np.radians(90 - 242.4)))).max() < 2.0
    assert not t.moving[0]  # it starts stopped, with the first moving heading
    assert abs(wrap_angle(t.yaw[0] - t.yaw[seg][0])) < np.radians(3)


def test_real_stationary_clip(bdd_info_dir):
    with pytest.raises(RejectedClip) as e:
        compute_trajectory(read_info(bdd_info_dir / f"{BDD_STATIONARY}.json"), 30.0, 1200)
    assert e.value.reason == "stationary"
    assert e.value.details["distance_travelled_m"] < 10


# ------------------------------------------------------------------ file format
def test_json_round_trip_and_schema(tmp_path):
    t = traj(info_file(tmp_path / "i.json", drive()))
    d = json.loads(json.dumps(t.to_json("clip1")))
    schemas.validate("trajectory", d)
    assert len(d["frames"]["x"]) == d["frame_count"] == 200
    t2 = Trajectory.from_json(d)
    np.testing.assert_allclose(t2.poses, t.poses, atol=1e-4)
    assert t2.origin == t.origin and t2.report == t.report


# ------------------------------------------------------------------ accuracy on a simulated drive
def simulate(seed, dur=40.0, fps=30.0, gm_sigma=2.5, gm_tau=30.0, white=1.5, speed_noise=0.2, course_noise=1.0):
    """A drive (stop, accelerate, two turns, brake) with 1 Hz GPS: first-order Gauss-Markov
    position error plus white noise; course frozen below 1 m/s.  Truth in the world
    frame of the first fix."""
    rng = np.random.default_rng(seed)
    n = int(dur * fps)
    t = np.arange(n) / fps
    v = np.zeros(n)
    t_go, vmax = rng.uniform(1, 4), rng.uniform(8, 14)
    for i in range(1, n):
        a = 0.0 if t[i] < t_go else (-2.5 if t[i] > dur - 6 else (2.0 if v[i - 1] < vmax else 0.0))
        v[i] = max(0.0, v[i - 1] + a / fps)
    rate = np.radians(1.0) * np.sin(t / 5) * (v > 1)
    for _ in range(2):
        tc, w, half = rng.uniform(10, 30), np.radians(rng.uniform(10, 20)) * rng.choice([-1, 1]), rng.uniform(1.5, 3)
        rate += np.where(np.abs(t - tc) < half, w, 0.0) * (v > 2)
    yaw = rng.uniform(-np.pi, np.pi) + np.cumsum(rate) / fps
    x, y = np.cumsum(v * np.cos(yaw)) / fps, np.cumsum(v * np.sin(yaw)) / fps
    tg = np.arange(rng.uniform(-1, 0), dur + 1, 1.0)
    a = np.exp(-1 / gm_tau)
    err = np.zeros((tg.size, 2))
    err[0] = rng.normal(0, gm_sigma, 2)
    for k in range(1, tg.size):
        err[k] = a * err[k - 1] + rng.normal(0, gm_sigma * np.sqrt(1 - a * a), 2)
    err += rng.normal(0, white, err.shape)
    gx, gy = np.interp(tg, t, x) + err[:, 0], np.interp(tg, t, y) + err[:, 1]
    vg = np.interp(tg, t, v)
    sp = np.where(vg < 0.05, 0.0, np.clip(vg + rng.normal(0, speed_noise, tg.size), 0, None))
    crs = course_from_yaw(np.interp(tg, t, yaw) + np.radians(rng.normal(0, course_noise, tg.size)))
    for k in range(1, tg.size):
        if vg[k] < 1.0:
            crs[k] = crs[k - 1]
    lat, lon, _ = ORIGIN.geo_from_world(gx, gy)
    o = GeoOrigin(float(lat[0]), float(lon[0]))
    tx, ty, _ = o.world_from_geo(*ORIGIN.geo_from_world(x, y)[:2])
    fx, fy, _ = o.world_from_geo(lat, lon)
    locs = [{"timestamp": START_MS + 1000 * ti, "latitude": la, "longitude": lo, "speed": s, "course": c, "accuracy": 10.0}
            for ti, la, lo, s, c in zip(tg, lat, lon, sp, crs)]
    truth = {"x": tx, "y": ty, "yaw": yaw, "v": v, "fix_t": tg, "fix_x": fx, "fix_y": fy}
    return locs, truth, n, fps


def accuracy(t: Trajectory, truth) -> dict:
    pos = float(np.sqrt(np.mean((t.x - truth["x"]) ** 2 + (t.y - truth["y"]) ** 2)))
    inside = (truth["fix_t"] >= 0) & (truth["fix_t"] <= t.t[-1])
    tt = np.arange(truth["x"].size) / t.fps
    ex = truth["fix_x"][inside] - np.interp(truth["fix_t"][inside], tt, truth["x"])
    ey = truth["fix_y"][inside] - np.interp(truth["fix_t"][inside], tt, truth["y"])
    raw = float(np.sqrt(np.mean(ex**2 + ey**2)))
    fast = truth["v"] > 4.0
    yaw = float(np.degrees(np.sqrt(np.mean(wrap_angle(t.yaw[fast] - truth["yaw"][fast]) ** 2))))
    return {"pos_rmse": pos, "raw_rmse": raw, "yaw_rmse_deg": yaw}


@pytest.mark.parametrize("seed", range(4))
def test_accuracy_on_simulated_drive(tmp_path, seed):
    locs, truth, n, fps = simulate(seed)
    p = info_file(tmp_path / "i.json", locs, duration=n / fps)
    t = compute_trajectory(read_info(p), fps, n)
    acc = accuracy(t, truth)
    assert acc["pos_rmse"] < acc["raw_rmse"], acc
    assert acc["yaw_rmse_deg"] <= 2.0, acc


# ------------------------------------------------------------------ accuracy on bddmap.synth clips
def _synth():
    import bddmap.synth

    return bddmap.synth


def synth_accuracy(t: Trajectory, truth_x, truth_y, truth_yaw, truth_speed, raw_error) -> dict:
    fast = truth_speed > 4.0
    return {
        "pos_rmse": float(np.sqrt(np.mean((t.x - truth_x) ** 2 + (t.y - truth_y) ** 2))),
        "raw_rmse": float(np.sqrt(np.mean(np.sum(raw_error**2, axis=1)))),
        "yaw_rmse_deg": float(np.degrees(np.sqrt(np.mean(wrap_angle(t.yaw[fast] - truth_yaw[fast]) ** 2)))),
    }


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_accuracy_on_synth_plans(tmp_path, seed):
    """The synth's GPS (Gauss-Markov error, noisy speed/course, frozen course when stopped)
    without rendering pixels: smoothed poses beat the raw fixes, yaw within 2 degrees."""
    synth = _synth()
    p = synth.plan(synth.SynthConfig(seed=seed))
    info = tmp_path / "info.json"
    info.write_text(json.dumps(p.info()))
    t = compute_trajectory(read_info(info), synth.FPS, p.n_frames)  # these seeds draw ordinary drives: accepted
    x, y, yaw = p.to_truth.poses(*p.poses_internal.T)
    raw = p.gps.applied_error[~p.gps.repeated]
    acc = synth_accuracy(t, x, y, yaw, p.speed, raw)
    assert acc["pos_rmse"] < acc["raw_rmse"], acc
    assert acc["yaw_rmse_deg"] <= 2.0, acc


def test_synth_clip_end_to_end(tmp_path, synth_clip):
    """A rendered synthetic clip through `bddmap trajectory`; compared with truth/poses.json."""
    _synth()
    from bddmap.cli import main
    from bddmap.core.clipdir import ClipDir

    res = synth_clip(seed=5, width=96, height=64, duration=12.0)  # shared files: write elsewhere (--out)
    assert main(["trajectory", str(res.video), "--out", str(tmp_path / "clip"), "-q"]) == 0
    clip = ClipDir(tmp_path / "clip")
    t = clip.load_trajectory()
    truth = json.loads(res.poses.read_text())
    tx, ty, tyaw, tv = (np.array([f[k] for f in truth["frames"]]) for k in ("x", "y", "yaw", "speed"))
    assert t.frame_count == len(tx) == res.n_frames
    assert t.origin == GeoOrigin.from_json(truth["geo_origin"])
    info = read_info(res.info)
    fx, fy, _ = t.origin.world_from_geo(info.lat, info.lon)
    ti = (info.t_ms - info.start_ms) / 1000.0
    inside = (ti >= 0) & (ti <= t.t[-1])
    raw = np.c_[fx[inside] - np.interp(ti[inside], t.t, tx), fy[inside] - np.interp(ti[inside], t.t, ty)]
    acc = synth_accuracy(t, tx, ty, tyaw, tv, raw)
    assert acc["pos_rmse"] < acc["raw_rmse"], acc
    assert acc["yaw_rmse_deg"] <= 2.0, acc


def test_hermite_matches_scipy():
    from scipy.interpolate import CubicHermiteSpline

    from bddmap.trajectory.smooth import hermite

    rng = np.random.default_rng(3)
    t = np.cumsum(rng.uniform(0.2, 1.5, 12))
    p, m = rng.normal(size=(12, 2)), rng.normal(size=(12, 2))
    t_out = np.linspace(t[0] - 0.3, t[-1] + 0.3, 500)
    ref = CubicHermiteSpline(t, p, m, axis=0)
    pos, vel = hermite(t, p, m, t_out)
    assert np.allclose(pos, ref(t_out), atol=1e-9) and np.allclose(vel, ref(t_out, 1), atol=1e-9)
    pk, vk = hermite(t, p, m, t)  # interpolates values and slopes at the knots
    assert np.allclose(pk, p) and np.allclose(vk, m)
