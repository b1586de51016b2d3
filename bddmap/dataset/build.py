"""Many clips through the pipeline: pairing, a process pool, resume, splits, statistics.

``build_dataset(videos_dir, info_dir, out)`` pairs every video with its info JSON
by the BDD id convention (``<rideID[:8]>-<filename[:8]>``: the video's stem and
the info file's stem), runs ``pipeline.process_clip`` per clip in a pool of
worker processes, and keeps a dataset folder::

    DATASET/clips/<id>/...          one clip folder per clip (bddmap.core.clipdir.ClipDir)
    DATASET/index.json              one row per clip: status, rejection reason, counts
    DATASET/summary.md              accepted / rejected by reason ("446 of 1000")
    DATASET/splits.json             train / val by scene, and the T/D training-clip index
    DATASET/stats.json, stats_*.png element counts and lengths per class; BDD attributes

Resume: every stage skips itself when its output is up to date, and the index
is rewritten atomically after each clip, so killing the batch at any moment and
rerunning gives the same dataset as an uninterrupted run.  One bad clip never
stops the batch: an input error or a crash of its worker is recorded as that
clip's status ("failed") and the batch goes on.

Executors: ``LocalExecutor`` (a process pool on this machine, the default) and
``bddmap.dataset.ray_executor.RayExecutor`` (Ray, the optional extra ``bddmap[ray]``: a
local Ray instance or a cluster).  Both have ``map_unordered(fn, items)``
yielding ``(item, fn(*item))`` as the tasks finish, and both turn a task whose
worker died into a ``failed_row(item, "worker_died", ...)``.
"""

from __future__ import annotations

import concurrent.futures as cf
import ctypes
import multiprocessing as mp
import os
import signal
import sys
import time
import traceback
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import shapely

from ..core.annotation import CLASSES, load_annotation
from ..core.datasetdir import INDEX_FORMAT, DatasetDir, scene_split, training_clips
from ..core.errors import BddmapError, InputError
from ..core.io import read_json, write_bytes, write_json
from ..core.progress import progress
from ..pipeline import PipelineConfig, process_clip

VIDEO_EXTS = (".mov", ".mp4", ".avi")


# --------------------------------------------------------------------------- pairing
@dataclass(frozen=True)
class Pair:
    clip_id: str
    video: Path
    info: Path | None


def pair_clips(videos_dir, info_dir=None) -> list[Pair]:
    """Videos (recursively) paired with ``INFO_DIR/**/<id>.json``, sorted by id (no ``info_dir``:
    videos alone, for clips without GPS)."""
    videos_dir = Path(videos_dir)
    for d, what in ((videos_dir, "videos folder"), (info_dir, "info folder")):
        if d is not None and not Path(d).is_dir():
            raise InputError(f"{what} not found", d)
    infos = {p.stem: p for p in sorted(Path(info_dir).rglob("*.json"))} if info_dir is not None else {}
    pairs = {}
    for v in sorted(videos_dir.rglob("*")):
        if v.suffix.lower() in VIDEO_EXTS and v.is_file() and not v.name.startswith("."):
            if v.stem in pairs:
                raise InputError(f"two videos with the id {v.stem}: {pairs[v.stem].video} and {v}", videos_dir)
            pairs[v.stem] = Pair(v.stem, v, infos.get(v.stem))
    return [pairs[k] for k in sorted(pairs)]


# --------------------------------------------------------------------------- one clip (in a worker)
def _element_counts(clip) -> dict:
    for name in ("annotation", "elements"):
        if clip.exists(name):
            try:
                els = read_json(clip.path(name)).get("elements", [])
            except InputError:
                return {}
            counts = {}
            for e in els:
                counts[e["class"]] = counts.get(e["class"], 0) + 1
            return counts
    return {}


