"""The elements stage: vectorized pre-annotations (``elements.json``) of one clip.

Paper appendix A.2: "road elements extracted by a model are transformed to the
ground plane ... the road elements related points are filtered and vectorized
into instance level lanes and boundaries"; a person then reviews them.  bddmap's
extractor is classical (no trained weights); the method and the attributes are
documented in ``data_spec/elements.md``:

1. evidence (``bddmap.elements.detect``): every ``frame_step``-th frame of the
   moving car is projected onto the ground with its pose and the clip's camera (the
   pixel-map engine's homography), paint / yellow / paint-free ground are measured
   per pixel and voted into a tiled 0.1 m world grid;
2. vectorization (``bddmap.elements.vector``): cells painted in enough of the frames
   that saw them -> thin marks -> centre lines of connected pieces -> pieces linked
   along their direction into instances -> smoothed polylines with style
   (solid / dashed / double), colour and confidence (dividers); the road surface
   connected to the driven path -> its border where both sides were seen
   (boundaries); groups of parallel wide stripes (pedestrian crossings);
3. ``elements.json`` (``bddmap.core.annotation`` format, source "elements", world frame).

The stage reads ``trajectory.json`` and ``calibration.json`` (estimated in
production; see ``bddmap.elements.evaluate.truth_clip_folder`` for true ones) and
``pixelmap.json`` when present (its hood rows, and its ``refined_poses`` when the map
was built with ``--refine``: the elements then lie on ``pixelmap.png``), writes ``elements.json`` with a
provenance record and ``reports/elements.json``, and skips when up to date.
"""

from __future__ import annotations

import queue
import threading
import time
from dataclasses import asdict, dataclass, replace

import numpy as np
import shapely
from shapely.geometry import LineString
from shapely.ops import substring

from ..core.annotation import Annotation, Element, save_annotation
from ..core.config import strict_from_dict
from ..core.errors import BddmapError
from ..core.progress import progress
from ..core.stage import ClipStage, StageResult, run_clip_stage
from ..core.video import VideoReader, threads_per_clip
from ..pixelmap.ipm import PixelmapConfig, ipm_footprint
from ..pixelmap.prefetch import Prefetch
from ..pixelmap.stage import SHOWN_INSET_M, hood_rows_for_clip, map_poses, shown_from_written, shown_mask
from .detect import EvidenceGrid, detect_frame
from .polyline import extend_to_unseen, fill_polys, sample_mask
from .vector import vectorize

STAGE = "elements"


