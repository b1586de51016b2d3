#!/usr/bin/env python
"""The ground-truth raster's ceiling: perfect 0.15 m masks averaged to 0.3 m, scored against the 0.3 m truth.

A model that predicted the 0.15 m truth exactly, read out on the 0.3 m grid, should
score close to 100: whatever it loses is the rasterizer's, not the model's.  For
each rule of ``bddmap.core.rasterize`` (``subpixel=False``: HDMapNet's drawing,
vertices snapped to whole cells by their ``np.int32`` cast and ``cv2.polylines``;
``subpixel=True``, the default: each line the band of the same width at its exact
place, every angle alike) this script rasterizes hand-made roads (a straight part, then a
curve of 40 m radius, at a random heading and sub-cell offset: two boundaries,
three dividers, two crossings) on a north-up 0.15 m grid with the benchmark's
style (``bddmap.nemo.data.raster_style``: thickness 5 cells), averages each 2 x 2
block of the one-hot masks (the four channels), takes the argmax (background
first on ties, ``bddmap.metrics.iou.labels_from_probs``, as the benchmark reads
probabilities), and scores IoU per class (intersection and union summed over
the roads) against the same rule's 0.3 m raster (thickness 2).  The same for the
ground truth of ``bddmap synth`` worlds (``--synth K``: seeds 0..K-1; dashed
dividers, junctions, crossings at any angle), each rasterized whole.  Then the mean
band width of one line by its angle to the grid, and the benchmark's own ceiling:
Overwrite and Maxpool fed the one-hot truth of every frame of hand-made roads
(``--fusion-roads``), scored by ``bddmap.benchmark.scoring.score_scene``.

    .venv/bin/python scripts/bench_raster_ceiling.py [--roads 20] [--seed 0] [--synth 3] [--fusion-roads 6]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

import numpy as np
import shapely
from shapely.geometry import LineString, Polygon

from bddmap.core.annotation import CLASSES, Annotation, Element, make_elements
from bddmap.core.geometry import GeoOrigin, PixelmapGrid
from bddmap.benchmark.config import level_key
from bddmap.benchmark.scoring import score_scene
from bddmap.core.rasterize import RasterStyle, bev_masks_batch, painted_width, rasterize, scene_masks, to_index
from bddmap.metrics.iou import IoUAccumulator, confusion, counts_from_confusion, labels_from_probs
from bddmap.nemo.baselines import Maxpool, Overwrite
from bddmap.nemo.data import GRIDS, raster_style
from bddmap.nemo.predictions import BevPredictions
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
    return road_and_centreline(rng)[0]


def road_and_centreline(rng: np.random.Generator) -> tuple[Annotation, LineString]:
    c = LineString(centreline(rng))
    items = [("boundary", shapely.offset_curve(c, d), {}) for d in (-HALF_WIDTH, HALF_WIDTH)]
    items += [("divider", shapely.offset_curve(c, d) if d else c, {}) for d in (-1.75, 0.0, 1.75)]
    items += [("ped_crossing", crossing(c, at), {}) for at in (8.0, 0.8 * c.length)]
    return Annotation("ceiling", GeoOrigin(0.0, 0.0), make_elements(items)), c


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


def drive(c: LineString, step: float = 1.0) -> np.ndarray:
    """(N, 3) poses every ``step`` m along the lane right of the centreline (0.875 m off it), heading along it."""
    lane = shapely.offset_curve(c, -0.875)
    s = np.arange(0.0, lane.length - 1.0, step)
    xy = shapely.get_coordinates(shapely.line_interpolate_point(lane, s))
    ahead = shapely.get_coordinates(shapely.line_interpolate_point(lane, s + 0.5))
    yaw = np.arctan2(ahead[:, 1] - xy[:, 1], ahead[:, 0] - xy[:, 0])
    return np.column_stack([xy, yaw])


def fused_ceiling(roads: list[tuple[Annotation, LineString]], subpixel: bool) -> dict:
    """Scene- and ego-level All (%) of Overwrite and Maxpool fed the one-hot truth of every frame
    (``bddmap.benchmark.scoring.score_scene`` on the benchmark's ``cpu`` bev grid, a camera cone as
    each frame's mask): what the benchmark's own resampling and rasterizing leave of a perfect frontend."""
    grid = GRIDS["cpu"]
    style = dataclasses.replace(raster_style(grid.resolution), subpixel=subpixel)
    ego = grid.cell_centres_ego()
    cone = np.abs(ego[..., 1]) <= 0.8 * ego[..., 0] + 1.0
    accs = {(t, m): IoUAccumulator() for t in ("scene", "ego") for m in ("overwrite", "maxpool")}
    for k, (ann, c) in enumerate(roads):
        poses = drive(c)
        probs = bev_masks_batch(ann, poses, grid, style).astype(np.float16)
        preds = BevPredictions(f"road{k}", probs, np.broadcast_to(cone, probs[:, 0].shape).copy(), poses,
                               np.arange(len(poses), dtype=np.int64), grid)
        sc = score_scene(preds, ann, {"overwrite": Overwrite(), "maxpool": Maxpool()}, [0.0], 0, style=style)
        for (t, m), acc in accs.items():
            acc.add_counts(*sc.counts[(t, level_key(0.0), m)])
    return {key: acc.result()["all"] for key, acc in accs.items()}


def band_width(thickness: int, angle_deg: float, subpixel: bool, rng: np.random.Generator, n: int = 40) -> float:
    """Painted cells per cell of length of 60-cell lines at ``angle_deg`` and random sub-cell offsets
    (the two round caps' area taken off): the band's mean width."""
    style = RasterStyle(thickness=thickness, subpixel=subpixel, labels="multilabel")
    d = np.array([np.cos(np.deg2rad(angle_deg)), np.sin(np.deg2rad(angle_deg))])
    cap = np.pi * (painted_width(thickness) / 2) ** 2
    out = []
    for _ in range(n):
        c = np.array([50.0, 50.0]) + rng.uniform(-1, 1, 2)
        m = rasterize([Element("e", "divider", LineString([c - 30 * d, c + 30 * d]))], np.eye(3), (100, 100), style)[1]
        out.append((m.sum() - cap) / 60.0)
    return float(np.mean(out))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--roads", type=int, default=20, help="random roads (default 20)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--synth", type=int, default=3, help="bddmap synth worlds (default 3; 0: none)")
    ap.add_argument("--fusion-roads", type=int, default=6,
                    help="hand-made roads driven by Overwrite and Maxpool with perfect inputs (default 6; 0: none)")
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
        for name, sub in (("HDMapNet's snapped cv2.polylines (subpixel=False)", False),
                          ("exact isotropic bands (subpixel=True, the default)", True)):
            t = ceiling(anns, sub)
            cells = " | ".join(f"{t['classes'][c]['iou']:.1f}" for c in CLASSES)
            print(f"| {what} | {name} | {cells} | {t['all']:.1f} |")
    angles = (0.0, 7.0, 22.5, 45.0)
    print("\nmean band width (cells) of one line at random sub-cell offsets, by angle to the grid")
    print("| thickness | rasterizer | OpenCV's width | " + " | ".join(f"{a:g} deg" for a in angles) + " |")
    print("|---|---|---|" + "---|" * len(angles))
    for t in (2, 5):
        for name, sub in (("snapped", False), ("exact bands", True)):
            w = " | ".join(f"{band_width(t, a, sub, rng):.2f}" for a in angles)
            print(f"| {t} | {name} | {painted_width(t)} | {w} |")
    if args.fusion_roads:
        roads = [road_and_centreline(rng) for _ in range(args.fusion_roads)]
        print(f"\nperfect per-frame inputs fused, {args.fusion_roads} hand-made roads driven at 1 m per frame, "
              f"bev grid {GRIDS['cpu'].rows} x {GRIDS['cpu'].cols} @ {GRIDS['cpu'].resolution} m, All %")
        print("| rasterizer | Overwrite scene | Maxpool scene | Overwrite ego | Maxpool ego |")
        print("|---|---|---|---|---|")
        for name, sub in (("HDMapNet's snapped cv2.polylines", False), ("exact isotropic bands (the default)", True)):
            f = fused_ceiling(roads, sub)
            print(f"| {name} | {f[('scene', 'overwrite')]:.1f} | {f[('scene', 'maxpool')]:.1f} | "
                  f"{f[('ego', 'overwrite')]:.1f} | {f[('ego', 'maxpool')]:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