def run_one(pair: Pair, out: Path, config: PipelineConfig, force: bool) -> dict:
    """Process one clip; never raises (the row says what happened)."""
    t0 = time.perf_counter()
    row = {"clip_id": pair.clip_id, "video": str(pair.video), "info": str(pair.info) if pair.info else None,
           "status": "failed", "reason": None, "message": None}
    clip_dir = DatasetDir(out).clip(pair.clip_id).root
    try:
        if pair.info is None and not config.no_gps:
            row.update(status="rejected", reason="no_info", message="no info JSON with this id in the info folder")
            return row
        info = None if config.no_gps else pair.info
        res = process_clip(pair.video, info=info, clip_dir=clip_dir, config=config, force=force, quiet=True)
        row.update(status=res.status, reason=res.reason, message=res.message, stages=res.stages)
        if res.pixelmap:
            row["frames"] = res.pixelmap.get("frames_written")
            row["pixelmap_px"] = [res.pixelmap["width"], res.pixelmap["height"]]
        row["elements"] = _element_counts(res.clip)
    except BddmapError as e:
        row.update(status="failed", reason=e.reason or "input_error", message=str(e))
    except Exception as e:  # a bug must not stop the batch; the row carries it
        row.update(status="failed", reason="internal_error", message=f"{type(e).__name__}: {e}",
                   traceback=traceback.format_exc(limit=5))
    finally:
        row["seconds"] = round(time.perf_counter() - t0, 3)
    return row


def die_with_parent() -> None:
    """Linux: this process gets SIGTERM when the process that started it dies (killed with SIGKILL
    or SIGTERM, it cannot shut its pool down), so no worker outlives ``build-dataset``; elsewhere nothing."""
    if not sys.platform.startswith("linux"):
        return
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):  # no prctl: the pool's own shutdown is all there is
        return
    parent = mp.parent_process()
    if parent is not None and os.getppid() != parent.pid:  # it died before the signal was asked for
        os._exit(1)


#: prctl's option for the signal a process gets when its parent dies (linux/prctl.h)
PR_SET_PDEATHSIG = 1


def worker_init():
    """One thread per worker for the numeric libraries: the pool provides the parallelism (every executor's
    workers run this first); a local worker also dies with its parent (``die_with_parent``)."""
    if mp.parent_process() is not None:
        die_with_parent()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("BDDMAP_THREADS", "1")  # each clip in one thread (bddmap.core.video.threads_per_clip)
    cv2.setNumThreads(1)


# --------------------------------------------------------------------------- executors
class LocalExecutor:
    """A process pool on this machine (``workers`` processes, spawn start method)."""

    def __init__(self, workers: int):
        self.workers = max(1, int(workers))

    def map_unordered(self, fn, items):
        """Yield (item, fn(*item)) as they finish.  A worker that dies (killed, out of
        memory) breaks the pool: the unfinished items go to a new pool, and an item
        that was unfinished at two breaks runs alone, so only the culprit fails."""
        if self.workers == 1:
            for it in items:
                yield it, fn(*it)
            return
        ctx = mp.get_context("spawn")
        pending = list(items)
        breaks: dict[int, int] = {}
        while pending:
            alone = [it for it in pending if breaks.get(id(it), 0) >= 2]
            for it in alone:
                yield it, _run_isolated(fn, it)
            pending = [it for it in pending if breaks.get(id(it), 0) < 2]
            if not pending:
                break
            unfinished = []
            with cf.ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=worker_init) as pool:
                futs = {pool.submit(fn, *it): it for it in pending}
                for f in cf.as_completed(futs):
                    it = futs[f]
                    try:
                        res = f.result()
                    except cf.process.BrokenProcessPool:
                        breaks[id(it)] = breaks.get(id(it), 0) + 1
                        unfinished.append(it)
                        continue
                    yield it, res
            pending = unfinished


def failed_row(item, reason: str, message: str) -> dict:
    """The index row of a clip whose task never returned one (its worker died): every
    executor reports such a clip with this row, so the batch goes on."""
    pair = item[0]
    return {"clip_id": pair.clip_id, "video": str(pair.video), "info": str(pair.info) if pair.info else None,
            "status": "failed", "reason": reason, "message": message}


