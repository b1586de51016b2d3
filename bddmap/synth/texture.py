"""Ground texture of the synthetic world, rendered from its vector geometry on demand.

The ground is never held as one big raster.  ``GroundLevel`` cuts the world plane
into square tiles (``TILE`` texels, north-up) at one resolution, renders a tile
the first time a frame needs it (LRU-cached) and assembles a *mosaic* of tiles
around the current footprint that frames keep reusing until the car leaves it.
Several levels (2.5 cm ... 40 cm per texel) serve near and far rows of the image,
like mip-map levels.

Convention:
    Tile (ix, iy) covers world x in [ix*T*r, (ix+1)*T*r), y in [iy*T*r, (iy+1)*T*r)
    (T = TILE, r = resolution); texel (u, v) of a tile or mosaic has its centre at
    ``world_from_texel @ (u, v, 1)``, rows run south (v down).  Every texel value
    is a pure function of the world and the texel's world position (hash noise, see
    ``rng.py``), so tiles join without seams and frames are reproducible.
    Images are BGR uint8.
"""

from __future__ import annotations

from collections import OrderedDict

import cv2
import numpy as np
import shapely
from shapely.strtree import STRtree

from . import rng as R
from .world import World

TILE = 256  # texels per tile side

_BGR_GRASS = np.array([52.0, 104.0, 88.0], np.float32)
_BGR_DIRT = np.array([92.0, 118.0, 132.0], np.float32)
_BGR_CONCRETE = np.array([128.0, 132.0, 134.0], np.float32)


class _Layer:
    """Polygons of one world layer with a spatial index."""

    def __init__(self, polys):
        self.polys = [p for p in polys if not p.is_empty]
        self.tree = STRtree(self.polys) if self.polys else None

    def query(self, box):
        if self.tree is None:
            return []
        return [self.polys[i] for i in self.tree.query(box)]