@dataclass(frozen=True)
class ElementsConfig:
    # ---- frames and footprint
    frame_step: int = 3  # use every n-th frame ...
    min_move: float = 0.5  # ... and only when the car moved at least this far (m) since the last used one
    max_range: float = 20.0  # ground used per frame: up to this far ahead of the camera (m) ...
    max_lateral: float = 12.0  # ... this far to each side (m) ...
    min_range: float = 0.0  # ... and no nearer (m)
    horizon_margin_deg: float = 4.0  # rows at least this angle below the horizon
    hood_margin_frac: float = 0.01  # extra rows above the hood, fraction of the height
    # ---- per-frame detection (bddmap.elements.detect)
    det_resolution: float = 0.1  # m per pixel of the per-frame ground patch
    acc_resolution: float = 0.1  # m per cell of the accumulator (a multiple of det_resolution)
    paint_max_width: float = 0.7  # top-hat square (m): bright marks narrower than this are paint
    ground_width: float = 1.2  # m: square of the opening that removes paint from the ground (road surface test)
    paint_contrast: float = 16.0  # paint is brighter than the ground around it by this (grey levels) ...
    paint_contrast_rel: float = 0.22  # ... and by this fraction of the ground's grey
    yellow_rb: float = 45.0  # yellow paint: red - blue above this (levels)
    # ---- accumulation and filtering
    min_visits: int = 3  # a cell counts as seen after this many frames
    paint_ratio: float = 0.35  # a cell is paint when painted in this fraction of the frames that saw it ...
    paint_range: float = 12.0  # ... at most this far ahead (m), where min_visits did (the near views the pixel map shows)
    min_piece_length: float = 0.6  # m: shorter paint pieces are dropped (specks)
    faded_contrast: float = 8.0  # worn yellow lines: mean grey this far above the paint-free ground (0: off) ...
    faded_contrast_rel: float = 0.08  # ... and this fraction of it ...
    faded_chroma: float = 21.0  # ... with a mean chroma at least this (yellow; asphalt has a few levels) ...
    faded_clearance: float = 0.3  # ... and at least this far (m) from paint the paint test found
    # ---- dividers
    link_min_piece: float = 1.0  # m: pieces at least this long are linked; shorter ones join the line they lie on
    link_gap: float = 12.0  # m: largest gap between pieces of one line (dash gaps, occlusions)
    link_lateral: float = 0.35  # m: largest sideways miss when extending a piece across a gap
    link_angle_deg: float = 12.0  # largest angle between a piece and the gap it jumps
    double_max_sep: float = 0.5  # m: two parallel lines this close are one double line ...
    double_dip: float = 0.1  # ... and so is one painted band whose mean grey across dips this much between two peaks
    min_divider_length: float = 4.0  # m: shorter instances are dropped
    solid_coverage: float = 0.6  # painted fraction of its length above which a line is solid
    extend_solid: float = 4.0  # m: a line ending this close to the edge of the seen area goes on to it ...
    extend_dashed: float = 10.0  # ... a dashed one (the next dash may lie beyond the edge)
    # ---- boundaries
    road_resolution: float = 0.2  # m per cell of the road-surface rasters (a multiple of acc_resolution)
    road_chroma: float = 14.0  # road surface is grey: chroma below this
    road_open: float = 1.0  # m: radius of the opening that smooths the road surface (cuts thin leaks)
    shoulder_max: float = 1.2  # m: road beyond the outermost solid line reaches at most this far ...
    paved_shoulder_max: float = 3.2  # ... unless a paved shoulder lighter than the asphalt reaches this far (0: off)
    paved_min_step: float = 4.0  # grey levels: the step that ends a paved shoulder (and 3 % of its grey)
    min_boundary_length: float = 4.0  # m
    boundary_gap: float = 10.0  # m: outline pieces this close that continue each other are one boundary
    boundary_end_trim: float = 1.0  # m: off each outline piece's ends before they are linked (they turn along the unseen)
    extend_boundary: float = 5.0  # m: like extend_solid, for boundaries
    edge_reach: float = 1.0  # m: the asphalt's edge is looked for this far either side of the road's outline (0: off)
    edge_window: float = 0.4  # m: the ground compared before / beyond each candidate edge
    edge_ref_sigma: float = 3.0  # m: the outline smoothed by this before the search (bulges into shadows removed)
    edge_open_length: float = 8.0  # m: ... after its outward bumps shorter than this are cut off (0: not) ...
    edge_open_max_turn: float = 15.0  # deg: ... where it turns less than this over that length (not at a corner) ...
    edge_open_min_bump: float = 0.5  # m: ... and stand out this far (cut with 2 x edge_ref_sigma either side)
    edge_smoothness: float = 8.0  # grey levels per 0.05 m the edge moves between stations 0.5 m apart
    edge_min_step: float = 8.0  # grey levels: a weaker step takes its neighbours' offset
    # ---- crossings
    stripe_min_width: float = 0.3  # m: paint pieces at least this wide are crossing stripes
    min_stripes: int = 3  # a crossing has at least this many stripes
    crossing_paint_ratios: tuple[float, ...] = (0.6, 0.7)  # stricter paint cuts also searched for crossings (smeared stripes)
    crossing_merge_gap: float = 2.5  # m: crossings side by side, their stripes parallel and this close across them, are one
    extend_to_map: bool = True  # ends carried on to the edge of what pixelmap.png shows (when there is one)
    # ---- output
    vertex_spacing: float = 1.5  # m between vertices of the output polylines
    simplify_tolerance: float = 0.1  # m: every output line Douglas-Peucker simplified to this (0: off; ends kept)
    smooth_sigma: float = 1.0  # m: Gaussian smoothing along the lines

    def __post_init__(self):  # a list from JSON: the same config as the tuple (configs are compared)
        object.__setattr__(self, "crossing_paint_ratios", tuple(float(r) for r in self.crossing_paint_ratios))

    def to_json(self) -> dict:
        return asdict(self)

    def check(self) -> "ElementsConfig":
        """Raise ``BddmapError`` naming the first unusable field."""
        f = self.acc_resolution / self.det_resolution
        if not (self.det_resolution > 0 and f >= 1 and abs(f - round(f)) < 1e-6):
            raise BddmapError("invalid elements config: acc_resolution must be a whole multiple of det_resolution")
        if self.frame_step < 1 or self.min_visits < 1:
            raise BddmapError("invalid elements config: frame_step and min_visits must be at least 1")
        if not 0 <= self.simplify_tolerance <= 1:
            raise BddmapError("invalid elements config: simplify_tolerance must be in [0, 1] m")
        if not 0 < self.paint_ratio <= 1:
            raise BddmapError("invalid elements config: paint_ratio must be in (0, 1]")
        if not all(self.paint_ratio < r <= 1 for r in self.crossing_paint_ratios):
            raise BddmapError("invalid elements config: crossing_paint_ratios must be above paint_ratio and at most 1 "
                              "(set them too when raising paint_ratio; () for none)")
        if not (self.boundary_end_trim >= 0 and self.boundary_gap >= 0):
            raise BddmapError("invalid elements config: boundary_gap and boundary_end_trim must not be negative (m)")
        if not self.crossing_merge_gap >= 0:
            raise BddmapError("invalid elements config: crossing_merge_gap must be 0 (off) or more (m)")
        if self.edge_reach and (self.edge_reach < 0.1 or self.edge_window <= 0 or self.edge_smoothness < 0):
            raise BddmapError("invalid elements config: edge_reach must be 0 (off) or at least 0.1 m, edge_window "
                              "positive and edge_smoothness not negative")
        if (not (self.edge_open_length == 0 or self.edge_open_length >= 1.0) or not 0 < self.edge_open_max_turn <= 180
                or not self.edge_open_min_bump >= 0):
            raise BddmapError("invalid elements config: edge_open_length must be 0 (off) or at least 1 m, "
                              "edge_open_max_turn within (0, 180] deg and edge_open_min_bump not negative (m)")
        if self.paved_shoulder_max and self.paved_shoulder_max < 1.0:
            raise BddmapError("invalid elements config: paved_shoulder_max must be 0 (off) or at least 1 m")
        if min(self.faded_contrast, self.faded_contrast_rel, self.faded_chroma, self.faded_clearance) < 0:
            raise BddmapError("invalid elements config: faded_contrast, faded_contrast_rel, faded_chroma and "
                              "faded_clearance must not be negative")
        if self.paint_range <= self.min_range:
            raise BddmapError("invalid elements config: paint_range must be beyond min_range")
        if self.max_range <= self.min_range or self.max_lateral <= 0:
            raise BddmapError("invalid elements config: empty ground footprint (max_range, min_range, max_lateral)")
        return self

    @classmethod
    def from_json(cls, d: dict) -> "ElementsConfig":
        """Build from a dict; unknown keys are refused."""
        return strict_from_dict(cls, d, "elements config").check()