def _run_isolated(fn, it):
    ctx = mp.get_context("spawn")
    with cf.ProcessPoolExecutor(1, mp_context=ctx, initializer=worker_init) as pool:
        try:
            return pool.submit(fn, *it).result()
        except cf.process.BrokenProcessPool:
            return failed_row(it, "worker_died", "the worker process died (killed or out of memory)")


# --------------------------------------------------------------------------- splits (scene_split: core.datasetdir)
def previous_split(ds: DatasetDir) -> dict | None:
    """The train/val lists of the dataset's existing ``splits.json`` (None when there is none; a damaged
    one is an :class:`InputError`: it is never silently replaced).  Stricter than ``DatasetDir.load_splits``
    (the format must be named) and its messages say how to go on (``--resplit``)."""
    if not ds.splits_exist():
        return None
    path = ds.splits_path
    d = read_json(path)
    if not (isinstance(d, dict) and d.get("format") == "bddmap.splits" and isinstance(d.get("train"), list)
            and isinstance(d.get("val"), list) and all(isinstance(c, str) for c in d["train"] + d["val"])):
        raise InputError("not a bddmap splits file (delete it or pass --resplit to split anew)", path)
    retired = d.get("retired") or {}
    if not (isinstance(retired, dict) and all(isinstance(retired.get(k, []), list) for k in ("train", "val"))
            and all(isinstance(c, str) for k in ("train", "val") for c in retired.get(k, []))):
        raise InputError("not a bddmap splits file: 'retired' must hold train / val lists of clip ids "
                         "(delete it or pass --resplit to split anew)", path)
    return {"train": d["train"], "val": d["val"],
            "retired": {"train": list(retired.get("train", [])), "val": list(retired.get("val", []))}}


def _previous_rows(path: Path) -> dict[str, dict]:
    """The rows of an existing ``index.json`` by clip id (empty when there is none or it is unreadable:
    it is this command's own output and only tells which clips an earlier run built)."""
    try:
        d = read_json(path)
        return {r["clip_id"]: r for r in d["clips"] if isinstance(r, dict) and isinstance(r.get("clip_id"), str)}
    except (InputError, KeyError, TypeError):
        return {}


# --------------------------------------------------------------------------- statistics
def element_stats(out, clip_ids: list[str]) -> dict:
    """Counts and lengths (m) of elements per class over the accepted clips of dataset folder ``out``:
    ``counts``, ``length_m`` (total, median) and ``lengths_m`` (every element's, 0.1 m, sorted); a
    ped_crossing's length is its perimeter."""
    ds = DatasetDir(out)
    counts = {c: 0 for c in CLASSES}
    lengths = {c: [] for c in CLASSES}
    for cid in clip_ids:
        clip = ds.clip(cid)
        path = clip.path("annotation") if clip.exists("annotation") else clip.path("elements")
        if not path.is_file():
            continue
        ann = load_annotation(path)
        for e in ann.elements:
            counts[e.cls] += 1
            g = e.geometry
            lengths[e.cls].append(float(shapely.length(g.exterior if e.cls == "ped_crossing" else g)))
    return {
        "counts": counts,
        "length_m": {c: {"total": round(float(np.sum(v)), 1), "median": round(float(np.median(v)), 2) if v else None}
                     for c, v in lengths.items()},
        "lengths_m": {c: sorted(round(x, 1) for x in v) for c, v in lengths.items()},  # each element's (histogram)
    }


def read_attributes(path) -> dict[str, dict]:
    """BDD100K attribute labels (a list of {name, attributes: {weather, scene, timeofday}},
    the detection/label JSON) -> {video id: attributes}; image names ``<id>.jpg`` map to ``<id>``."""
    d = read_json(path, what="BDD100K labels file")
    if not isinstance(d, list):
        raise InputError("BDD100K labels file must be a JSON list of frames", path)
    out = {}
    for item in d:
        if isinstance(item, dict) and "name" in item and isinstance(item.get("attributes"), dict):
            out[Path(str(item["name"])).stem] = item["attributes"]
    return out


# --------------------------------------------------------------------------- the batch
#: the first line of summary.md (how a rerun knows the file is its own)
SUMMARY_TITLE = "# Dataset summary"


