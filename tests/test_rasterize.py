"""bddmap.core.rasterize: known answers, rotations, HDMapNet conventions, batch = single, visibility."""

import numpy as np
import pytest
from shapely import affinity
from shapely.geometry import LineString, Polygon

from bddmap.core.annotation import Annotation, Element
from bddmap.core.geometry import BevGrid, GeoOrigin, PixelmapGrid, transform_points, world_from_ego
from bddmap.core.rasterize import (
    CHANNELS,
    RasterStyle,
    bev_masks,
    bev_masks_batch,
    footprint_mask,
    pack_masks,
    painted_width,
    rasterize,
    scene_grid,
    scene_masks,
    scene_visibility,
    to_index,
    to_onehot,
    unpack_masks,
)

GRID = BevGrid()  # 200 x 200 at 0.15 m, ego x in [0, 30], y in [-15, 15]
MULTI = RasterStyle(labels="multilabel")


def ann_of(*items):
    return Annotation("c", GeoOrigin(0.0, 0.0), tuple(Element(f"e{i}", c, g) for i, (c, g) in enumerate(items)))


def bev_cell(x, y, grid=GRID):
    """(row, col) of the cell containing ego point (x, y)."""
    uv = transform_points(np.linalg.inv(grid.ego_from_bev()), np.array([[x, y]]))[0]
    return int(np.floor(uv[1] + 0.5)), int(np.floor(uv[0] + 0.5))


def test_channels_and_shape():
    assert CHANNELS == ("background", "divider", "ped_crossing", "boundary")
    m = bev_masks(ann_of(), (0.0, 0.0, 0.0))
    assert m.shape == (4, 200, 200) and m.dtype == np.uint8
    assert m[0].all() and not m[1:].any()


def test_line_lands_in_known_cells():
    # a divider across the road 5.02 m ahead of an ego at (100, 50) facing east
    ann = ann_of(("divider", LineString([(105.02, 30.0), (105.02, 70.0)])))
    m = bev_masks(ann, (100.0, 50.0, 0.0), style=MULTI)
    row, _ = bev_cell(5.02, 0.0)
    assert row == 166
    rows = np.flatnonzero(m[1].any(axis=1))
    # cv2.polylines(thickness=5) paints 7 cells across a straight line (centre +- 3)
    assert rows.tolist() == list(range(row - 3, row + 4))
    assert m[1, row].all()  # spans every column (the line is 40 m long)
    assert m[0, row].sum() == 0 and m[0, 10].all()


def test_90_degree_yaw_rotates_the_picture():
    # facing north, a line along world x at y = 55.02 lies 5.02 m ahead, across the grid
    ann = ann_of(("boundary", LineString([(80.0, 55.02), (120.0, 55.02)])), ("divider", LineString([(97.01, 40.0), (97.01, 80.0)])))
    m = bev_masks(ann, (100.0, 50.0, np.pi / 2), style=MULTI)
    assert m[3, 166].all()
    # the north-south divider 2.99 m west = 2.99 m to the left -> column 80
    _, col = bev_cell(0.0, 2.99)
    assert col == 80 and m[1, :, col].all()
    assert np.flatnonzero(m[1].any(axis=0)).tolist() == list(range(col - 3, col + 4))


def test_rotation_equivariance():
    items = [
        ("divider", LineString([(3.3, -7.1), (21.7, 2.9), (28.1, 9.4)])),
        ("boundary", LineString([(1.1, 8.2), (25.3, 7.7)])),
        ("ped_crossing", Polygon([(10.2, -4.1), (13.9, -4.3), (14.1, 4.2), (10.3, 4.4)])),
    ]
    base = bev_masks(ann_of(*items), (0.0, 0.0, 0.0))
    pose = np.array([37.2, -12.9, 0.61])
    moved = [(c, affinity.translate(affinity.rotate(g, pose[2], origin=(0, 0), use_radians=True), *pose[:2])) for c, g in items]
    out = bev_masks(ann_of(*moved), pose)
    assert (out != base).mean() < 1e-3  # equal up to a few ties from float rounding


