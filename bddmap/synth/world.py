"""The synthetic road world: roads, lane markings, crossings and curbs as vector geometry.

Convention:
    Internal world frame: ENU metres about the clip's *true* origin (the road centre
    where the ego starts).  The files in ``truth/`` are re-expressed in the frame of
    the first GPS fix (``truth.py``); nothing here knows about GPS.
    Traffic drives on the right.  The first road (the *spine*) is the one the ego
    follows, in the direction of increasing arc length ``s``.

Everything painted is in ``World.layers`` (shapely polygons, drawn by
``texture.py``; the paint itself is ``markings.py``); everything a map annotator
would label is in ``World.elements`` (divider / ped_crossing / boundary, the
project's three classes).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from shapely.geometry import LineString, Polygon
from shapely.ops import linemerge, unary_union

from .markings import CROSSING_DEPTH_M, Painter, _subtract_intervals, band_polygon, polygons
from .path import Path, Segment


@dataclass(frozen=True)
class Road:
    """One road along ``path`` between arc lengths ``s_min`` and ``s_max``.

    ``n_fwd`` lanes drive in the path direction (on the right), ``n_back`` against
    it (``n_back = 0``: one-way).  Offsets are to the left of the path direction;
    on a two-way road the path is the centre line (double yellow).
    """

    name: str
    path: Path
    s_min: float
    s_max: float
    lane_width: float
    n_fwd: int
    n_back: int
    shoulder: float  # edge line -> curb (m)

    @property
    def two_way(self) -> bool:
        return self.n_back > 0

    @property
    def right_edge(self) -> float:
        return -self.n_fwd * self.lane_width if self.two_way else -self.n_fwd * self.lane_width / 2.0

    @property
    def left_edge(self) -> float:
        return self.n_back * self.lane_width if self.two_way else self.n_fwd * self.lane_width / 2.0

    @property
    def curb_right(self) -> float:
        return self.right_edge - self.shoulder

    @property
    def curb_left(self) -> float:
        return self.left_edge + self.shoulder

    @property
    def half_width(self) -> float:
        """Half the curb-to-curb width (m)."""
        return (self.curb_left - self.curb_right) / 2.0

    @property
    def reach(self) -> float:
        """Largest distance from the path to a curb (m)."""
        return max(-self.curb_right, self.curb_left)

    def fwd_lanes(self) -> list[float]:
        """Centre offsets of the lanes in the path direction, rightmost first."""
        return [self.right_edge + (k + 0.5) * self.lane_width for k in range(self.n_fwd)]

    def back_lanes(self) -> list[float]:
        """Centre offsets of the oncoming lanes, nearest to the centre line first."""
        return [(k + 0.5) * self.lane_width for k in range(self.n_back)]

    def summary(self) -> dict:
        return {
            "name": self.name,
            "lanes": self.n_fwd + self.n_back,
            "lanes_forward": self.n_fwd,
            "lanes_oncoming": self.n_back,
            "two_way": self.two_way,
            "lane_width": round(self.lane_width, 4),
            "shoulder": round(self.shoulder, 4),
            "curves": self.path.arcs(),
        }


@dataclass(frozen=True)
class Junction:
    """The spine crossing another road at spine arc length ``s_spine``."""

    name: str
    s_spine: float
    angle: float  # rad, crossing road heading minus spine heading
    cross: Road
    cut: dict  # road name -> (s_lo, s_hi): no longitudinal markings there
    approach: dict  # road name -> distance from the centre to the crossing's near edge


@dataclass
class World:
    roads: list[Road]
    junctions: list[Junction]
    elements: list[tuple[str, object, dict]]  # (class, shapely geometry, attributes)
    layers: dict[str, list]  # layer name -> list of shapely Polygons
    style: dict  # colours and texture parameters
    road_area: Polygon | None = None
    stats: dict = field(default_factory=dict)

    @property
    def spine(self) -> Road:
        return self.roads[0]

    def summary(self) -> dict:
        return {
            "roads": [r.summary() for r in self.roads],
            "intersections": [
                {
                    "name": j.name,
                    "s_spine": round(j.s_spine, 3),
                    "angle_deg": round(float(np.degrees(j.angle)), 3),
                    "cross_road": j.cross.name,
                }
                for j in self.junctions
            ],
            "curves": self.spine.path.arcs(),
            "style": self.style,
            "counts": {c: sum(1 for e in self.elements if e[0] == c) for c in ("divider", "ped_crossing", "boundary")},
        }


# ----------------------------------------------------------------------------- spec
@dataclass(frozen=True)
class WorldSpec:
    """The random choices that the drive depends on (drawn before the drive)."""

    scenario: str
    lane_width: float
    n_fwd: int
    n_back: int
    shoulder: float
    radius: float | None  # curve radius of the spine centre line (m)
    turn: int  # +1 left, -1 right
    heading0: float

    @property
    def speed_cap(self) -> float:
        """Highest comfortable speed (m/s): 20 m/s, or lateral acceleration <= 2 m/s^2 on the curve."""
        if self.radius is None:
            return 20.0
        half = (self.n_fwd + self.n_back) * self.lane_width
        return float(min(20.0, np.sqrt(2.0 * max(self.radius - half, 20.0))))


def draw_spec(rng: np.random.Generator, scenario: str) -> WorldSpec:
    lanes = int(rng.choice([2, 3, 4], p=[0.4, 0.25, 0.35]))
    if lanes == 2:
        n_fwd, n_back = (1, 1) if rng.random() < 0.75 else (2, 0)
    elif lanes == 3:
        n_fwd, n_back = (2, 1) if rng.random() < 0.6 else (3, 0)
    else:
        n_fwd, n_back = (2, 2) if rng.random() < 0.8 else (4, 0)
    lane_width = float(rng.uniform(3.0, 3.7))
    shoulder = float(rng.uniform(0.3, 0.9))
    radius = None
    if scenario in ("curve", "mixed"):
        # lane lines and curbs (up to 2 lanes + shoulder from the centre) stay within 40-400 m
        half = max(n_fwd, n_back, (n_fwd + n_back) / 2) * lane_width + shoulder + 0.5
        lo, hi = 40.0 + half, 400.0 - half
        radius = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    return WorldSpec(
        scenario=scenario,
        lane_width=lane_width,
        n_fwd=n_fwd,
        n_back=n_back,
        shoulder=shoulder,
        radius=radius,
        turn=1 if rng.random() < 0.5 else -1,
        heading0=float(rng.uniform(-np.pi, np.pi)),
    )


# ----------------------------------------------------------------------------- layout
def _approach(other_reach: float, own_reach: float, angle: float) -> float:
    """Distance along a road from a junction centre to the near edge of its crossing:
    clear of the other road's curbs (crossing at ``angle``), plus 1 m."""
    sa, ca = abs(np.sin(angle)), abs(np.cos(angle))
    return other_reach / sa + own_reach * ca / sa + 1.0