def _is_own(ds: DatasetDir, name: str) -> bool:
    """Whether the top-level file ``name`` of the dataset folder is one build-dataset wrote."""
    path = ds.path(name)
    try:
        if name == "summary.md":
            return path.read_text(encoding="utf-8", errors="replace").startswith(SUMMARY_TITLE)
        if name.endswith(".json"):
            d = read_json(path)
            return isinstance(d, dict) and (d.get("format") == INDEX_FORMAT if name == "index.json" else "elements" in d)
    except (OSError, InputError):
        return False
    return False


def check_own_files(ds: DatasetDir) -> None:
    """Refuse an ``--out`` folder holding a file with one of build-dataset's names that it did not
    write (a user's ``summary.md`` ...): it would be replaced.  The charts (``stats_*.png``) count
    as ours only in a folder whose ``index.json`` is ours."""
    if not ds.root.is_dir():
        return
    foreign = [ds.path(n) for n in ("index.json", "summary.md", "stats.json") if ds.path(n).exists() and not _is_own(ds, n)]
    if not foreign and not ds.index_path.is_file():  # the charts are ours only beside our index.json
        foreign = sorted(ds.root.glob("stats_*.png"))
    if foreign:
        raise InputError("this file was not written by bddmap build-dataset and would be replaced; "
                         "move it away or choose another --out", foreign[0])


def summary_markdown(rows: list[dict]) -> str:
    n = len(rows)
    acc = [r for r in rows if r["status"] == "accepted"]
    lines = [SUMMARY_TITLE, "", f"**{len(acc)} of {n} clips accepted**", "",
             "| status | reason | clips |", "|---|---|---|"]
    by = {}
    for r in rows:
        if r["status"] != "accepted":
            by[(r["status"], r.get("reason") or "-")] = by.get((r["status"], r.get("reason") or "-"), 0) + 1
    lines.append(f"| accepted | - | {len(acc)} |")
    for (s, reason), k in sorted(by.items(), key=lambda kv: -kv[1]):
        lines.append(f"| {s} | {reason} | {k} |")
    return "\n".join(lines) + "\n"


def _pairs_to_build(videos_dir, info_dir, limit: int | None) -> list[Pair]:
    pairs = pair_clips(videos_dir, info_dir)
    if limit is not None:
        pairs = pairs[: int(limit)]
    if not pairs:
        raise InputError("no videos (*.mov, *.mp4, *.avi) found", videos_dir)
    return pairs


def _run_clips(ds: DatasetDir, pairs: list[Pair], config: PipelineConfig, force: bool, quiet: bool,
               executor) -> dict[str, dict]:
    """Every pair through the pipeline on ``executor``, ``index.json`` rewritten after each clip; then the
    rows of clips an earlier run built that this one did not look at (``--limit``, a video moved away):
    they stay in the dataset while their folder does.  Returns the rows by clip id."""
    earlier = _previous_rows(ds.index_path)
    rows: dict[str, dict] = {}
    bar = progress(total=len(pairs), desc="clips", quiet=quiet, unit="clip")
    for (pair, *_), row in executor.map_unordered(run_one, [(p, ds.root, config, force) for p in pairs]):
        rows[pair.clip_id] = row
        ds.save_index([rows[k] for k in sorted(rows)])
        bar.update(1)
        bar.set_postfix_str(f"{sum(r['status'] == 'accepted' for r in rows.values())} accepted")
    bar.close()
    for cid, row in earlier.items():
        if cid not in rows and ds.clip(cid).exists("clip"):
            rows[cid] = row
    ds.save_index([rows[k] for k in sorted(rows)])
    return rows