def test_onehot_is_a_partition_with_hdmapnet_priority():
    # divider 0.3 m from a boundary: the boundary's (thickness + 4) footprint erases it there
    ann = ann_of(("divider", LineString([(0, 0.3), (30, 0.3)])), ("boundary", LineString([(0, 0.0), (30, 0.0)])))
    one = bev_masks(ann, (0.0, 0.0, 0.0))
    assert (one.sum(axis=0) == 1).all()
    multi = bev_masks(ann, (0.0, 0.0, 0.0), style=MULTI)
    assert (multi[1] & multi[3]).any()  # multilabel keeps both where they overlap
    assert not one[1].any() and one[3].sum() == multi[3].sum()
    assert (multi[0] == ~multi[1:].any(axis=0)).all()


def test_ped_crossing_modes():
    sq = Polygon([(10, -3), (14, -3), (14, 3), (10, 3)])  # 4 m along x, 6 m across
    ann = ann_of(("ped_crossing", sq))
    r, c = bev_cell(12.0, 0.0)
    outline = bev_masks(ann, (0, 0, 0), style=MULTI)[2]
    filled = bev_masks(ann, (0, 0, 0), style=RasterStyle(ped_crossing="filled", labels="multilabel"))[2]
    edges = bev_masks(ann, (0, 0, 0), style=RasterStyle(ped_crossing="edges", labels="multilabel"))[2]
    assert filled[r, c] and not outline[r, c] and not edges[r, c]
    # the outline has all four sides; "edges" only the two longest (the 6 m sides, across the road)
    r_side, c_side = bev_cell(12.0, 3.0)
    assert outline[r_side, c_side] and not edges[r_side, c_side]
    r_long, c_long = bev_cell(10.0, 0.0)
    assert outline[r_long, c_long] and edges[r_long, c_long]
    assert filled.sum() > outline.sum() > edges.sum()


def test_thickness_and_subpixel():
    ann = ann_of(("divider", LineString([(0, 0.41), (30, 0.41)])))
    widths = [int(bev_masks(ann, (0, 0, 0), style=RasterStyle(thickness=t))[1, 100].sum()) for t in (1, 3, 5, 9)]
    assert widths == [1, 5, 7, 11]  # OpenCV's widths for cv2.polylines thickness 1, 3, 5, 9
    sub = bev_masks(ann, (0, 0, 0), style=RasterStyle(subpixel=True))
    assert abs(int(sub[1].sum()) - int(bev_masks(ann, (0, 0, 0))[1].sum())) < 200
    with pytest.raises(ValueError):
        RasterStyle(thickness=0)
    with pytest.raises(ValueError):
        RasterStyle(ped_crossing="hatched")
    with pytest.raises(ValueError):
        RasterStyle(labels="soft")


def test_clipping_to_the_grid():
    far = ann_of(("divider", LineString([(-50, 100), (-40, 100)])))
    assert not bev_masks(far, (0, 0, 0))[1:].any()
    # a line 0.1 m beyond the grid's left edge still paints the edge cells (like a line drawn on a canvas)
    edge = ann_of(("boundary", LineString([(0, 15.1), (30, 15.1)])))
    m = bev_masks(edge, (0, 0, 0))
    assert m[3, :, 0].all() and not m[3, :, 5].any()
    # a huge line is clipped, not overflowed
    huge = ann_of(("divider", LineString([(-1e6, 0.2), (1e6, 0.2)])))
    assert bev_masks(huge, (0, 0, 0))[1, :, 100].all()


def test_batch_equals_single_frames():
    rng = np.random.default_rng(3)
    items = [("divider", LineString(rng.uniform(-40, 40, (5, 2)))) for _ in range(6)]
    items += [("boundary", LineString(rng.uniform(-40, 40, (3, 2)))) for _ in range(4)]
    items += [("ped_crossing", Polygon([(5, 5), (9, 5), (9, 12), (5, 12)]))]
    ann = ann_of(*items)
    poses = np.c_[rng.uniform(-20, 20, (8, 2)), rng.uniform(-np.pi, np.pi, 8)]
    batch = bev_masks_batch(ann, poses)
    assert batch.shape == (8, 4, 200, 200)
    for i, p in enumerate(poses):
        assert np.array_equal(batch[i], bev_masks(ann, p))