def _road_polygon(road: Road) -> Polygon:
    return band_polygon(road.path, road.s_min, road.s_max, (road.curb_left + road.curb_right) / 2.0, 2 * road.half_width)


def _cap_lines(road: Road) -> list[LineString]:
    out = []
    for s in (road.s_min, road.s_max):
        p = road.path.offset_points(np.array([s, s]), np.array([road.curb_right - 1.0, road.curb_left + 1.0]))
        out.append(LineString(p))
    return out


def _cross_params(rng: np.random.Generator) -> dict:
    """Lanes, lane width and shoulder of a crossing road (drawn before it is placed: its width
    decides where the junction sits)."""
    n = int(rng.choice([2, 4], p=[0.6, 0.4]))
    return dict(lane_width=float(rng.uniform(3.0, 3.6)), n_fwd=n // 2, n_back=n // 2, shoulder=float(rng.uniform(0.3, 0.8)))


def _first_junction(spec: WorldSpec, rng: np.random.Generator, S: float, s_stop_junction: float | None):
    """(spine arc length, crossing angle, cross-road parameters) of the junction of an
    intersection / mixed scenario: just ahead of where the ego stops, else near mid-drive."""
    n_lanes = spec.n_fwd + spec.n_back
    spine_reach = (max(spec.n_fwd, spec.n_back) if spec.n_back else n_lanes / 2.0) * spec.lane_width + spec.shoulder
    cp = _cross_params(rng)
    cross_reach = cp["n_fwd"] * cp["lane_width"] + cp["shoulder"]
    angle = float(np.radians(rng.uniform(75.0, 105.0))) if rng.random() < 0.5 else np.pi / 2
    if s_stop_junction is not None:
        # ego front bumper ~2 m ahead of the camera, then 1-3 m to the crossing
        c0 = _approach(cross_reach, spine_reach, angle)
        sj = s_stop_junction + 2.0 + float(rng.uniform(1.0, 3.0)) + c0 + CROSSING_DEPTH_M
    elif S > 80:
        sj = float(rng.uniform(0.3, 0.6)) * S
    else:
        sj = 0.5 * S + float(rng.uniform(20.0, 30.0))
    return sj, angle, cp


def _spine_segments(spec: WorldSpec, rng: np.random.Generator, S: float, s_junction: float | None):
    """The spine's straights and arcs for the scenario, and the second junction of a mixed
    scenario (after its curve) or None."""
    second = None
    if spec.scenario in ("straight", "intersection"):
        return [Segment(S + 600.0)], second
    R = spec.radius
    if spec.scenario == "curve":
        pre = float(np.clip(0.2 * S, 8.0, 80.0))
        arc = float(np.clip(0.6 * S, 50.0, R * np.radians(110.0)))
        segments = [Segment(pre), Segment(arc, spec.turn / R)]
        if S > pre + arc + 150 and rng.random() < 0.6:
            arc2 = float(np.clip(0.3 * S, 40.0, R * np.radians(80.0)))
            segments += [Segment(float(rng.uniform(30.0, 80.0))), Segment(arc2, -spec.turn / R)]
    else:  # mixed: the junction, then a curve, then maybe a second junction
        pre = s_junction + 45.0
        arc = float(np.clip(0.4 * S, 50.0, R * np.radians(100.0)))
        segments = [Segment(pre), Segment(arc, spec.turn / R)]
        s2 = pre + arc + 45.0 + float(rng.uniform(0.0, 40.0))
        if s2 < S + 100.0:
            second = (s2, np.pi / 2, _cross_params(rng))
    segments.append(Segment(S + 600.0))
    return segments, second


def _cross_roads(spine: Road, crossings: list, rng: np.random.Generator) -> tuple[list[Road], list[Junction]]:
    """The spine and a straight road through each of ``crossings`` (s, angle, parameters), with
    the junctions: where the markings are cut and how far from the centre the crossings start."""
    roads, junctions = [spine], []
    for n, (sj, angle, cp) in enumerate(crossings):
        x, y, th, _ = spine.path.eval(sj)
        L = float(rng.uniform(110.0, 160.0))
        cpath = Path(float(x[0]), float(y[0]), float(th[0] + angle), (Segment(2 * L),))
        cross = Road(f"cross{n}", cpath, -L, L, **cp)
        roads.append(cross)
        app_sp = _approach(cross.reach, spine.reach, angle)
        app_cr = _approach(spine.reach, cross.reach, angle)
        end_sp = app_sp + CROSSING_DEPTH_M + 0.6
        end_cr = app_cr + CROSSING_DEPTH_M + 0.6
        junctions.append(
            Junction(
                name=f"junction{n}",
                s_spine=sj,
                angle=angle,
                cross=cross,
                cut={"spine": (sj - end_sp, sj + end_sp), cross.name: (-end_cr, end_cr)},
                approach={"spine": app_sp, cross.name: app_cr},
            )
        )
    return roads, junctions


def _road_area(roads: list[Road], junctions: list[Junction], fillet: float) -> Polygon:
    """The road surface: the union of the roads, with curb returns of radius ``fillet`` at the junctions."""
    area = unary_union([_road_polygon(r) for r in roads])
    if junctions:
        area = area.buffer(fillet, quad_segs=8).buffer(-fillet, quad_segs=8)
    return max(polygons(area), key=lambda p: p.area)


def _curbs(area: Polygon, roads: list[Road]) -> list[tuple[str, object, dict]]:
    """The boundary elements: the road surface's outline, open where the roads end."""
    out = []
    caps = unary_union([c for r in roads for c in _cap_lines(r)]).buffer(0.05)
    for ring in [area.exterior] + list(area.interiors):
        lines = LineString(ring.coords).difference(caps)
        merged = linemerge(lines) if not isinstance(lines, LineString) else lines
        parts = [merged] if isinstance(merged, LineString) else list(getattr(merged, "geoms", []))
        for ln in parts:
            if isinstance(ln, LineString) and ln.length > 2.0:
                out.append(("boundary", ln.simplify(0.01), {"style": "curb"}))
    return out


def _shoulders(road: Road, junctions: list[Junction], area: Polygon, edge_w: float) -> list[Polygon]:
    """The paved shoulders of ``road``: from its edge lines' outer side to the curb, both sides,
    cut at the junctions and kept on the road surface."""
    pieces = _subtract_intervals(road.s_min, road.s_max, [j.cut[road.name] for j in junctions if road.name in j.cut])
    out = []
    for s0, s1 in pieces:
        for inner, curb in ((road.right_edge - edge_w / 2.0, road.curb_right), (road.left_edge + edge_w / 2.0, road.curb_left)):
            if abs(curb - inner) > 0.05:
                band = band_polygon(road.path, s0, s1, (inner + curb) / 2.0, abs(curb - inner))
                out += polygons(band.intersection(area))
    return out


def _draw_style(rng: np.random.Generator, paint: dict, curb_w: float, walk_w: float, fillet: float) -> dict:
    """Colours and texture parameters of the world (drawn last)."""
    g = float(rng.uniform(62.0, 105.0))
    return {
        "asphalt_gray": round(g, 3),
        "asphalt_tint": [round(float(v), 3) for v in rng.normal(0.0, 2.0, 3)],
        "paint_white": round(float(rng.uniform(205.0, 238.0)), 3),
        "paint_yellow_bgr": [round(float(rng.uniform(40, 80)), 3), round(float(rng.uniform(160, 190)), 3), round(float(rng.uniform(205, 230)), 3)],
        "paint_wear": round(float(rng.uniform(0.0, 0.35)), 4),  # 0 fresh .. 0.35 worn
        "sidewalk_gray": round(float(rng.uniform(125.0, 165.0)), 3),
        "curb_gray": round(float(rng.uniform(150.0, 185.0)), 3),
        "terrain": str(rng.choice(["grass", "dirt", "concrete"], p=[0.5, 0.25, 0.25])),
        "shadow_factor": round(float(rng.uniform(0.55, 0.75)), 4),
        "curb_width": round(curb_w, 4),
        "sidewalk_width": round(walk_w, 4),
        "fillet_radius": round(fillet, 4),
        "paint": {k: round(v, 4) for k, v in paint.items()},
    }


def build_world(
    spec: WorldSpec,
    rng: np.random.Generator,
    s_ego_min: float,
    s_ego_max: float,
    s_stop_junction: float | None = None,
    shadows: bool = True,
    edge_lines: bool = True,
    light_shoulder: tuple[float, float] | None = None,
    paint_wear: float | None = None,
) -> World:
    """Lay out the roads around the ego's drive from arc length ``s_ego_min`` to ``s_ego_max``.

    ``s_stop_junction``: where the ego stops for a junction (the junction is placed
    just ahead of it), or None.  The steps draw from ``rng`` in a fixed order (the
    world of a seed never changes).  ``light_shoulder``: (width m, grey factor) of the spine's
    shoulder, paved lighter than the lanes (drawn by the caller from a stream of its own);
    ``paint_wear``: the paint's wear instead of the one drawn.
    """
    S = max(s_ego_max, 1.0)
    painter = Painter(rng, shadows, edge_lines)
    crossings = []  # (spine arc length, angle, cross-road parameters) of each junction
    if spec.scenario in ("intersection", "mixed"):
        crossings.append(_first_junction(spec, rng, S, s_stop_junction))
    segments, second = _spine_segments(spec, rng, S, crossings[0][0] if crossings else None)
    if second is not None:
        crossings.append(second)
    spine_path = Path(0.0, 0.0, spec.heading0, tuple(segments))
    shoulder = light_shoulder[0] if light_shoulder is not None else spec.shoulder
    spine = Road("spine", spine_path, s_ego_min - 80.0, S + 260.0, spec.lane_width, spec.n_fwd, spec.n_back, shoulder)
    roads, junctions = _cross_roads(spine, crossings, rng)
    painter.paint_roads(roads, junctions)

    # road surface with rounded curb returns at the junctions, then the curbs (boundary)
    fillet = float(rng.uniform(3.5, 7.0))
    area = _road_area(roads, junctions, fillet)
    painter.elements += _curbs(area, roads)

    curb_w = float(rng.uniform(0.15, 0.25))
    walk_w = float(rng.uniform(2.0, 4.0))
    outer1 = area.buffer(curb_w, quad_segs=4)
    outer2 = area.buffer(curb_w + walk_w, quad_segs=4)
    painter.decorations(roads, area)
    layers = dict(painter.layers)
    layers["shoulder_light"] = [] if light_shoulder is None else _shoulders(spine, junctions, area, painter.paint["edge_width"])
    layers["road"] = [area]
    layers["curb"] = polygons(outer1.difference(area))
    layers["sidewalk"] = polygons(outer2.difference(outer1))
    style = _draw_style(rng, painter.paint, curb_w, walk_w, fillet)
    if light_shoulder is not None:
        style["shoulder_light"] = round(float(light_shoulder[1]), 4)
    if paint_wear is not None:
        style["paint_wear"] = round(float(paint_wear), 4)
    return World(roads=roads, junctions=junctions, elements=painter.elements, layers=layers, style=style, road_area=area)


def junction_zones(world: World, margin: float = 0.0) -> list[tuple[float, float]]:
    """Spine arc-length intervals (with ``margin``) where markings are cut by junctions."""
    return [(j.cut["spine"][0] - margin, j.cut["spine"][1] + margin) for j in world.junctions]


__all__ = ["Road", "Junction", "World", "WorldSpec", "draw_spec", "build_world", "junction_zones"]
