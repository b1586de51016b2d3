"""The synthetic-clip options of the benchmark scripts (``scripts/``), defined once.

``add_synth_options(parser, ...)`` adds ``--size WxH`` and ``--duration S`` and, when
a script asks for them, ``--seed N`` (the first clip's seed), ``--clips N`` and
``--scenario``, with the checks of ``bddmap synth``'s own options.  ``synth_config``
and ``synth_argv`` turn the parsed options into a ``SynthConfig`` or a
``bddmap synth`` command line.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from ..core import validate as V
from . import generate, is_current
from .config import SCENARIOS, SynthConfig


def add_synth_options(p: argparse.ArgumentParser, *, size: str = "640x360", duration: float = 20.0,
                      seed: int | None = None, clips: int | None = None, scenario: str | None = None) -> None:
    """``--size`` and ``--duration`` with these defaults; ``--seed``, ``--clips`` and ``--scenario``
    only when their default is given.  ``args.size`` is a (width, height) tuple."""
    p.add_argument("--size", type=V.size_wxh, default=V.size_wxh(size), metavar="WxH", help=f"frame size (default {size})")
    p.add_argument("--duration", type=V.duration, default=duration, metavar="S",
                   help=f"clip length in seconds (default {duration:g})")
    if seed is not None:
        p.add_argument("--seed", type=V.seed, default=seed, metavar="N",
                       help=f"seed of the first clip, the others follow (default {seed})")
    if clips is not None:
        p.add_argument("--clips", type=V.positive_int, default=clips, metavar="N", help=f"number of clips (default {clips})")
    if scenario is not None:
        p.add_argument("--scenario", choices=SCENARIOS, default=scenario, help=f"road layout (default {scenario})")


def size_text(size: tuple[int, int]) -> str:
    """``WxH`` of a (width, height) tuple, as ``--size`` takes it."""
    return f"{size[0]}x{size[1]}"


def synth_config(args: argparse.Namespace, seed: int, scenario: str, **fields) -> SynthConfig:
    """The ``SynthConfig`` of a clip of ``args.size`` and ``args.duration`` (other fields: ``fields``)."""
    return SynthConfig(seed=seed, duration=args.duration, width=args.size[0], height=args.size[1], scenario=scenario,
                       **fields)


def cached_clip(cache: Path, seed: int, scenario: str, args: argparse.Namespace, **fields) -> dict:
    """One synthetic clip of ``args.size`` and ``args.duration`` (other ``SynthConfig`` fields: ``fields``)
    under ``cache`` (generated once, then reused): its ``video``, ``info``, ``camera``, ``poses``,
    ``synth`` paths and ``clip_id``."""
    extra = "".join(f"-{k}{v:g}" if isinstance(v, float) else f"-{k}{v}" for k, v in sorted(fields.items()))
    d = Path(cache) / f"s{seed}-{scenario}-{args.size[0]}x{args.size[1]}-{args.duration:g}s{extra}"
    done = d / "done.json"
    if done.is_file():
        rec = json.loads(done.read_text())
        if "poses" in rec and "synth" in rec and is_current(rec["synth"]):  # else encoded otherwise: made again
            return rec
    if d.exists():
        shutil.rmtree(d)
    r = generate(d, synth_config(args, seed, scenario, **fields), overwrite=True)
    rec = {"video": str(r.video), "info": str(r.info), "camera": str(r.camera), "poses": str(r.poses),
           "synth": str(r.synth), "clip_id": r.clip_id}
    done.write_text(json.dumps(rec))
    return rec


def synth_argv(args: argparse.Namespace, out, seed: int, scenario: str | None = None, *extra) -> list[str]:
    """The ``bddmap synth`` arguments (without ``bddmap``) of one clip of ``args.size`` and
    ``args.duration`` into ``out``, quiet; ``extra``: more ``bddmap synth`` options."""
    argv = ["synth", str(out), "--seed", str(seed), "--duration", str(args.duration), "--size", size_text(args.size)]
    if scenario is not None:
        argv += ["--scenario", scenario]
    return argv + [*map(str, extra), "--quiet"]


__all__ = ["add_synth_options", "cached_clip", "size_text", "synth_argv", "synth_config"]
