"""The reviewer's ruler: how much of a pre-annotation a reviewer keeps, measured on the map they edit.

A reviewer draws on the clip's own pixel map, which is built with the *estimated* poses; the
truth they would draw is therefore the true map moved as those poses move it
(:func:`bddmap.elements.evaluate.truth_as_drawn`), not the true map in the world frame (where
the GPS offset of the whole map would dominate every score).  Against that truth, per class
(divider, ped_crossing, boundary; a crossing counts by its outline):

* ``ap``: Chamfer AP at 0.5 / 1.0 / 1.5 m (MapTR's protocol, :mod:`bddmap.metrics.vector`),
  the mean over the thresholds;
* ``recall_0.3m``: the share of the truth's length within 0.3 m of a pre-annotation of its class;
* ``false_per_100m``: pre-annotation length farther than 0.3 m from every truth of its class,
  per 100 m of truth;
* ``edit_ratio``: the vertices a reviewer must move, add or delete to turn the pre-annotation
  into the truth within 0.2 m (``edit_cost``), over the vertices of drawing the truth from
  scratch (its Douglas-Peucker simplification at 0.1 m).  0: nothing to edit; 1: as much work as
  drawing it all; above 1: deleting and redrawing would be less work.

``edit_cost`` per class: each pre-annotation belongs to the truth element it lies along -- the
one of the smallest mean distance from the pre-annotation's points (sampled every 0.5 m) to the
truth, at most ``pair_distance`` -- so a pre-annotation covering part of a truth line is edited
(extended), not redrawn.  Of the pre-annotations of one truth the longest is kept and edited and
the others (pieces of the same line) are deleted; in the kept one, a vertex farther than ``tol``
from the truth must be moved (1 each), and a vertex of the simplified truth farther than ``tol``
from it once moved must be added (1 each); a pre-annotation along no truth is deleted (1: one
action removes a shape); a truth with no pre-annotation is drawn (its simplified vertices).  Where
editing the kept one would take more than deleting it and drawing the truth, the reviewer does
the latter, and so does the ruler.

Convention: world metres of the clip's frame (``data_spec/frames.md``); annotations are
``bddmap.core.annotation.Annotation``.
"""

from __future__ import annotations

import numpy as np
import shapely
from shapely.geometry import LineString, MultiLineString, Polygon

from dataclasses import replace

from ..core.annotation import CLASSES, Annotation, Element
from ..core.clipdir import ClipDir
from ..core.errors import InputError
from ..metrics.vector import chamfer_ap
from .evaluate import seen_area, truth_as_drawn, truth_in_area

#: MapTR's Chamfer thresholds (m)
THRESHOLDS = (0.5, 1.0, 1.5)
#: a truth length within this of a pre-annotation counts as found; farther pre-annotation is false
NEAR_M = 0.3
#: a vertex within this of its target needs no edit
EDIT_TOL_M = 0.2
#: drawing the truth from scratch: its vertices after Douglas-Peucker at this tolerance
SCRATCH_SIMPLIFY_M = 0.1
#: a pre-annotation farther than this (mean distance of its points) from every truth of its class is deleted
PAIR_DISTANCE_M = 1.5


def _line(g) -> LineString:
    """A line of an element's geometry (a crossing: its outline)."""
    return g.exterior if isinstance(g, Polygon) else g


def _vertices(g) -> np.ndarray:
    """(N, 2) vertices of an element as a reviewer drags them (a polygon's closing vertex once)."""
    xy = np.asarray(_line(g).coords, float)[:, :2]
    return xy[:-1] if isinstance(g, Polygon) and len(xy) > 1 else xy


def scratch_vertices(g) -> int:
    """How many vertices drawing ``g`` from scratch takes (simplified at ``SCRATCH_SIMPLIFY_M``)."""
    return len(_vertices(g.simplify(SCRATCH_SIMPLIFY_M, preserve_topology=True)))


def _far(points: np.ndarray, geom, tol: float) -> int:
    """How many ``points`` lie farther than ``tol`` from ``geom``."""
    if len(points) == 0:
        return 0
    d = shapely.distance(shapely.points(points), geom)
    return int(np.count_nonzero(d > tol))


