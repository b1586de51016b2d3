"""IPM engine in closed loop: render frames of a known ground, map them back."""

import cv2
import numpy as np

from bddmap.core import geometry as g
from bddmap.pixelmap.ipm import PixelmapConfig, build_mosaic, ipm_footprint
from bddmap.pixelmap.mosaic import SOURCE_NONE, TiledMosaic, write_mosaic

W, H, F = 320, 180, 175.0
RES = 0.05


def ground_texture(x, y):
    """A world ground pattern: a 2 m checkerboard whose cells encode position."""
    cx, cy = np.floor(x / 2.0).astype(int), np.floor(y / 2.0).astype(int)
    v = ((cx * 37 + cy * 91) % 200 + 30).astype(np.uint8)
    return np.stack([v, 255 - v, ((cx + cy) % 2 * 200 + 20).astype(np.uint8)], axis=-1)


def render(pose, K, T, hood=0):
    """Exact render of the ground for one pose (per-pixel ray casting)."""
    v, u = np.mgrid[0:H, 0:W]
    uv = np.c_[u.ravel(), v.ravel()].astype(float)
    xy, valid = g.unproject_to_ground(K, T, uv)
    w = g.transform_points(g.world_from_ego(pose), np.nan_to_num(xy))
    img = ground_texture(w[:, 0], w[:, 1]).reshape(H, W, 3)
    img[~valid.reshape(H, W)] = (200, 180, 160)
    if hood:
        img[H - hood :] = (20, 20, 20)
    return img


def setup():
    K = g.image_from_camera(F, W, H)
    T = g.camera_from_ego(np.radians(1.5), np.radians(2.5), 0.0, 1.4)
    poses = np.array([[i * 0.5, i * 0.2, 0.3 + 0.01 * i] for i in range(20)])
    return K, T, poses


def test_ipm_recovers_ground_texture():
    K, T, poses = setup()
    frames = [(i, render(p, K, T, hood=20)) for i, p in enumerate(poses)]
    cfg = PixelmapConfig(resolution=RES, max_range=12.0, max_lateral=6.0, tile=64)
    m = build_mosaic(frames, poses, K, T, hood_rows=20, cfg=cfg)
    img, src = m.to_arrays()
    grid = m.grid()
    written = src != SOURCE_NONE
    assert written.mean() > 0.3
    # every written pixel shows the ground texture at its world position
    rows, cols = np.nonzero(written)
    wxy = g.transform_points(grid.world_from_pixelmap(), np.c_[cols, rows].astype(float))
    # compare away from the checker edges (interpolation blurs 1 px there)
    fx, fy = (wxy[:, 0] / 2.0) % 1, (wxy[:, 1] / 2.0) % 1
    inner = (np.minimum(fx, 1 - fx) > 0.15) & (np.minimum(fy, 1 - fy) > 0.15)
    expect = ground_texture(wxy[inner, 0], wxy[inner, 1]).astype(int)
    got = img[rows[inner], cols[inner]].astype(int)
    assert np.median(np.abs(got - expect)) <= 2
    assert np.mean(np.abs(got - expect).max(axis=1) < 20) > 0.97
    # the newest frame overwrites: the last frame's footprint carries its index
    fp = ipm_footprint(K, T, W, H, 20, cfg)
    centre = g.transform_points(g.world_from_ego(poses[-1]), fp.ego_polygon.mean(axis=0, keepdims=True))
    u, v = g.transform_points(grid.pixelmap_from_world(), centre)[0]
    assert src[int(round(v)), int(round(u))] == len(poses) - 1
    # the hood colour never reaches the map
    assert not np.any(np.all(img[written] == (20, 20, 20), axis=1))


def test_source_index_points_to_a_frame_that_saw_the_pixel():
    K, T, poses = setup()
    frames = [(i, render(p, K, T)) for i, p in enumerate(poses)]
    cfg = PixelmapConfig(resolution=RES, max_range=12.0, max_lateral=6.0, tile=64)
    m = build_mosaic(frames, poses, K, T, hood_rows=0, cfg=cfg)
    _, src = m.to_arrays()
    grid = m.grid()
    rng = np.random.default_rng(0)
    rows, cols = np.nonzero(src != SOURCE_NONE)
    for k in rng.choice(len(rows), 50, replace=False):
        i = src[rows[k], cols[k]]
        w = g.transform_points(grid.world_from_pixelmap(), [[cols[k], rows[k]]])
        e = g.transform_points(g.inverse(g.world_from_ego(poses[i])), w)
        uv, depth = g.project_ego_points(K, T, np.c_[e, [0.0]])
        assert depth[0] > 0 and -2.5 <= uv[0, 0] <= W + 1.5 and -2.5 <= uv[0, 1] <= H + 1.5  # one map pixel of slack


def test_tiles_grow_with_area_not_bbox():
    m = TiledMosaic(0.05, tile=64)
    patch = np.full((10, 10, 3), 255, np.uint8)
    valid = np.ones((10, 10), bool)
    for k in range(50):  # a diagonal of 50 small writes, 1000 px apart
        m.write(patch, valid, k * 1024, k * 1024, k)
    assert len(m.tiles) == 50  # not 50 x 50
    g0 = m.grid()
    assert g0.width == 49 * 1024 + 10