class GroundLevel:
    """One resolution level of the ground texture (tiles + a reusable mosaic)."""

    def __init__(self, world: World, resolution: float, seed: int, cache_tiles: int = 160):
        self.world = world
        self.res = float(resolution)
        self.seed = int(seed)
        self.cache_tiles = cache_tiles
        self._tiles: OrderedDict = OrderedDict()
        self._mosaic = None  # (image, ix0, iy0, nx, ny)
        self.tiles_rendered = 0
        self.layers = {k: _Layer(v) for k, v in world.layers.items()}
        g = R.stream(seed, f"texture-bank-{resolution}")
        # white grain: any tile may use any bank entry (white noise has no continuity to keep)
        self._bank = [g.standard_normal((TILE, TILE)).astype(np.float32) for _ in range(4)]
        self.keys = {name: R.key(seed, f"texture-{name}") for name in ("asphalt", "terrain", "wear", "walk", "patch")}
        self.style = world.style

    # ------------------------------------------------------------------ tiles
    def tile_world_from_texel(self, ix: int, iy: int) -> np.ndarray:
        r, T = self.res, TILE
        return np.array([[r, 0.0, ix * T * r + r / 2.0], [0.0, -r, (iy + 1) * T * r - r / 2.0], [0.0, 0.0, 1.0]])

    def tile(self, ix: int, iy: int) -> np.ndarray:
        k = (ix, iy)
        t = self._tiles.get(k)
        if t is not None:
            self._tiles.move_to_end(k)
            return t
        t = self._render_tile(ix, iy)
        self.tiles_rendered += 1
        self._tiles[k] = t
        if len(self._tiles) > self.cache_tiles:
            self._tiles.popitem(last=False)
        return t

    def _mask(self, layer: str, A: np.ndarray, box, pad: int = 0) -> np.ndarray | None:
        """Coverage (float32 0..1, (TILE+2pad)^2) of a layer in a tile, None if empty."""
        polys = self.layers[layer].query(box)
        if not polys:
            return None
        n = TILE + 2 * pad
        xmin, ymin, xmax, ymax = box.bounds
        m = np.zeros((n, n), np.uint8)
        inv = np.linalg.inv(A)
        contours = []
        for p in polys:
            c = shapely.clip_by_rect(p, xmin, ymin, xmax, ymax)
            if c.is_empty:
                continue
            for q in getattr(c, "geoms", [c]):
                if q.geom_type != "Polygon" or q.is_empty:
                    continue
                rings = [q.exterior] + list(q.interiors)
                for ring in rings:
                    xy = np.asarray(ring.coords)
                    uv = xy @ inv[:2, :2].T + inv[:2, 2] + pad
                    contours.append(np.round(uv * 16.0).astype(np.int32))
                # fill each polygon with its holes in one call (even-odd keeps holes empty)
                cv2.fillPoly(m, contours, 255, lineType=cv2.LINE_AA, shift=4)
                contours = []
        if not m.any():
            return None
        return m.astype(np.float32) * np.float32(1.0 / 255.0)

    def _render_tile(self, ix: int, iy: int) -> np.ndarray:
        T, r, st = TILE, self.res, self.style
        A = self.tile_world_from_texel(ix, iy)
        x0, y1 = ix * T * r, (iy + 1) * T * r
        m = 0.5  # m margin so antialiased edges and clipping are exact at the tile border
        box = shapely.box(x0 - m, y1 - T * r - m, x0 + T * r + m, y1 + m)
        shape = (T, T)
        bank = self._bank[int(R.hash_unit(self.keys["asphalt"], ix, iy)[0] * 4) % 4]
        if (ix + iy) % 2:
            bank = bank.T
        grain = bank * np.float32(min(1.0, 0.025 / r) ** 0.5)

        # terrain everywhere
        t = R.fbm(self.keys["terrain"], A, shape, (1.5, 6.0), (0.5, 0.5))
        kind = st["terrain"]
        if kind == "grass":
            mix = np.clip(0.5 + 0.8 * t, 0, 1)[..., None]
            col = _BGR_GRASS * (1 - mix) + _BGR_DIRT * mix
        elif kind == "dirt":
            col = np.broadcast_to(_BGR_DIRT, shape + (3,)) * (1.0 + 0.12 * t)[..., None]
        else:
            col = np.broadcast_to(_BGR_CONCRETE, shape + (3,)) * (1.0 + 0.06 * t)[..., None]
        img = (col + (6.0 * grain)[..., None]).astype(np.float32)

        def lay(mask, colour):
            """img <- img + (colour - img) * mask, only on the rows the mask touches."""
            if mask is None:
                return
            rows = np.flatnonzero(mask.any(axis=1))
            if len(rows) == 0:
                return
            a, b = rows[0], rows[-1] + 1
            sub = img[a:b]
            col = colour[a:b] if np.ndim(colour) == 3 and colour.shape[0] == T else colour
            diff = np.subtract(col, sub, dtype=np.float32)
            diff *= mask[a:b, :, None]
            sub += diff

        mw = self._mask("sidewalk", A, box)
        if mw is not None:
            walk = st["sidewalk_gray"] * (1.0 + 0.05 * R.value_noise(self.keys["walk"], A, shape, 2.0)) + 4.0 * grain
            lay(mw, walk[..., None] * np.array([0.97, 1.0, 1.01], np.float32))
        lay(self._mask("curb", A, box), (st["curb_gray"] + 4.0 * grain)[..., None])
        mr = self._mask("road", A, box)
        if mr is not None:
            blotch = R.fbm(self.keys["asphalt"], A, shape, (0.6, 2.5, 10.0), (0.3, 0.4, 0.3))
            g = st["asphalt_gray"] * (1.0 + 0.09 * blotch) + 7.0 * grain
            asphalt = g[..., None] + np.array(st["asphalt_tint"], np.float32)
            lay(mr, asphalt)
            if st.get("shoulder_light"):  # a paved shoulder lighter than the lanes, a little coarser
                lay(self._mask("shoulder_light", A, box), asphalt * np.float32(st["shoulder_light"]) + (4.0 * grain)[..., None])
            lay(self._mask("patch_dark", A, box), asphalt * np.float32(0.82))
            lay(self._mask("patch_light", A, box), asphalt * np.float32(1.15))
            pw, py = self._mask("paint_white", A, box), self._mask("paint_yellow", A, box)
            if pw is not None or py is not None:
                wear = R.fbm(self.keys["wear"], A, shape, (0.15, 0.6, 2.0), (0.3, 0.4, 0.3))
                # worn paint keeps 40 % of its contrast at least; beyond the seeds' 0.35 it fades further
                floor = 0.4 if st["paint_wear"] <= 0.35 else 0.1
                keep = np.clip(1.0 - st["paint_wear"] * (0.6 + 1.2 * np.abs(wear)) + 0.04 * grain, floor, 1.0)
                if pw is not None:
                    lay(pw * keep, (st["paint_white"] + 3.0 * grain)[..., None] * np.ones(3, np.float32))
                if py is not None:
                    lay(py * keep, np.array(st["paint_yellow_bgr"], np.float32) + (3.0 * grain)[..., None])
        pad = int(np.ceil(0.45 / r))
        if pad < TILE // 2:
            ms = self._mask("shadow", A, shapely.box(x0 - pad * r - m, y1 - (T + pad) * r - m, x0 + (T + pad) * r + m, y1 + pad * r + m), pad)
        else:
            ms = None
        if ms is not None and pad:
            # soft shadow edges (penumbra ~0.15 m); the pad keeps the blur seamless across tiles
            ms = cv2.GaussianBlur(ms, (0, 0), max(0.5, 0.15 / r))[pad:-pad, pad:-pad]
        if ms is not None:
            img *= (1.0 - (1.0 - st["shadow_factor"]) * ms)[..., None]
        return np.clip(img, 0, 255).astype(np.uint8)

    # ------------------------------------------------------------------ mosaic
    def mosaic(self, xmin: float, ymin: float, xmax: float, ymax: float):
        """(image, world_from_texel) of a tile mosaic covering the world box.

        The previous mosaic is reused while it still covers the box; a new one gets
        a margin of one tile on every side.
        """
        T, r = TILE, self.res
        ix0, ix1 = int(np.floor(xmin / (T * r))), int(np.floor(xmax / (T * r)))
        iy0, iy1 = int(np.floor(ymin / (T * r))), int(np.floor(ymax / (T * r)))
        mo = self._mosaic
        if mo is None or not (mo[1] <= ix0 and ix1 < mo[1] + mo[3] and mo[2] <= iy0 and iy1 < mo[2] + mo[4]):
            ix0, iy0, ix1, iy1 = ix0 - 1, iy0 - 1, ix1 + 1, iy1 + 1
            nx, ny = ix1 - ix0 + 1, iy1 - iy0 + 1
            img = np.empty((ny * T, nx * T, 3), np.uint8)
            for j in range(ny):
                iy = iy1 - j  # rows run south
                for i in range(nx):
                    img[j * T : (j + 1) * T, i * T : (i + 1) * T] = self.tile(ix0 + i, iy)
            mo = self._mosaic = (img, ix0, iy0, nx, ny)
        img, ix0, iy0, nx, ny = mo
        A = self.tile_world_from_texel(ix0, iy0 + ny - 1)
        return img, A
