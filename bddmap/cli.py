"""The ``bddmap`` command line: parses arguments and delegates to the library.

Each subcommand is a short module in ``bddmap/commands/`` with ``HELP`` (one
line), ``add_arguments(parser)`` and ``run(args) -> int``.  Exit codes: 0 ok,
1 an input error or a rejected clip (one line on stderr naming the file and the
problem), 2 a usage error (argparse).  ``--debug`` shows tracebacks.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from . import __version__
from .core.errors import BddmapError

#: (subcommand, module under bddmap.commands), in the order ``--help`` lists them.
COMMANDS = [
    ("synth", "synth"),
    ("trajectory", "trajectory"),
    ("calibrate", "calibrate"),
    ("build-pixelmap", "build_pixelmap"),
    ("review", "review"),
    ("export", "export"),
    ("import-labelme", "import_labelme"),
    ("build-dataset", "build_dataset"),
    ("make-splits", "make_splits"),
    ("train", "train"),
    ("benchmark", "benchmark"),
]


def _available(only: str | None = None):
    """(name, module) of the commands that can run here; with ``only``, the other commands' modules
    are not imported (``None`` in their place): starting one command costs only its own imports."""
    for name, mod in COMMANDS:
        if only is not None and name != only:
            yield name, None
            continue
        try:
            yield name, importlib.import_module(f"bddmap.commands.{mod}")
        except ModuleNotFoundError as e:
            if e.name != f"bddmap.commands.{mod}":
                raise


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """The CLI parser; ``only``: the command being run, the only one whose module is imported
    and whose options are built (the others are listed by name only)."""
    parser = argparse.ArgumentParser(
        prog="bddmap",
        description="BEV road-map datasets from dashcam clips, and the NeMO map-growing model.",
    )
    parser.add_argument("-V", "--version", action="version", version=f"bddmap {__version__}")
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module in _available(only):
        if module is None:
            sub.add_parser(name)
            continue
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        p.add_argument("--debug", action="store_true", default=argparse.SUPPRESS, help="show tracebacks on errors")
        module.add_arguments(p)
        p.set_defaults(_run=module.run)
    return parser


def _command_of(argv: list[str]) -> str | None:
    """The subcommand named in ``argv`` (the first word that is not an option)."""
    names = {name for name, _ in COMMANDS}
    for a in argv:
        if not a.startswith("-"):
            return a if a in names else None
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(only=_command_of(argv))
    args = parser.parse_args(argv)
    debug = getattr(args, "debug", False)
    try:
        return int(args._run(args) or 0)
    except BddmapError as e:
        if debug:
            raise
        print(f"bddmap {args.command}: error: {one_line(str(e))}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"bddmap {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as e:  # never a traceback without --debug: one line, the file when there is one
        if debug:
            raise
        print(f"bddmap {args.command}: error: {describe_unexpected(e)}", file=sys.stderr)
        return 1


#: the longest error line printed (a message quoting a whole document is cut)
MAX_LINE = 600


def one_line(text: str) -> str:
    """``text`` on one line of at most ``MAX_LINE`` characters."""
    text = " ".join(text.split())
    return text if len(text) <= MAX_LINE else text[: MAX_LINE - 3] + "..."


def describe_unexpected(e: BaseException) -> str:
    """One line for an error that is not a ``BddmapError``: the file system's (with its path), out of
    memory, or a bug (its type and message, and how to see the traceback)."""
    if isinstance(e, OSError):
        where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f)
        return f"{where}: {e.strerror or e}" if where else f"{e.strerror or e}"
    if isinstance(e, MemoryError):
        return (f"out of memory ({e or 'allocation failed'}); a coarser --resolution or a smaller input "
                "needs less")
    text = " ".join(str(e).split())
    return f"internal error: {type(e).__name__}: {text[:300]} (rerun with --debug for the traceback)"


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