def test_write_mosaic_files(tmp_path):
    m = TiledMosaic(0.1, tile=16)
    patch = np.zeros((20, 30, 3), np.uint8)
    patch[..., 2] = 200
    valid = np.ones((20, 30), bool)
    m.write(patch, valid, -5, 7, 3)
    grid = write_mosaic(m, tmp_path / "pixelmap.png", tmp_path / "pixelmap_source.png")
    img = cv2.imread(str(tmp_path / "pixelmap.png"))
    src = cv2.imread(str(tmp_path / "pixelmap_source.png"), cv2.IMREAD_UNCHANGED)
    assert img.shape == (20, 30, 3) and src.dtype == np.uint16 and (src == 3).all()
    assert (img[..., 2] == 200).all()
    assert np.isclose(grid.x0, 0.75) and np.isclose(grid.y0, 0.45)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pixelmap.png", "pixelmap_source.png"]


def test_decoder_errors_reach_the_caller_and_the_thread_stops():
    import threading

    import pytest

    from bddmap.pixelmap.prefetch import Prefetch as _Prefetch

    K, T, poses = setup()
    cfg = PixelmapConfig(resolution=RES, max_range=12.0, max_lateral=6.0, tile=64)

    def frames():
        for i, p in enumerate(poses):
            if i == 7:
                raise RuntimeError("frame 7 does not decode")
            yield i, render(p, K, T)

    with pytest.raises(RuntimeError, match="frame 7"):
        build_mosaic(frames(), poses, K, T, hood_rows=0, cfg=cfg)
    # a consumer that stops early: the producer stops too (its generator is closed)
    closed = threading.Event()

    def endless():
        try:
            i = 0
            while True:
                yield i
                i += 1
        finally:
            closed.set()

    pre = _Prefetch(endless(), depth=4)
    it = iter(pre)
    assert [next(it) for _ in range(3)] == [0, 1, 2]
    pre.close()
    assert closed.wait(2.0) and not pre._t.is_alive()


def test_owned_pixels_are_exactly_the_source_map():
    """Each frame's Owned pixels are where the source map holds its index, and no pixel twice."""
    from bddmap.pixelmap.ipm import footprint_in_grid as _footprint_in_grid, plan_ownership

    K, T, poses = setup()
    cfg = PixelmapConfig(resolution=RES, max_range=12.0, max_lateral=6.0, tile=64)
    fp = ipm_footprint(K, T, W, H, 0, cfg)
    m = TiledMosaic(cfg.resolution, cfg.tile)
    owned = plan_ownership(m, poses, range(len(poses)), fp)
    _, src = m.to_arrays()
    r0, _, c0, _ = m.extent
    total = 0
    for i, o in owned.items():
        rows, cols = o.grid_rc()
        assert (src[rows - r0, cols - c0] == i).all()
        total += len(o)
    assert total == int(np.count_nonzero(src != SOURCE_NONE))
    # the newest frame owns its whole footprint
    _, valid, _, _ = _footprint_in_grid(poses[-1], fp, m.grid_from_world())
    assert len(owned[len(poses) - 1]) == int(valid.sum())


def test_written_blocks_from_the_strips_as_written_are_those_of_the_file(tmp_path):
    """The blocks of 4 x 4 pixels a frame wrote, gathered from the source raster's strips as the
    mosaic is written (tiles of 16: strips of 1-16 rows, a width that is no multiple of 4), are
    those of the whole file, and a block with one written pixel counts."""
    from bddmap.pixelmap.stage import WrittenBlocks

    rng = np.random.default_rng(3)
    m = TiledMosaic(0.1, tile=16)
    for i in range(12):  # patches here and there, some one pixel wide
        h, w = int(rng.integers(1, 12)), int(rng.integers(1, 12))
        m.write(np.zeros((h, w, 3), np.uint8), rng.random((h, w)) < 0.7, int(rng.integers(-30, 30)),
                int(rng.integers(-30, 30)), i)
    r0, r1, c0, c1 = m.extent
    row = r0 + (-(-(r1 - r0 + 1) // 4) + 2) * 4 + 1  # one pixel alone, 2 blocks below: 2 rows in its block
    m.write(np.zeros((1, 1, 3), np.uint8), np.ones((1, 1), bool), row, c1 + 6 - (c1 - c0) % 4, 99)
    strips = WrittenBlocks(m.grid().width)
    write_mosaic(m, tmp_path / "pixelmap.png", tmp_path / "pixelmap_source.png", on_source=strips.add)
    src = cv2.imread(str(tmp_path / "pixelmap_source.png"), cv2.IMREAD_UNCHANGED)
    assert src.shape[1] % 4 and len(src) % 4  # both padded
    H, W = -(-src.shape[0] // 4) * 4, -(-src.shape[1] // 4) * 4
    padded = np.full((H, W), SOURCE_NONE, np.uint16)
    padded[: src.shape[0], : src.shape[1]] = src
    want = (padded != SOURCE_NONE).reshape(H // 4, 4, W // 4, 4).any(axis=(1, 3)).astype(np.uint8)
    whole = WrittenBlocks(src.shape[1])
    whole.add(src)
    assert np.array_equal(strips.result(), want) and np.array_equal(whole.result(), want)
    r, c = np.argwhere(src == 99)[0]
    assert want[r // 4, c // 4] == 1 and want.sum() < want.size