@dataclass(frozen=True)
class ElementsResult:
    elements: tuple[Element, ...]
    grid: EvidenceGrid | None
    stats: dict


def _used_frames(poses: np.ndarray, frame_step: int, min_move: float) -> list[int]:
    """Frame indices to use: every ``frame_step``-th with a finite pose, once the car moved ``min_move``."""
    out, last = [], None
    for i in range(0, len(poses), max(1, int(frame_step))):
        p = poses[i]
        if not np.all(np.isfinite(p)):
            continue
        if last is not None and np.hypot(*(p[:2] - last[:2])) < min_move:
            continue
        out.append(i)
        last = p
    return out


class EvidencePass:
    """Votes the evidence of frames into an :class:`EvidenceGrid`, one ``(index, frame)`` at a
    time, so the frames can come from another stage's decoding (the pixel-map pass:
    ``pixelmap.run_stage(frame_consumer=...)``) instead of a second decode of the video.

    ``used``: the frame indices to use (others are ignored); None = every frame given.
    """

    def __init__(self, poses: np.ndarray, K, cam_from_ego, hood_rows: int, cfg: ElementsConfig = ElementsConfig(),
                 used=None):
        self.poses, self.K, self.cam_from_ego, self.hood_rows, self.cfg = poses, K, cam_from_ego, int(hood_rows), cfg
        self.used = None if used is None else set(int(i) for i in used)
        self.grid = EvidenceGrid(cfg.acc_resolution)
        self.fp = None
        self.frames_seen = 0
        self.seconds = 0.0

    def footprint(self, width: int, height: int):
        """The IPM footprint of the detector for frames of ``width`` x ``height``."""
        if self.fp is None:
            cfg = self.cfg
            pcfg = PixelmapConfig(resolution=cfg.det_resolution, max_range=cfg.max_range, max_lateral=cfg.max_lateral,
                                  min_range=cfg.min_range, horizon_margin_deg=cfg.horizon_margin_deg)
            try:
                self.fp = ipm_footprint(self.K, self.cam_from_ego, width, height, self.hood_rows, pcfg)
            except ValueError as e:  # a camera that sees no ground within range
                raise BddmapError(f"elements: {e}") from None
        return self.fp

    def rows(self, width: int, height: int) -> tuple[int, int]:
        """Image rows (first, last + 1) the detector reads."""
        fp = self.footprint(width, height)
        return fp.v0, fp.v1 + 1

    def __call__(self, index: int, frame: np.ndarray) -> bool:
        """Add one frame; returns whether it was used."""
        if self.used is not None and index not in self.used:
            return False
        t = time.perf_counter()
        cfg = self.cfg
        self.footprint(frame.shape[1], frame.shape[0])
        ev = detect_frame(frame, self.poses[index], self.fp, cfg)
        if ev is not None:
            self.grid.add(ev)
        self.frames_seen += 1
        self.seconds += time.perf_counter() - t
        return True