def _moved(g, target: LineString, tol: float):
    """(how many vertices of ``g`` lie farther than ``tol`` from ``target``, ``g``'s line once those
    are dragged onto their nearest points of ``target``): the moves of a paired pre-annotation."""
    xy = _vertices(g)
    d = shapely.distance(shapely.points(xy), target)
    far = d > tol
    if far.any():
        xy = xy.copy()
        xy[far] = [(p.x, p.y) for p in shapely.line_interpolate_point(target, shapely.line_locate_point(
            target, shapely.points(xy[far])))]
    if isinstance(g, Polygon):
        xy = np.vstack([xy, xy[:1]])
    edited = LineString(xy) if len(xy) >= 2 else shapely.points(xy[0])
    return int(np.count_nonzero(far)), edited


def _pairs(pred: list, truth: list, max_distance: float) -> list[tuple[int, int]]:
    """(pred index, truth index) pairs: each truth with the longest of the pre-annotations that lie
    along it (mean distance from the pre-annotation's points to it at most ``max_distance``, each
    pre-annotation along its nearest truth); the other pre-annotations stay unpaired."""
    if not pred or not truth:
        return []
    lines = [_line(g) for g in truth]
    tree = shapely.STRtree(lines)
    along: dict[int, list[int]] = {}
    for i, g in enumerate(pred):
        ln = _line(g)
        near = tree.query(ln, predicate="dwithin", distance=float(max_distance))
        if len(near) == 0:
            continue
        pts = shapely.line_interpolate_point(ln, np.linspace(0.0, ln.length, max(2, int(np.ceil(ln.length / 0.5)) + 1)))
        d = [float(shapely.distance(pts, lines[j]).mean()) for j in near]
        k = int(np.argmin(d))
        if d[k] <= max_distance:
            along.setdefault(int(near[k]), []).append(i)
    return [(max(ps, key=lambda i: _line(pred[i]).length), j) for j, ps in sorted(along.items())]


def edit_cost(pred: list, truth: list, tol: float = EDIT_TOL_M, pair_distance: float = PAIR_DISTANCE_M) -> dict:
    """The edits that turn the geometries ``pred`` into ``truth`` within ``tol`` (module docstring):
    ``{"moved", "added", "deleted", "drawn", "cost", "scratch"}`` (vertex counts; ``deleted`` shapes)."""
    pairs = []
    moved = added = 0
    for i, j in _pairs(pred, truth, pair_distance):
        m, edited = _moved(pred[i], _line(truth[j]), tol)
        a = _far(_vertices(truth[j].simplify(SCRATCH_SIMPLIFY_M, preserve_topology=True)), edited, tol)
        if m + a > 1 + scratch_vertices(truth[j]):
            continue  # deleting it and drawing the truth is less work: counted so below (only the
            # longest piece is tried: a shorter one along the same truth is deleted either way)
        moved, added = moved + m, added + a
        pairs.append((i, j))
    paired_p, paired_t = {i for i, _ in pairs}, {j for _, j in pairs}
    deleted = len(pred) - len(paired_p)
    drawn = sum(scratch_vertices(truth[j]) for j in range(len(truth)) if j not in paired_t)
    scratch = sum(scratch_vertices(g) for g in truth)
    return {"moved": moved, "added": added, "deleted": deleted, "drawn": drawn,
            "cost": moved + added + deleted + drawn, "scratch": scratch}


def _length_near(lines: list, others, tol: float, step: float = 0.1) -> tuple[float, float]:
    """(total length of ``lines``, the part of it within ``tol`` of ``others``), sampled every ``step`` m."""
    total = near = 0.0
    for g in lines:
        ln = _line(g)
        n = max(2, int(np.ceil(ln.length / step)) + 1)
        pts = shapely.line_interpolate_point(ln, np.linspace(0.0, ln.length, n))
        total += ln.length
        if others is not None and not others.is_empty:
            near += ln.length * np.count_nonzero(shapely.distance(pts, others) <= tol) / n
    return total, near


def _union(geoms: list):
    lines = [_line(g) for g in geoms]
    return MultiLineString(lines) if lines else None


