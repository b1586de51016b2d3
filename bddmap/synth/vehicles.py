"""Other vehicles: moving boxes that occlude the road (and cast a shadow under them).

Each vehicle drives along a road at a lateral offset with a precomputed arc length
per simulation time step; ``draw_vehicles`` projects their boxes (a body and a
cabin) with the true camera, far ones first, clipping faces at a near plane.
They are occluders only: nothing about them is in the map truth (their tracks are
summarised in ``synth.json``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..core import geometry as G
from .drive import Drive
from .world import Road, World

_COLOURS = [(235, 235, 235), (185, 185, 190), (40, 40, 42), (40, 40, 170), (150, 80, 30), (110, 110, 112), (70, 110, 150)]


@dataclass(frozen=True)
class Vehicle:
    kind: str  # lead | oncoming | same | cross | parked
    road: Road
    t: np.ndarray  # (N,) simulation times
    s: np.ndarray  # (N,) arc length along the road at those times
    offset: float | None  # constant lateral offset, or None to follow the ego's lateral plan
    reverse: bool  # drives against the road direction
    length: float
    width: float
    height: float
    bgr: tuple

    def state(self, t: float, drive: Drive) -> tuple[float, float, float]:
        """(x, y, heading) of the vehicle's ground centre at time t."""
        s = float(np.interp(t, self.t, self.s))
        P = self.road.path
        if self.offset is None:
            d, dd = float(drive.lat.d(s)), float(drive.lat.dd(s))
        else:
            d, dd = self.offset, 0.0
        x, y, th, kap = P.eval(s)
        xy = P.offset_points(s, d)[0]
        h = float(th[0] + np.arctan2(dd, 1.0 - kap[0] * d)) + (np.pi if self.reverse else 0.0)
        return float(xy[0]), float(xy[1]), h

    def summary(self) -> dict:
        return {
            "kind": self.kind,
            "road": self.road.name,
            "offset": None if self.offset is None else round(self.offset, 4),
            "reverse": self.reverse,
            "s_at_start": round(float(np.interp(0.0, self.t, self.s)), 3),
            "mean_speed": round(float(abs(self.s[-1] - self.s[0]) / (self.t[-1] - self.t[0])), 4),
            "size": [round(self.length, 3), round(self.width, 3), round(self.height, 3)],
        }


def _size(rng):
    if rng.random() < 0.15:  # van / small truck
        return float(rng.uniform(5.5, 7.0)), float(rng.uniform(2.0, 2.3)), float(rng.uniform(2.2, 2.8))
    return float(rng.uniform(4.2, 5.0)), float(rng.uniform(1.75, 1.95)), float(rng.uniform(1.4, 1.75))


def plan_vehicles(rng: np.random.Generator, world: World, drive: Drive, duration: float, count: int | None) -> list[Vehicle]:
    """Up to ``count`` vehicles (None: 0-4 from the seed) that never collide with the ego:
    a queue ahead in the ego's lane, oncoming traffic, traffic in lanes the ego never
    uses, and cross traffic while the ego waits at a junction."""
    n = int(rng.integers(0, 5)) if count is None else int(count)
    road, lon, lat = world.spine, drive.lon, drive.lat
    t = lon.t
    used = {round(float(lat.d0), 3)} | {round(float(lat.d0 + sum(c[2] for c in lat.changes[: i + 1])), 3) for i in range(len(lat.changes))}
    free = [d for d in road.fwd_lanes() if round(d, 3) not in used]
    stop = lon.stop
    junction_stop = stop is not None and any(
        j.cut["spine"][0] - 25 < stop["s_stop"] < j.cut["spine"][0] + 1 for j in world.junctions
    )
    kinds = []
    if not junction_stop and rng.random() < 0.4:
        kinds.append("lead")
    options = (["oncoming"] if road.two_way else []) + (["same"] if free else []) + (["cross"] if junction_stop else [])
    while len(kinds) < n:
        kinds.append(str(rng.choice(options)) if options else ("lead" if not junction_stop else None))
        if kinds[-1] is None:
            kinds.pop()
            break
    kinds = kinds[:n]
    out = []
    n_lead = 0
    lane_speed: dict = {}  # (road, offset) -> speed shared by the vehicles of a lane
    lane_times: dict = {}  # (road, offset) -> meeting / passing times already used

    def free_time(lane, lo, hi, spacing):
        """A value (time or position) in [lo, hi] at least ``spacing`` from those of the lane's
        other vehicles, or None."""
        for _ in range(12):
            tm = float(rng.uniform(lo, max(lo, hi)))
            if all(abs(tm - x) >= spacing for x in lane_times.get(lane, [])):
                lane_times.setdefault(lane, []).append(tm)
                return tm
        return None

    for kind in kinds:
        L, W, H = _size(rng)
        bgr = tuple(float(c) for c in _COLOURS[int(rng.integers(len(_COLOURS)))])
        if kind == "lead":
            tau, gap = float(rng.uniform(0.8, 2.0)), 8.0 + 9.0 * n_lead + float(rng.uniform(0, 4))
            n_lead += 1
            s = np.interp(np.minimum(t + tau, t[-1]), t, lon.s) + gap
            out.append(Vehicle(kind, road, t, s, None, False, L, W, H, bgr))
        elif kind == "oncoming":
            d = float(rng.choice(road.back_lanes()))
            v = lane_speed.setdefault((road.name, d), float(rng.uniform(7.0, 14.0)))
            tm = free_time((road.name, d), 0.1 * duration, 0.9 * duration, 1.2)
            if tm is None:
                continue
            s0 = float(lon.s_at(tm)) + v * tm
            out.append(Vehicle(kind, road, t, s0 - v * t, d, True, L, W, H, bgr))
        elif kind == "same":
            d = float(rng.choice(free))
            v = lane_speed.setdefault((road.name, d), float(max(3.0, rng.uniform(0.7, 1.2) * max(lon.v.mean(), 3.0))))
            # same speed per lane and >= 12 m apart at t = 0: they never run into each other
            gap0 = free_time((road.name, d), -30.0, 80.0, 12.0)
            if gap0 is None:
                continue
            s0 = float(lon.s_at(0.0)) + gap0
            out.append(Vehicle(kind, road, t, s0 + v * t, d, False, L, W, H, bgr))
        elif kind == "cross":
            j = min(world.junctions, key=lambda j: abs(j.cut["spine"][0] - stop["s_stop"]))
            cr = j.cross
            lanes = [(d, False) for d in cr.fwd_lanes()] + [(d, True) for d in cr.back_lanes()]
            d, rev = lanes[int(rng.integers(len(lanes)))]
            v = lane_speed.setdefault((cr.name, d), float(rng.uniform(7.0, 12.0)))
            tp = free_time((cr.name, d), stop["t_stop"] + 0.5, stop["t_go"] - 1.5, 10.0 / v)
            if tp is None:
                continue
            sgn = -1.0 if rev else 1.0
            out.append(Vehicle(kind, cr, t, sgn * v * (t - tp), d, rev, L, W, H, bgr))
    return out