class SharedEvidence:
    """A frame consumer for ``pixelmap.run_stage``: it learns the poses, camera and hood rows
    the pixel map uses (``start``), then takes the frames of the elements stage as the
    pixel-map pass decodes them; ``elements.run_stage(evidence=...)`` then only vectorizes."""

    def __init__(self, config: ElementsConfig = ElementsConfig()):
        self.config = config.check()
        self.evidence: EvidencePass | None = None
        self._thread = None
        self._outcome: list = []
        self._aborted = False
        self.written_blocks = None  # (blocks, grid) of the pixel map the pass wrote (``written``)

    def written(self, blocks: np.ndarray, grid) -> None:
        """The written blocks of the pixel map's source raster and its grid, from the pixel-map stage
        (``pixelmap.stage.WrittenBlocks``): the map's edge for ``extend_to_map`` without reading
        ``pixelmap_source.png`` back."""
        self.written_blocks = (blocks, grid)

    def start(self, poses: np.ndarray, K, cam_from_ego, hood_rows: int, frame_count: int) -> None:
        """Learn the pass's poses, camera and hood; start the detection thread."""
        used = _used_frames(poses[:frame_count], self.config.frame_step, self.config.min_move)
        self.evidence = EvidencePass(np.asarray(poses), K, cam_from_ego, hood_rows, self.config, used)
        self._outcome = []
        self._aborted = False
        self.written_blocks = None
        if threads_per_clip() == 1:  # inline: detect in __call__, vectorize in result()
            self._thread = None
            return
        self._queue = queue.Queue(maxsize=16)
        self._thread = threading.Thread(target=self._work, daemon=True)
        self._thread.start()

    _END = None

    def _work(self) -> None:
        """Detect on the queued frames (OpenCV releases the GIL, so this overlaps with the
        pixel map's sampling), then vectorize; exceptions are kept for ``result``."""
        ev, err = self.evidence, None
        while True:
            item = self._queue.get()
            if item is self._END:
                break
            if err is None:
                try:
                    ev(*item)
                except BaseException as e:  # keep draining so the decoding pass never blocks
                    err = e
        if self._aborted:
            return
        try:
            if err is not None:
                raise err
            self._outcome.append(_vectorized(ev.grid, ev.poses, self.config, ev.seconds))
        except BaseException as e:  # re-raised by result()
            self._outcome.append(e)

    def __call__(self, index: int, frame: np.ndarray) -> None:
        ev = self.evidence
        if ev is not None and (ev.used is None or index in ev.used):
            if self._thread is None:
                ev(index, frame)
            else:
                self._queue.put((index, frame))

    def rows(self, width: int, height: int) -> tuple[int, int] | None:
        """Image rows (first, last + 1) this consumer reads (None before ``start``)."""
        return None if self.evidence is None else self.evidence.rows(width, height)

    def finish(self) -> None:
        """The decoding pass is over: the thread detects what is queued, then vectorizes (it
        overlaps with the pixel map's PNG writing, which spends its time in zlib without
        the GIL); ``result`` waits for it."""
        if self._thread is not None:
            self._queue.put(self._END)

    def abort(self) -> None:
        """The pass failed: stop the thread without vectorizing."""
        self._aborted = True
        if self._thread is not None:
            self._queue.put(self._END)
            self._thread.join()
            self._thread = None

    def result(self) -> "ElementsResult":
        """The vectorized elements of the evidence (waits for the thread)."""
        if self._thread is None:
            if self.evidence is None or self._aborted:
                raise RuntimeError("SharedEvidence.result() before start() or after abort()")
            ev = self.evidence
            return _vectorized(ev.grid, ev.poses, self.config, ev.seconds)
        self._thread.join()
        out = self._outcome[0]
        if isinstance(out, BaseException):
            raise out
        return out


