"""The synthetic road world: roads, lane markings, crossings and curbs as vector geometry.

Convention:
    Internal world frame: ENU metres about the clip's *true* origin (the road centre
    where the ego starts).  The files in ``truth/`` are re-expressed in the frame of
    the first GPS fix (``truth.py``); nothing here knows about GPS.
    Traffic drives on the right.  The first road (the *spine*) is the one the ego
    follows, in the direction of increasing arc length ``s``.

Everything painted is in ``World.layers`` (shapely polygons, drawn by
``texture.py``); everything a map annotator would label is in ``World.elements``
(divider / ped_crossing / boundary, the project's three classes).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon
from shapely.ops import linemerge, unary_union

from .path import Path, Segment

DASH_M = 3.0  # dash length of broken lane lines (m)
GAP_M = 9.0  # gap between dashes (m)
CROSSING_DEPTH_M = 3.0  # zebra crossing size along the road (m)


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


# ----------------------------------------------------------------------------- geometry helpers
def band_polygon(path: Path, s0: float, s1: float, d: float, width: float) -> Polygon:
    """Polygon of a band of ``width`` centred at offset ``d`` between arc lengths s0 and s1."""
    s = path.sample_s(s0, s1)
    left = path.offset_points(s, d + width / 2.0)
    right = path.offset_points(s, d - width / 2.0)
    return Polygon(np.vstack([left, right[::-1]]))


def offset_line(path: Path, s0: float, s1: float, d: float) -> LineString:
    return LineString(path.offset_points(path.sample_s(s0, s1), d))


def _subtract_intervals(lo: float, hi: float, cuts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    out = [(lo, hi)]
    for a, b in sorted(cuts):
        nxt = []
        for x, y in out:
            if b <= x or a >= y:
                nxt.append((x, y))
            else:
                if a > x:
                    nxt.append((x, a))
                if b < y:
                    nxt.append((b, y))
        out = nxt
    return [(x, y) for x, y in out if y - x > 2.0]


def _arc_length_map(path: Path, s0: float, s1: float, d: float):
    """(s samples, arc length along the offset line at those samples)."""
    n = max(2, int(np.ceil((s1 - s0) / 0.25)) + 1)
    s = np.linspace(s0, s1, n)
    p = path.offset_points(s, d)
    sig = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(p, axis=0).T))])
    return s, sig


# ----------------------------------------------------------------------------- builder
class _Builder:
    def __init__(self, rng: np.random.Generator, shadows: bool):
        self.rng = rng
        self.shadows = shadows
        self.elements: list[tuple[str, object, dict]] = []
        self.layers: dict[str, list] = {k: [] for k in ("paint_white", "paint_yellow", "patch_dark", "patch_light", "shadow")}
        self.paint = {"dash_width": float(rng.uniform(0.10, 0.15)), "edge_width": float(rng.uniform(0.12, 0.20))}

    # markings of one road
    def markings(self, road: Road, cuts: list[tuple[float, float]]):
        rng, P = self.rng, road.path
        pieces = _subtract_intervals(road.s_min, road.s_max, cuts)
        dw, ew = self.paint["dash_width"], self.paint["edge_width"]
        lines = []  # (offset, kind, colour)
        if road.two_way:
            lines.append((0.0, "double", "yellow"))
            lines += [(road.right_edge + k * road.lane_width, "dashed", "white") for k in range(1, road.n_fwd)]
            lines += [(k * road.lane_width, "dashed", "white") for k in range(1, road.n_back)]
            lines += [(road.right_edge, "solid", "white"), (road.left_edge, "solid", "white")]
        else:
            lines += [(road.right_edge + k * road.lane_width, "dashed", "white") for k in range(1, road.n_fwd)]
            lines += [(road.right_edge, "solid", "white"), (road.left_edge, "solid", "yellow")]
        for d, kind, colour in lines:
            layer = self.layers["paint_yellow" if colour == "yellow" else "paint_white"]
            for s0, s1 in pieces:
                geom = offset_line(P, s0, s1, d)
                attrs = {"style": kind, "color": colour, "road": road.name, "offset": round(d, 4)}
                if kind == "solid":
                    layer.append(band_polygon(P, s0, s1, d, ew))
                    attrs["width"] = round(ew, 4)
                elif kind == "double":
                    sep = float(rng.uniform(0.10, 0.20))
                    off = (sep + dw) / 2.0
                    layer.append(band_polygon(P, s0, s1, d - off, dw))
                    layer.append(band_polygon(P, s0, s1, d + off, dw))
                    attrs.update(width=round(dw, 4), separation=round(sep, 4))
                else:
                    s_arr, sig = _arc_length_map(P, s0, s1, d)
                    period = DASH_M + GAP_M
                    phase = float(rng.uniform(0.0, period))
                    if sig[-1] < phase + DASH_M:
                        phase = 0.0
                    starts = np.arange(phase, sig[-1] - DASH_M + 1e-9, period)
                    for a in starts:
                        sa, sb = np.interp([a, a + DASH_M], sig, s_arr)
                        layer.append(band_polygon(P, float(sa), float(sb), d, dw))
                    attrs.update(width=round(dw, 4), dash_m=DASH_M, gap_m=GAP_M, phase_m=round(phase, 4))
                self.elements.append(("divider", geom, attrs))

    def crossing(self, road: Road, s_near: float, s_far: float, name: str):
        """Zebra (continental) stripes across ``road`` between arc lengths s_near..s_far."""
        P = road.path
        bw = float(self.rng.uniform(0.4, 0.6))
        gap = float(self.rng.uniform(0.5, 0.7))
        centre = (road.curb_left + road.curb_right) / 2.0
        kmax = int(np.floor((road.half_width - 0.35 - bw / 2.0) / (bw + gap)))
        offs = [centre + k * (bw + gap) for k in range(-kmax, kmax + 1)]
        s0, s1 = sorted((s_near, s_far))
        for o in offs:
            self.layers["paint_white"].append(band_polygon(P, s0, s1, o, bw))
        extent = 2 * kmax * (bw + gap) + bw
        poly = band_polygon(P, s0, s1, centre, extent)
        attrs = {
            "style": "zebra",
            "road": road.name,
            "junction": name,
            "stripe_width": round(bw, 4),
            "stripe_gap": round(gap, 4),
            "n_stripes": len(offs),
            "centre_on_stripe": True,
        }
        self.elements.append(("ped_crossing", poly, attrs))

    def decorations(self, roads: list[Road], area: Polygon):
        """Asphalt repair patches and (optionally) shadows of trees and buildings."""
        rng = self.rng
        for road in roads:
            length = road.s_max - road.s_min
            for _ in range(int(rng.poisson(length / 60.0))):
                s = float(rng.uniform(road.s_min, road.s_max))
                d = float(rng.uniform(road.curb_right + 1.0, road.curb_left - 1.0))
                L, W = float(rng.uniform(1.0, 6.0)), float(rng.uniform(0.6, 3.0))
                poly = band_polygon(road.path, s, min(s + L, road.s_max), d, W).intersection(area)
                layer = "patch_dark" if rng.random() < 0.6 else "patch_light"
                self.layers[layer] += _polygons(poly)
            if not self.shadows:
                continue
            # trees along both sidewalks
            for side in (-1, 1):
                s = road.s_min + float(rng.uniform(0, 15))
                while s < road.s_max:
                    base = road.curb_left if side > 0 else road.curb_right
                    d = base + side * float(rng.uniform(0.5, 3.5))
                    c = road.path.offset_points(s, d)[0]
                    blobs = [
                        shapely.Point(c + rng.normal(0, 1.0, 2)).buffer(float(rng.uniform(1.0, 2.5)), quad_segs=6)
                        for _ in range(int(rng.integers(2, 5)))
                    ]
                    self.layers["shadow"] += _polygons(unary_union(blobs))
                    s += float(rng.uniform(8.0, 30.0))
            # building shadows: long bands from one side reaching into the road
            for _ in range(int(rng.poisson(length / 250.0))):
                s = float(rng.uniform(road.s_min, road.s_max))
                L = float(rng.uniform(10.0, 40.0))
                side = 1 if rng.random() < 0.5 else -1
                reach = float(rng.uniform(1.0, road.half_width))
                edge = road.curb_left if side > 0 else road.curb_right
                d0, d1 = sorted((edge + side * 6.0, edge - side * reach))
                self.layers["shadow"].append(band_polygon(road.path, s, min(s + L, road.s_max), (d0 + d1) / 2, d1 - d0))


def _polygons(g) -> list[Polygon]:
    if g.is_empty:
        return []
    if isinstance(g, Polygon):
        return [g]
    return [p for p in getattr(g, "geoms", []) if isinstance(p, Polygon) and not p.is_empty]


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


def build_world(
    spec: WorldSpec,
    rng: np.random.Generator,
    s_ego_min: float,
    s_ego_max: float,
    s_stop_junction: float | None = None,
    shadows: bool = True,
) -> World:
    """Lay out the roads around the ego's drive from arc length ``s_ego_min`` to ``s_ego_max``.

    ``s_stop_junction``: where the ego stops for a junction (the junction is placed
    just ahead of it), or None.
    """
    S = max(s_ego_max, 1.0)
    sc = spec.scenario
    b = _Builder(rng, shadows)
    junction_s: list[float] = []
    segments: list[Segment] = []

    def junction_near(s_first: float | None):
        if s_first is not None:
            return s_first
        if S > 80:
            return float(rng.uniform(0.3, 0.6)) * S
        return 0.5 * S + float(rng.uniform(20.0, 30.0))

    # cross-road parameters drawn up front (their widths decide where the junction sits)
    def cross_params():
        n = int(rng.choice([2, 4], p=[0.6, 0.4]))
        return dict(lane_width=float(rng.uniform(3.0, 3.6)), n_fwd=n // 2, n_back=n // 2, shoulder=float(rng.uniform(0.3, 0.8)))

    n_lanes = spec.n_fwd + spec.n_back
    spine_reach = (max(spec.n_fwd, spec.n_back) if spec.n_back else n_lanes / 2.0) * spec.lane_width + spec.shoulder
    cross_list = []
    if sc in ("intersection", "mixed"):
        cp = cross_params()
        cross_reach = cp["n_fwd"] * cp["lane_width"] + cp["shoulder"]
        angle = float(np.radians(rng.uniform(75.0, 105.0))) if rng.random() < 0.5 else np.pi / 2
        if s_stop_junction is not None:
            # ego front bumper ~2 m ahead of the camera, then 1-3 m to the crossing
            c0 = _approach(cross_reach, spine_reach, angle)
            sj = s_stop_junction + 2.0 + float(rng.uniform(1.0, 3.0)) + c0 + CROSSING_DEPTH_M
        else:
            sj = junction_near(None)
        cross_list.append((sj, angle, cp))
        junction_s.append(sj)

    if sc == "straight" or sc == "intersection":
        segments = [Segment(S + 600.0)]
    elif sc == "curve":
        R = spec.radius
        pre = float(np.clip(0.2 * S, 8.0, 80.0))
        arc = float(np.clip(0.6 * S, 50.0, R * np.radians(110.0)))
        segments = [Segment(pre), Segment(arc, spec.turn / R)]
        if S > pre + arc + 150 and rng.random() < 0.6:
            arc2 = float(np.clip(0.3 * S, 40.0, R * np.radians(80.0)))
            segments += [Segment(float(rng.uniform(30.0, 80.0))), Segment(arc2, -spec.turn / R)]
        segments.append(Segment(S + 600.0))
    elif sc == "mixed":
        R = spec.radius
        sj = junction_s[0]
        pre = sj + 45.0
        arc = float(np.clip(0.4 * S, 50.0, R * np.radians(100.0)))
        segments = [Segment(pre), Segment(arc, spec.turn / R)]
        s2 = pre + arc + 45.0 + float(rng.uniform(0.0, 40.0))
        if s2 < S + 100.0:
            cp = cross_params()
            angle = np.pi / 2
            cross_list.append((s2, angle, cp))
            junction_s.append(s2)
        segments.append(Segment(S + 600.0))

    spine_path = Path(0.0, 0.0, spec.heading0, tuple(segments))
    spine = Road("spine", spine_path, s_ego_min - 80.0, S + 260.0, spec.lane_width, spec.n_fwd, spec.n_back, spec.shoulder)
    roads = [spine]
    junctions: list[Junction] = []
    for n, (sj, angle, cp) in enumerate(cross_list):
        x, y, th, _ = spine_path.eval(sj)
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

    # markings and crossings
    for road in roads:
        cuts = [j.cut[road.name] for j in junctions if road.name in j.cut]
        b.markings(road, cuts)
    for j in junctions:
        for road, s_c in ((spine, j.s_spine), (j.cross, 0.0)):
            a = j.approach[road.name]
            for side in (-1, 1):
                b.crossing(road, s_c + side * a, s_c + side * (a + CROSSING_DEPTH_M), j.name)

    # road surface with rounded curb returns at the junctions, then the curbs (boundary)
    fillet = float(rng.uniform(3.5, 7.0))
    area = unary_union([_road_polygon(r) for r in roads])
    if junctions:
        area = area.buffer(fillet, quad_segs=8).buffer(-fillet, quad_segs=8)
    area = max(_polygons(area), key=lambda p: p.area)
    caps = unary_union([c for r in roads for c in _cap_lines(r)]).buffer(0.05)
    rings = [area.exterior] + list(area.interiors)
    for ring in rings:
        lines = LineString(ring.coords).difference(caps)
        merged = linemerge(lines) if not isinstance(lines, LineString) else lines
        parts = [merged] if isinstance(merged, LineString) else list(getattr(merged, "geoms", []))
        for ln in parts:
            if isinstance(ln, LineString) and ln.length > 2.0:
                ln = ln.simplify(0.01)
                b.elements.append(("boundary", ln, {"style": "curb"}))

    curb_w = float(rng.uniform(0.15, 0.25))
    walk_w = float(rng.uniform(2.0, 4.0))
    outer1 = area.buffer(curb_w, quad_segs=4)
    outer2 = area.buffer(curb_w + walk_w, quad_segs=4)
    b.decorations(roads, area)
    layers = dict(b.layers)
    layers["road"] = [area]
    layers["curb"] = _polygons(outer1.difference(area))
    layers["sidewalk"] = _polygons(outer2.difference(outer1))

    g = float(rng.uniform(62.0, 105.0))
    style = {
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
        "paint": {k: round(v, 4) for k, v in b.paint.items()},
    }
    return World(roads=roads, junctions=junctions, elements=b.elements, layers=layers, style=style, road_area=area)


def junction_zones(world: World, margin: float = 0.0) -> list[tuple[float, float]]:
    """Spine arc-length intervals (with ``margin``) where markings are cut by junctions."""
    return [(j.cut["spine"][0] - margin, j.cut["spine"][1] + margin) for j in world.junctions]


__all__ = ["Road", "Junction", "World", "WorldSpec", "draw_spec", "build_world", "band_polygon", "junction_zones"]