def plan_parked(rng: np.random.Generator, world: World, drive: Drive, duration: float, count: int) -> list[Vehicle]:
    """``count`` cars parked along the spine's right curb, over the road's edge: their centre on the
    curb (half over the sidewalk), or further out where the shoulder is narrow, so that no car
    reaches more than 0.2 m past the edge line into the lane; along the stretch the ego drives
    (and up to 15 m beyond it, ahead in the last frames), away from the junctions, at least 12 m
    apart.  Drawn from a stream of their own."""
    if count <= 0:
        return []
    road, lon = world.spine, drive.lon
    lo, hi = float(lon.s.min()) + 10.0, float(lon.s.max()) + 15.0
    zones = [(j.cut["spine"][0] - 8.0, j.cut["spine"][1] + 8.0) for j in world.junctions]
    t = np.array([0.0, max(duration, 1e-3)])
    out, used = [], []
    for _ in range(40 * count):
        if len(out) >= count or hi <= lo:
            break
        s0 = float(rng.uniform(lo, hi))
        if any(a <= s0 <= b for a, b in zones) or any(abs(s0 - u) < 12.0 for u in used):
            continue
        L, W, H = _size(rng)
        bgr = tuple(float(c) for c in _COLOURS[int(rng.integers(len(_COLOURS)))])
        used.append(s0)
        into_road = min(0.0, road.shoulder + 0.2 - W / 2.0)  # the centre's offset from the curb, towards the road
        out.append(Vehicle("parked", road, t, np.array([s0, s0]), float(road.curb_right + into_road), False, L, W, H, bgr))
    return out