def accumulate(frames, poses: np.ndarray, K, cam_from_ego, hood_rows: int, cfg: ElementsConfig = ElementsConfig(),
               on_frame=None) -> EvidenceGrid:
    """Vote the evidence of every ``(index, frame)`` into an :class:`EvidenceGrid`."""
    p = EvidencePass(poses, K, cam_from_ego, hood_rows, cfg)
    for index, frame in frames:
        p(index, frame)
        if on_frame is not None:
            on_frame(index)
    return p.grid


def _vectorized(grid: EvidenceGrid, poses: np.ndarray, cfg: ElementsConfig, t_accumulate: float) -> ElementsResult:
    if grid.extent is None:
        return ElementsResult((), grid, {"frames": 0, "seconds_accumulate": round(t_accumulate, 3), "seconds_vectorize": 0.0})
    t1 = time.perf_counter()
    elements, vstats = vectorize(grid, poses, cfg)
    stats = {"frames": grid.frames, "tiles": len(grid.tiles), "accumulator_megabytes": round(grid.nbytes / 2**20, 1),
             "seconds_accumulate": round(t_accumulate, 3), "seconds_vectorize": round(time.perf_counter() - t1, 3),
             **vstats}
    return ElementsResult(tuple(elements), grid, stats)


def extract_elements(frames, poses: np.ndarray, K, cam_from_ego, hood_rows: int,
                     cfg: ElementsConfig = ElementsConfig(), on_frame=None) -> ElementsResult:
    """The whole extractor on ``(index, frame)`` pairs (indices into ``poses`` (N, 3))."""
    t0 = time.perf_counter()
    grid = accumulate(frames, poses, K, cam_from_ego, hood_rows, cfg, on_frame)
    return _vectorized(grid, poses, cfg, time.perf_counter() - t0)


# --------------------------------------------------------------------------- the stage
#: the vectorizer's version in the stage record: raised when the same config gives other
#: elements (clip folders made before then redo their elements once, not keep the old ones)
METHOD_VERSION = 2
#: the elements stage's files: ``elements.json`` carries its record
ELEMENTS = ClipStage(STAGE, "elements")