def test_scene_masks_known_cell_and_agreement_with_bev():
    ann = ann_of(("divider", LineString([(2.02, -20.0), (2.02, 40.0)])), ("boundary", LineString([(-20, 7.51), (40, 7.51)])))
    grid = scene_grid(ann, 0.15, margin=5.0)
    m = scene_masks(ann, grid, MULTI)
    assert m.shape == (4, grid.height, grid.width)
    uv = transform_points(grid.pixelmap_from_world(), np.array([[2.02, 0.0], [0.0, 7.51]]))
    (u0, v0), (u1, v1) = np.floor(uv + 0.5).astype(int)
    assert m[1, v0, u0] and m[3, v1, u1]
    # the same world lines in a frame's BEV grid: sample the scene masks at the BEV cell centres
    pose = np.array([-3.0, 0.0, 0.0])
    bev = bev_masks(ann, pose, style=MULTI)
    centres = transform_points(world_from_ego(pose), GRID.cell_centres_ego().reshape(-1, 2))
    suv = np.floor(transform_points(grid.pixelmap_from_world(), centres) + 0.5).astype(int)
    sampled = m[:, suv[:, 1], suv[:, 0]].reshape(4, 200, 200)
    for k in (1, 3):
        inter = (sampled[k] & bev[k]).sum()
        assert inter / (sampled[k] | bev[k]).sum() > 0.9


def test_rasterize_generic_grid_and_affine_only():
    ann = ann_of(("divider", LineString([(0.5, 0.5), (9.5, 0.5)])))
    m = rasterize(ann, np.eye(3), (10, 10), RasterStyle(thickness=1, labels="multilabel"))
    assert m[1, 1, 1:10].all() and m[1].sum() == 9
    with pytest.raises(ValueError):
        rasterize(ann, np.array([[1, 0, 0], [0, 1, 0], [0.1, 0, 1]]), (10, 10))


def test_footprint_and_visibility():
    grid = PixelmapGrid(x0=-50 + 0.075, y0=50 - 0.075, resolution=0.15, width=667, height=667)
    g = grid.pixelmap_from_world()
    fp = footprint_mask((0.0, 0.0, 0.0), GRID, g, (grid.height, grid.width))
    assert abs(int(fp.sum()) - 200 * 200) < 2 * 200 + 10  # 30 m x 30 m in 0.15 m cells, edges +- one row
    uv = np.floor(transform_points(g, np.array([[15.0, 0.0], [-1.0, 0.0], [15.0, 16.0]])) + 0.5).astype(int)
    assert fp[uv[0, 1], uv[0, 0]] and not fp[uv[1, 1], uv[1, 0]] and not fp[uv[2, 1], uv[2, 0]]
    vis = scene_visibility([(0, 0, 0), (0, 0, np.pi / 2), (0, 0, np.pi / 2)], GRID, grid)
    assert vis.dtype == np.uint16
    # yaw 0 covers x in [0, 30], y in [-15, 15]; facing north covers x in [-15, 15], y in [0, 30]
    (a, b, c) = np.floor(transform_points(g, np.array([[-5.0, 10.0], [20.0, 5.0], [5.0, 5.0]])) + 0.5).astype(int)
    assert vis[a[1], a[0]] == 2 and vis[b[1], b[0]] == 1 and vis[c[1], c[0]] == 3


def test_index_onehot_and_packing_round_trip():
    rng = np.random.default_rng(0)
    idx = rng.integers(0, 4, (3, 20, 37)).astype(np.uint8)
    oh = to_onehot(idx)
    assert oh.shape == (3, 4, 20, 37) and (oh.sum(axis=1) == 1).all()
    assert np.array_equal(to_index(oh), idx)
    packed = pack_masks(oh)
    assert packed.shape == (3, 4, 20, 5)
    assert np.array_equal(unpack_masks(packed, 37), oh)