# ----------------------------------------------------------------------------- drawing
def _clip_near(poly: np.ndarray, z_near: float) -> np.ndarray:
    """Sutherland-Hodgman clip of a camera-frame polygon (N, 3) to z >= z_near."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= z_near, b[2] >= z_near
        if ina:
            out.append(a)
        if ina != inb:
            f = (z_near - a[2]) / (b[2] - a[2])
            out.append(a + f * (b - a))
    return np.array(out)


def _box_faces(cx, cy, h, L, W, z0, z1, x_front, x_back):
    """Faces (list of (4, 3) world arrays, outward normal label) of a box aligned with heading h."""
    c, s = np.cos(h), np.sin(h)
    fwd, left = np.array([c, s, 0.0]), np.array([-s, c, 0.0])
    base = np.array([cx, cy, 0.0])

    def P(xl, yl, z):
        return base + xl * fwd + yl * left + np.array([0, 0, z])

    xf, xb, yl, yr = x_front, x_back, W / 2, -W / 2
    return [
        (np.array([P(xf, yr, z0), P(xf, yl, z0), P(xf, yl, z1), P(xf, yr, z1)]), "front", fwd),
        (np.array([P(xb, yl, z0), P(xb, yr, z0), P(xb, yr, z1), P(xb, yl, z1)]), "back", -fwd),
        (np.array([P(xb, yl, z0), P(xf, yl, z0), P(xf, yl, z1), P(xb, yl, z1)]), "left", left),
        (np.array([P(xf, yr, z0), P(xb, yr, z0), P(xb, yr, z1), P(xf, yr, z1)]), "right", -left),
        (np.array([P(xb, yr, z1), P(xb, yl, z1), P(xf, yl, z1), P(xf, yr, z1)]), "top", np.array([0, 0, 1.0])),
    ]


_SHADE = {"front": 0.9, "back": 0.8, "left": 0.7, "right": 0.7, "top": 1.1}


def draw_vehicles(img: np.ndarray, vehicles: list[Vehicle], t: float, drive: Drive, pose, K, cam_from_ego, z_near: float = 0.3):
    """Draw the vehicles into ``img`` (BGR uint8, in place) for ego ``pose`` (x, y, yaw) at time t."""
    if not vehicles:
        return
    ego_from_world = np.linalg.inv(G.world_from_ego(np.asarray(pose, float)))
    E = np.eye(4)
    E[:2, :2] = ego_from_world[:2, :2]
    E[:2, 3] = ego_from_world[:2, 2]
    cam_from_world = cam_from_ego @ E
    R, T = cam_from_world[:3, :3], cam_from_world[:3, 3]
    items = []
    for v in vehicles:
        x, y, h = v.state(t, drive)
        centre = R @ np.array([x, y, 0.7]) + T
        if centre[2] < -v.length or np.linalg.norm(centre) > 160.0:
            continue
        items.append((float(np.linalg.norm(centre)), v, x, y, h))
    items.sort(key=lambda it: -it[0])
    H, W = img.shape[:2]
    for _, v, x, y, h in items:
        L, Wd = v.length, v.width
        z_body = min(1.0, 0.55 * v.height)
        # shadow on the ground under the car
        c, s = np.cos(h), np.sin(h)
        fwd, left = np.array([c, s]), np.array([-s, c])
        quad = np.array([[x, y]]) + np.array([(L / 2 + 0.3) * fwd + (Wd / 2 + 0.25) * left, (L / 2 + 0.3) * fwd - (Wd / 2 + 0.25) * left, -(L / 2 + 0.3) * fwd - (Wd / 2 + 0.25) * left, -(L / 2 + 0.3) * fwd + (Wd / 2 + 0.25) * left])
        pc = np.c_[quad, np.zeros(4)] @ R.T + T
        pc = _clip_near(pc, z_near)
        if len(pc) >= 3:
            uv = pc @ K.T
            uv = uv[:, :2] / uv[:, 2:3]
            _darken(img, uv, 0.45)
        faces = _box_faces(x, y, h, L, Wd, 0.22, z_body, L / 2, -L / 2)
        cab_front = L / 2 - (0.30 * L if v.height < 2.0 else 0.05 * L)
        faces += _box_faces(x, y, h, L, Wd - 0.12, z_body, v.height, cab_front, -L / 2 + 0.12 * L)
        for n_face, (poly, label, normal) in enumerate(faces):
            pc = poly @ R.T + T
            ncam = R @ normal
            if ncam @ pc[0] >= 0:  # back face
                continue
            pc = _clip_near(pc, z_near)
            if len(pc) < 3:
                continue
            uv = pc @ K.T
            uv = uv[:, :2] / uv[:, 2:3]
            if uv[:, 0].max() < 0 or uv[:, 0].min() >= W or uv[:, 1].max() < 0 or uv[:, 1].min() >= H:
                continue
            cabin = n_face >= 5
            if cabin and label != "top":
                col = np.array([52.0, 48.0, 44.0]) + 0.15 * np.array(v.bgr)  # glass
            else:
                col = np.array(v.bgr) * _SHADE[label]
            pts = np.round(np.clip(uv, -4 * W, 5 * W) * 16).astype(np.int32)
            cv2.fillConvexPoly(img, pts, tuple(float(c) for c in np.clip(col, 0, 255)), lineType=cv2.LINE_AA, shift=4)


def _darken(img, uv, factor):
    H, W = img.shape[:2]
    x0, y0 = np.floor(uv.min(axis=0)).astype(int)
    x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if x1 <= x0 or y1 <= y0:
        return
    m = np.zeros((y1 - y0, x1 - x0), np.uint8)
    pts = np.round((uv - [x0, y0]) * 16).astype(np.int32)
    cv2.fillConvexPoly(m, pts, 255, lineType=cv2.LINE_AA, shift=4)
    roi = img[y0:y1, x0:x1]
    k = (1.0 - (1.0 - factor) * (m.astype(np.float32) / 255.0))[..., None]
    roi[:] = (roi * k).astype(np.uint8)