def run_stage(clip, config: ElementsConfig = ElementsConfig(), force: bool = False, quiet: bool = True,
              evidence: SharedEvidence | None = None) -> StageResult:
    """The elements stage of a clip folder with ``trajectory.json`` and ``calibration.json``
    (and usually ``pixelmap.json``): writes ``elements.json`` and ``reports/elements.json``.
    Skips when up to date (same config, video, trajectory, calibration and pixel-map meta).

    ``evidence``: the evidence already gathered during the pixel-map pass (no second decode);
    used when it was made with this config, these poses and these hood rows."""
    manifest = clip.load_manifest()
    video, _ = clip.source_paths(manifest)
    stage_cfg = {"elements": config.check().to_json(), "method": METHOD_VERSION}
    inputs = {"video": video, "trajectory": clip.path("trajectory"), "calibration": clip.path("calibration")}
    if clip.exists("pixelmap_meta"):
        inputs["pixelmap_meta"] = clip.path("pixelmap_meta")
    run: dict = {}

    def compute() -> Annotation:
        traj = clip.load_trajectory()
        res = _extract_for_clip(clip, manifest, video, traj, config, quiet, evidence, run)
        els = res.elements
        if config.extend_to_map and clip.exists("pixelmap_meta") and clip.exists("pixelmap_source"):
            shown = None
            if evidence is not None and evidence.written_blocks is not None:
                blocks, grid = evidence.written_blocks
                if grid == clip.load_pixelmap(require_image=False).grid:  # the map on disk is the one the pass wrote
                    shown = shown_from_written(blocks, grid, SHOWN_INSET_M)
            els, run["stats"]["ends_extended_to_map"] = extend_to_map(els, clip, config, shown)
        return Annotation(clip_id=manifest["clip_id"], geo_origin=traj.origin, elements=els, source="elements")

    def save(ann: Annotation, record: dict) -> Annotation:
        save_annotation(clip.path("elements"), ann, record)
        return ann

    def report(ann: Annotation, seconds: float) -> dict:
        counts = {c: len(ann.of_class(c)) for c in ("divider", "ped_crossing", "boundary")}
        return {"seconds": round(seconds, 3), "frames_used": run["used"], "hood_rows": run["hood"],
                "poses": run["pose_source"], "decode": "shared with the pixel-map pass" if run["shared"] else "own",
                "counts": counts, **run["stats"]}

    return run_clip_stage(clip, ELEMENTS, stage_cfg, inputs, compute=compute, save=save,
                          load=clip.load_elements, report=report, force=force, clear_rejection=False)


def extend_to_map(elements, clip, cfg: ElementsConfig, shown=None) -> tuple[tuple[Element, ...], int]:
    """Every divider's and boundary's ends cut back (:func:`_cut_to`) or carried on to the edge of what the clip's pixel map
    shows (``pixelmap_source.png``'s written pixels, ``pixelmap.stage.SHOWN_INSET_M`` in from their
    edge, as the reviewer's ruler takes it), as far as the vectorizer carries them to the edge
    of what its own frames saw (``extend_solid`` / ``extend_dashed`` / ``extend_boundary``), not
    across a crossing, and simplified again.  The map's frames see farther than the
    vectorizer's (``PixelmapConfig.max_range`` 22 m and a 3 degree horizon margin against 20 m
    and 4 degrees; far views are blurred, so the vectorizer does not use them), so a line
    crossing the last frame's view would otherwise stop 1.5-3 m short of where the map still
    shows it.  ``shown``: that area as (mask, grid) when known (the pixel-map pass gives it:
    :func:`bddmap.pixelmap.stage.shown_from_written`), else read from the clip folder.  Returns
    (elements, how many ends moved)."""
    shown, grid = shown if shown is not None else shown_mask(clip, clip.load_pixelmap(require_image=False).grid,
                                                            SHOWN_INSET_M)
    crossings = [e.geometry for e in elements if e.cls == "ped_crossing"]
    blocked = fill_polys(shown.shape, grid, [c.buffer(0.5) for c in crossings]).astype(np.uint8) if crossings else None
    out, n = [], 0
    for e in elements:
        if e.cls in ("divider", "boundary") and isinstance(e.geometry, LineString):
            reach = cfg.extend_boundary if e.cls == "boundary" else (
                cfg.extend_dashed if e.attributes.get("style") == "dashed" else cfg.extend_solid)
            g, cut = _cut_to(e.geometry, shown, grid)
            # (a boundary goes on past a crossing, as the vectorizer's own extension lets it)
            line, k = extend_to_unseen(np.asarray(g.coords, float), shown, None if e.cls == "boundary" else blocked,
                                       grid, reach)
            if k or cut:
                g = LineString(line) if k else g
                # simplified again, or (unsimplified output) the new end given vertices as the rest
                g = g.simplify(cfg.simplify_tolerance, preserve_topology=False) if cfg.simplify_tolerance else \
                    g.segmentize(cfg.vertex_spacing)
                attrs = {**e.attributes, "length_m": round(g.length, 2)} if "length_m" in e.attributes else e.attributes
                e = replace(e, geometry=g, attributes=attrs)
                n += k + cut
        out.append(e)
    return tuple(out), n