def test_subcell_vertices_follow_the_line():
    """The default (``subpixel=True``) paints the band where the line lies inside its cells; HDMapNet's
    drawing (``subpixel=False``) snaps each end to a cell centre and tilts the band."""
    assert RasterStyle().subpixel is True
    ann = ann_of(("divider", LineString([(0.0, 10.4), (39.0, 12.6)])))
    true_v = 10.4 + np.arange(40) * 2.2 / 39
    dev = {}
    for sub in (False, True):
        m = rasterize(ann, np.eye(3), (24, 40), RasterStyle(thickness=2, subpixel=sub, labels="multilabel"))[1]
        centre = (m * np.arange(24)[:, None]).sum(0) / m.sum(0)  # the band's middle row, per column
        dev[sub] = np.abs(centre - true_v)[2:-2]  # away from the round caps
    assert dev[True].mean() < 0.8 * dev[False].mean() and dev[True].max() < dev[False].max(), dev


def _mean_width(thickness: int, angle_deg: float, subpixel: bool, n: int = 30) -> float:
    """Painted cells per unit length of 60-cell lines at ``angle_deg`` and random sub-cell offsets
    (the two round caps' area taken off)."""
    rng = np.random.default_rng(int(angle_deg * 10) + thickness)
    style = RasterStyle(thickness=thickness, subpixel=subpixel, labels="multilabel")
    a = np.deg2rad(angle_deg)
    d = np.array([np.cos(a), np.sin(a)])
    w = painted_width(thickness)
    widths = []
    for _ in range(n):
        c = np.array([50.0, 50.0]) + rng.uniform(-1, 1, 2)
        m = rasterize([Element("e", "divider", LineString([c - 30 * d, c + 30 * d]))], np.eye(3), (100, 100), style)[1]
        widths.append((m.sum() - np.pi * (w / 2) ** 2) / 60.0)
    return float(np.mean(widths))


def test_bands_are_isotropic():
    """Every angle and offset paints OpenCV's axis-aligned width (3 cells for thickness 2, 7 for 5);
    HDMapNet's snapped cv2.polylines paints 2-cell lines narrower at 22.5 degrees and wider at 45."""
    assert [painted_width(t) for t in (1, 2, 3, 4, 5, 9)] == [1, 3, 5, 5, 7, 11]
    for t in (2, 5):
        for angle in (0.0, 7.0, 22.5, 45.0):
            assert abs(_mean_width(t, angle, True) - painted_width(t)) < 0.2, (t, angle)
    assert _mean_width(2, 22.5, False) < 2.75 and _mean_width(2, 45.0, False) > 3.25


def test_bands_across_cell_centres_match_hdmapnet():
    """A line along a row of cell centres: the same cells across it as OpenCV paints (away from its ends)."""
    ann = ann_of(("divider", LineString([(2.0, 10.0), (37.0, 10.0)])))
    for t in (1, 2, 3, 5):
        a, b = (rasterize(ann, np.eye(3), (24, 40), RasterStyle(thickness=t, subpixel=s, labels="multilabel"))[1]
                for s in (True, False))
        assert np.array_equal(a[:, 8:32], b[:, 8:32]) and a[:, 20].sum() == painted_width(t), t


def test_filled_and_overlapping_shapes():
    """Filled polygons: exactly the cells whose centre is inside (holes empty); overlapping lines add up
    (nonzero winding), they do not cancel."""
    ring = Polygon([(2.2, 2.2), (17.8, 2.2), (17.8, 11.8), (2.2, 11.8)], [[(6.5, 5.5), (13.5, 5.5), (13.5, 8.5), (6.5, 8.5)]])
    filled = RasterStyle(ped_crossing="filled", labels="multilabel")
    m = rasterize(ann_of(("ped_crossing", ring)), np.eye(3), (14, 20), filled)[2]
    vv, uu = np.mgrid[0:14, 0:20]
    inside = (uu > 2.2) & (uu < 17.8) & (vv > 2.2) & (vv < 11.8) & ~((uu > 6.5) & (uu < 13.5) & (vv > 5.5) & (vv < 8.5))
    assert np.array_equal(m.astype(bool), inside)
    cross = ann_of(("divider", LineString([(0, 7), (19, 7)])), ("divider", LineString([(10, 0), (10, 13)])),
                   ("divider", LineString([(0, 7.2), (19, 7.2)])))
    m = rasterize(cross, np.eye(3), (14, 20), RasterStyle(thickness=2, labels="multilabel"))[1]
    assert m[6:9, :].all() and m[:, 9:12].all() and m.sum() == 20 * 3 + 14 * 3 - 9