def _write_splits(ds: DatasetDir, accepted: list[str], previous: dict | None, val_fraction: float,
                  T: int, D: int, sample_hz: float) -> dict:
    """``splits.json``: the scene split (keeping ``previous``), the earlier scenes not accepted now
    (``retired``: they keep their side for when they come back) and the training-clip index."""
    split = scene_split(accepted, val_fraction, previous=previous)
    retired = {}
    if previous is not None:
        now = set(accepted)
        for side in ("train", "val"):
            retired[side] = sorted((set(previous[side]) | set(previous["retired"][side])) - now)
    fcount, fps = {}, {}
    for cid in split["train"]:
        m = read_json(ds.clip(cid).path("clip"))
        fcount[cid], fps[cid] = int(m["frame_count"]), float(m["fps"])
    ds.save_splits({"val_fraction": val_fraction, "train": split["train"], "val": split["val"],
                    **({"retired": retired} if any(retired.values()) else {}),
                    "training_clips": {"T": T, "D": D, "sample_hz": sample_hz,
                                       "clips": training_clips(fcount, fps, T, D, sample_hz)}})
    return split


def _write_stats(ds: DatasetDir, accepted: list[str], attrs: dict[str, dict]) -> None:
    """``stats.json`` and its charts: elements per class, their lengths, and the BDD attributes when given."""
    from . import charts  # matplotlib: imported only when drawing (keeps `bddmap --help` light)

    stats = {"elements": element_stats(ds.root, accepted)}
    if attrs:
        for key in ("weather", "timeofday", "scene"):
            c = {}
            for cid in accepted:
                v = attrs.get(cid, {}).get(key, "undefined")
                c[v] = c.get(v, 0) + 1
            stats[key] = c
            charts.bar_chart(ds.path(f"stats_{key}.png"), f"accepted clips by {key}", c, "clips")
    charts.bar_chart(ds.path("stats_elements.png"), "elements per class", stats["elements"]["counts"], "elements",
                     colors=charts.CLASS_RGB)
    charts.length_histogram(ds.path("stats_lengths.png"), stats["elements"]["lengths_m"])
    write_json(ds.path("stats.json"), stats)


def build_dataset(videos_dir, info_dir, out, workers: int | None = None, limit: int | None = None,
                  config: PipelineConfig = PipelineConfig(), force: bool = False, quiet: bool = False,
                  attributes=None, val_fraction: float = 46 / 446, T: int = 4, D: int = 4,
                  sample_hz: float = 2.5, executor=None, resplit: bool = False) -> dict:
    """Build (or resume, or grow) a dataset folder; returns the index dict.

    An existing ``splits.json`` is kept: its scenes stay on their side and only new
    accepted scenes are split (``scene_split(previous=...)``); ``resplit`` splits
    every scene anew.  Clips an earlier run built and this one does not process
    (``limit``, a video no longer in ``videos_dir``) keep their ``index.json`` row and
    their side while their clip folder exists; scenes of the earlier split not
    accepted now are listed under ``retired`` and return to their side if accepted
    again."""
    ds = DatasetDir(out)
    if ds.root.exists() and not ds.root.is_dir():
        raise InputError("--out must be a dataset folder, found a file", ds.root)
    check_own_files(ds)
    if not (0.0 <= val_fraction < 1.0):
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    pairs = _pairs_to_build(videos_dir, info_dir, limit)
    attrs = read_attributes(attributes) if attributes else {}
    previous = None if resplit else previous_split(ds)  # checked before any clip is processed
    created = not ds.root.exists()
    ds.root.mkdir(parents=True, exist_ok=True)
    executor = executor or LocalExecutor(workers or os.cpu_count() or 1)
    t0 = time.perf_counter()
    try:
        rows = _run_clips(ds, pairs, config, force, quiet, executor)
    except BaseException:  # e.g. no Ray cluster to join: the folder this call made goes again if empty
        if created and not any(ds.root.iterdir()):
            ds.root.rmdir()
        raise
    all_rows = [rows[k] for k in sorted(rows)]
    accepted = [r["clip_id"] for r in all_rows if r["status"] == "accepted"]
    split = _write_splits(ds, accepted, previous, val_fraction, T, D, sample_hz)
    _write_stats(ds, accepted, attrs)
    summary = summary_markdown(all_rows)
    write_bytes(ds.path("summary.md"), summary.encode())
    return {"rows": all_rows, "accepted": accepted, "split": split, "seconds": time.perf_counter() - t0,
            "summary": summary}