def class_scores(pred: list, truth: list, scores: list | None = None) -> dict:
    """The ruler of one class: geometries ``pred`` (pre-annotation, AP-ranked by ``scores``, their
    confidences; default all 1) against ``truth``."""
    ap, by_t = None, {}
    if truth:
        conf = scores if scores is not None else [1.0] * len(pred)
        res = chamfer_ap([("c", g, s) for g, s in zip(pred, conf)], [("c", g) for g in truth], THRESHOLDS, classes=("c",))
        ap, by_t = res["map"]["c"], res["ap"]["c"]
    t_len, t_found = _length_near(truth, _union(pred), NEAR_M)
    p_len, p_near = _length_near(pred, _union(truth), NEAR_M)
    cost = edit_cost(pred, truth)
    return {
        "ap": ap,
        "ap_by_threshold": by_t,
        "recall_0.3m": t_found / t_len if t_len else None,
        "false_per_100m": 100.0 * (p_len - p_near) / t_len if t_len else None,
        "edit_ratio": cost["cost"] / cost["scratch"] if cost["scratch"] else None,
        "edit": cost,
        "truth_m": round(t_len, 3),
        "pred_m": round(p_len, 3),
        "n_truth": len(truth),
        "n_pred": len(pred),
    }


def measure(pred: Annotation, truth: Annotation, classes=CLASSES, what: str = "the annotation") -> dict:
    """The ruler, per class, of the pre-annotation ``pred`` against ``truth`` (both on the same map).

    ``InputError`` when the two are of different clips, or the truth is empty (nothing to measure)."""
    if pred.clip_id != truth.clip_id:
        raise InputError(f"pre-annotation of clip {pred.clip_id!r} measured against the truth of {truth.clip_id!r}",
                         what)
    if not truth.elements:
        raise InputError("the truth has no elements: nothing to measure against", what)
    out = {}
    for c in classes:
        p = pred.of_class(c)
        out[c] = class_scores([e.geometry for e in p], [e.geometry for e in truth.of_class(c)],
                              [float(e.confidence) for e in p])
    return out


def measure_clip(clip: ClipDir, truth_dir, classes=CLASSES) -> dict:
    """The ruler of a clip folder's ``elements.json`` against a synthetic clip's truth as drawn on
    its own pixel map (clipped to what the map shows).  A clip without a pixel map or without
    pre-annotations is one ``InputError``."""
    if not clip.exists("pixelmap_meta"):
        raise InputError("no pixelmap.json: the ruler measures on the pixel map (run bddmap build-pixelmap first)",
                         clip.root)
    if not clip.exists("elements"):
        raise InputError("no elements.json: nothing to measure (run bddmap build-pixelmap first)", clip.root)
    pred = clip.load_elements()
    truth = truth_in_area(truth_as_drawn(truth_dir, clip), seen_area(clip))
    return measure(pred, replace(truth, clip_id=pred.clip_id), classes, what=clip.path("elements"))


def pool(per_clip: list[dict], classes=CLASSES) -> dict:
    """Scores of several clips pooled per class: lengths and edits summed, AP averaged over the
    clips that have truth of the class (a clip-level mean)."""
    out = {}
    for c in classes:
        rows = [r[c] for r in per_clip if c in r and r[c]["n_truth"]]
        if not rows:
            out[c] = {"ap": None, "recall_0.3m": None, "false_per_100m": None, "edit_ratio": None, "clips": 0}
            continue
        t_len = sum(r["truth_m"] for r in rows)
        found = sum(r["recall_0.3m"] * r["truth_m"] for r in rows)
        false = sum(r["false_per_100m"] * r["truth_m"] / 100.0 for r in rows)
        cost, scratch = sum(r["edit"]["cost"] for r in rows), sum(r["edit"]["scratch"] for r in rows)
        aps = [r["ap"] for r in rows if r["ap"] is not None]
        out[c] = {"ap": float(np.mean(aps)) if aps else None, "recall_0.3m": found / t_len,
                  "false_per_100m": 100.0 * false / t_len, "edit_ratio": cost / scratch if scratch else None,
                  "clips": len(rows)}
    return out


def vertices_per_100m(elements: list[Element]) -> float | None:
    """How many vertices a reviewer sees per 100 m of line (lighter is easier to edit)."""
    length = sum(_line(e.geometry).length for e in elements)
    return 100.0 * sum(len(_vertices(e.geometry)) for e in elements) / length if length else None


__all__ = ["EDIT_TOL_M", "NEAR_M", "THRESHOLDS", "class_scores", "edit_cost", "measure", "measure_clip", "pool",
           "scratch_vertices", "vertices_per_100m"]