def _cut_to(line: LineString, shown: np.ndarray, grid, step: float = 0.1) -> tuple[LineString, int]:
    """``line`` with the parts of its ends outside ``shown`` cut off (at most 3 m each, the line
    kept at least 1 m long; its middle is never cut): (line, how many ends were cut)."""
    L = line.length
    s = np.linspace(0.0, L, max(2, int(np.ceil(L / step)) + 1))
    inside = sample_mask(shown, grid, shapely.get_coordinates(shapely.line_interpolate_point(line, s)))
    if not inside.any():
        return line, 0
    a, b = s[int(np.argmax(inside))], s[len(s) - 1 - int(np.argmax(inside[::-1]))]
    a, b = (a if a <= 3.0 else 0.0), (b if L - b <= 3.0 else L)
    if b - a < 1.0 or (a == 0.0 and b == L):
        return line, 0
    return substring(line, a, b), int(a > 0) + int(b < L)


def _clip_poses(clip, traj, video, cal, n: int, config: ElementsConfig):
    """The poses the pixel map was drawn with (refined ones when ``--refine`` made it) and the hood rows."""
    poses, pose_source = traj.poses, "trajectory"
    if clip.exists("pixelmap_meta"):
        meta = clip.load_json("pixelmap_meta")
        hood = int(meta.get("hood_rows", 0))
        # refined poses when build-pixelmap --refine made the map: the pre-annotations lie on pixelmap.png
        poses, pose_source = map_poses(clip, traj.poses, meta)
    else:
        hood = hood_rows_for_clip(video, cal, n, traj.moving, margin_frac=config.hood_margin_frac)
    return poses, pose_source, int(min(cal.height_px - 2, max(hood, 0)))


def _extract_for_clip(clip, manifest: dict, video, traj, config: ElementsConfig, quiet: bool,
                      evidence: SharedEvidence | None, run: dict) -> ElementsResult:
    """The elements of one clip: from the evidence the pixel-map pass shared, or from a pass of its own."""
    cal = clip.load_calibration()
    n = int(manifest["frame_count"])
    poses, run["pose_source"], hood = _clip_poses(clip, traj, video, cal, n, config)
    used = _used_frames(poses[:n], config.frame_step, config.min_move)
    ev = evidence.evidence if evidence is not None else None
    shared = (ev is not None and evidence.config == config.check() and ev.hood_rows == hood
              and ev.used == set(used) and np.array_equal(ev.poses[:n], poses[:n], equal_nan=True))
    run.update(used=len(used), hood=hood, shared=shared)
    if shared:
        res = evidence.result()
    else:
        bar = progress(total=len(used), desc="elements", quiet=quiet, unit="frame")

        # decoded as the pixel-map pass decodes them (the detector's rows, one sequential
        # pass), so the result is the same whether or not the pixel-map pass shared them
        rows = EvidencePass(poses, cal.K, cal.camera_from_ego, hood, config, used).rows(cal.width, cal.height_px)
        wanted = set(used)

        def frames():
            with VideoReader(video, frame_count=n) as v:
                for i, frame in v.iter_bands(rows, 0, n, max(1, int(config.frame_step))):
                    if i in wanted:
                        yield i, frame

        # decode in a background thread (OpenCV releases the GIL): decoding and projection overlap
        pre = Prefetch(frames(), 48)
        try:
            res = extract_elements(iter(pre), poses, cal.K, cal.camera_from_ego, hood, config,
                                   on_frame=lambda i: bar.update(1))
        finally:  # the decoding thread is joined on every way out
            pre.close()
        bar.close()
    run["stats"] = res.stats
    return res


__all__ = ["METHOD_VERSION", "ElementsConfig", "ElementsResult", "EvidencePass", "SharedEvidence", "StageResult", "accumulate",
           "extend_to_map", "extract_elements", "run_stage", "STAGE"]
