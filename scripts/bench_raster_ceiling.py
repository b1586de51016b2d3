#!/usr/bin/env python
"""The ground-truth raster's ceiling: perfect 0.15 m masks averaged to 0.3 m, scored against the 0.3 m truth.

A model that predicted the 0.15 m truth exactly, read out on the 0.3 m grid, should
score close to 100: whatever it loses is the rasterizer's, not the model's.  For
each rule of ``bddmap.core.rasterize`` (``subpixel=False``: vertices snapped to
whole cells, HDMapNet's ``np.int32`` cast; ``subpixel=True``: 1/16-cell vertices,
the default) this script rasterizes hand-made roads (a straight part, then a
curve of 40 m radius, at a random heading and sub-cell offset: two boundaries,
three dividers, two crossings) on a north-up 0.15 m grid with the benchmark's
style (``bddmap.nemo.data.raster_style``: thickness 5 cells), averages each 2 x 2
block of the one-hot masks (the four channels), takes the argmax (background
first on ties, ``bddmap.metrics.iou.labels_from_probs``, as the benchmark reads
probabilities), and scores IoU per class (intersection and union summed over
the roads) against the same rule's 0.3 m raster (thickness 2).  The same for the
ground truth of ``bddmap synth`` worlds (``--synth K``: seeds 0..K-1; dashed
dividers, junctions, crossings at any angle), each rasterized whole.

    .venv/bin/python scripts/bench_raster_ceiling.py [--roads 20] [--seed 0] [--synth 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from bddmap.core.annotation import CLASSES, Annotation, make_elements
from bddmap.core.geometry import GeoOrigin, PixelmapGrid
from bddmap.core.rasterize import scene_masks, to_index
from bddmap.metrics.iou import IoUAccumulator, confusion, counts_from_confusion, labels_from_probs
from bddmap.nemo.data import raster_style
from bddmap.synth import plan
from bddmap.synth.config import SynthConfig
from benchlib import print_load  # noqa: E402  (scripts/benchlib.py)

HALF_WIDTH = 5.25  # road half-width (m): three 3.5 m lanes
RADIUS = 40.0  # the curve's radius (m)


def centreline(rng: np.random.Generator) -> np.ndarray:
    """(K, 2) a 30 m straight then a 60 degree curve, turned to a random heading, offset by a random amount."""
    s = np.linspace(0.0, 30.0, 31)
    straight = np.stack([s, np.zeros_like(s)], 1)
    sign = rng.choice([-1.0, 1.0])
    a = np.linspace(0.0, np.pi / 3, 40)[1:]
    curve = np.stack([30.0 + RADIUS * np.sin(a), sign * RADIUS * (1 - np.cos(a))], 1)
    pts = np.concatenate([straight, curve])
    h = rng.uniform(0, 2 * np.pi)
    R = np.array([[np.cos(h), -np.sin(h)], [np.sin(h), np.cos(h)]])
    return pts @ R.T + rng.uniform(-10, 10, 2)


def crossing(c: LineString, at: float, depth: float = 3.0) -> Polygon:
    """A crossing ``depth`` m deep across the whole road at arc length ``at`` of the centreline."""
    p0, p1 = np.asarray(c.interpolate(at - depth / 2).coords[0]), np.asarray(c.interpolate(at + depth / 2).coords[0])
    t = (p1 - p0) / np.linalg.norm(p1 - p0)
    n = np.array([-t[1], t[0]]) * HALF_WIDTH
    return Polygon([p0 - n, p1 - n, p1 + n, p0 + n])


def road(rng: np.random.Generator) -> Annotation:
    c = LineString(centreline(rng))
    items = [("boundary", shapely.offset_curve(c, d), {}) for d in (-HALF_WIDTH, HALF_WIDTH)]
    items += [("divider", shapely.offset_curve(c, d) if d else c, {}) for d in (-1.75, 0.0, 1.75)]
    items += [("ped_crossing", crossing(c, at), {}) for at in (8.0, 0.8 * c.length)]
    return Annotation("ceiling", GeoOrigin(0.0, 0.0), make_elements(items))


def synth_truth(seed: int) -> Annotation:
    """The elements of ``bddmap synth --seed SEED``'s world (its generator frame; the frame does not matter here)."""
    return Annotation(f"synth{seed}", GeoOrigin(0.0, 0.0), make_elements(plan(SynthConfig(seed=seed)).world.elements))


def grids(ann: Annotation, coarse: float = 0.3) -> tuple[PixelmapGrid, PixelmapGrid]:
    """The 0.3 m grid around the road and the 0.15 m grid whose 2 x 2 blocks are its cells."""
    xmin, ymin, xmax, ymax = shapely.total_bounds([e.geometry for e in ann.elements])
    g = PixelmapGrid.covering(xmin - 3, ymin - 3, xmax + 3, ymax + 3, coarse)
    f = coarse / 2
    return g, PixelmapGrid(g.x0 - f / 2, g.y0 + f / 2, f, 2 * g.width, 2 * g.height)


def ceiling(roads: list[Annotation], subpixel: bool) -> dict:
    """IoU (%) per class and All of the pooled 0.15 m truth against the 0.3 m truth, one rasterizer rule."""
    acc = IoUAccumulator()
    for ann in roads:
        coarse, fine = grids(ann)
        truth = to_index(scene_masks(ann, coarse, dataclasses.replace(raster_style(0.3), subpixel=subpixel)))
        m = scene_masks(ann, fine, dataclasses.replace(raster_style(0.15), subpixel=subpixel)).astype(np.float32)
        pooled = m.reshape(m.shape[0], coarse.height, 2, coarse.width, 2).mean(axis=(2, 4))
        acc.add_counts(*counts_from_confusion(confusion(labels_from_probs(pooled), truth)))
    return acc.result()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--roads", type=int, default=20, help="random roads (default 20)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--synth", type=int, default=3, help="bddmap synth worlds (default 3; 0: none)")
    args = ap.parse_args()
    print_load("bench_raster_ceiling")
    rng = np.random.default_rng(args.seed)
    sets = [(f"{args.roads} hand-made roads", [road(rng) for _ in range(args.roads)])]
    if args.synth:
        sets.append((f"{args.synth} synth worlds", [synth_truth(k) for k in range(args.synth)]))
    print("pooled perfect 0.15 m truth vs the 0.3 m truth, IoU % (intersection and union summed)")
    print("| truth | rasterizer | " + " | ".join(CLASSES) + " | All |")
    print("|---|---|" + "---|" * (len(CLASSES) + 1))
    for what, anns in sets:
        for name, sub in (("vertices snapped to cells (before)", False), ("1/16-cell vertices (now)", True)):
            t = ceiling(anns, sub)
            cells = " | ".join(f"{t['classes'][c]['iou']:.1f}" for c in CLASSES)
            print(f"| {what} | {name} | {cells} | {t['all']:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
