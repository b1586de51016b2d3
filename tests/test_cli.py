import os
import subprocess
import sys

import pytest
from conftest import copy_clip_dir

from bddmap import __version__
from bddmap.cli import COMMANDS, main
from bddmap.core.errors import BddmapError


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "synth" in out


@pytest.mark.parametrize("flag", ["--version", "-V"])
def test_version(capsys, flag):
    with pytest.raises(SystemExit) as e:
        main([flag])
    assert e.value.code == 0 and capsys.readouterr().out.strip() == f"bddmap {__version__}"


def test_installed_version_is_the_package_version():
    """pyproject.toml reads the version from bddmap/__init__.py: the installed metadata says the same."""
    from importlib.metadata import version

    assert version("bddmap") == __version__
    r = subprocess.run([sys.executable, "-m", "bddmap.cli", "-V"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0 and r.stdout.strip() == f"bddmap {__version__}"


def test_usage_error_exits_2(capsys):
    with pytest.raises(SystemExit) as e:
        main(["no-such-command"])
    assert e.value.code == 2
    with pytest.raises(SystemExit) as e:
        main([])
    assert e.value.code == 2


def test_console_script_runs():
    r = subprocess.run([sys.executable, "-m", "bddmap", "--help"], capture_output=True, text=True)
    assert r.returncode == 0
    # every registered command that exists has a one-line help
    listed = [name for name, _ in COMMANDS if f"    {name}" in r.stdout]
    assert "synth" in listed


@pytest.mark.parametrize("argv", [
    ["build-pixelmap", "v.mov", "--resolution", "0.0001"],
    ["build-pixelmap", "v.mov", "--resolution", "1000"],
    ["export", "c", "--format", "masks", "--out", "o", "--scene-resolution", "0.0001"],
    ["build-dataset", "v", "i", "--out", "d", "--val-fraction", "nan"],
    ["build-dataset", "v", "i", "--out", "d", "--val-fraction", "2"],
    ["build-dataset", "v", "i", "--out", "d", "--val-fraction", "-1"],
    ["calibrate", "v.mov", "--height", "1e300"],
    ["calibrate", "v.mov", "--lane-width", "0.01"],
    ["calibrate", "v.mov", "--focal", "1e9"],
])
def test_absurd_option_values_are_usage_errors(argv, capsys):
    """Values that would allocate terabytes, or split nonsense, stop at the command line (exit 2)."""
    with pytest.raises(SystemExit) as e:
        main(argv)
    err = capsys.readouterr().err
    assert e.value.code == 2 and "Traceback" not in err and argv[-2] in err


@pytest.mark.parametrize("argv", [["build-pixelmap", "v.mov", "--no-gps", "--refine"],
                                  ["build-dataset", "v", "--no-gps", "--out", "d", "--refine"]])
def test_refine_without_gps_is_a_usage_error(argv, tmp_path, capsys, monkeypatch):
    """--refine fuses the GPS with the camera's motion: without GPS there is nothing to fuse (exit 2,
    before any file is read or written)."""
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "--refine" in err and "needs the GPS" in err and "Traceback" not in err
    assert not any(tmp_path.iterdir())


def test_errors_outside_bddmap_are_one_line(tmp_path, capsys):
    """A file system error is one line naming the path (no traceback); so is a JSON nested beyond
    Python's recursion limit."""
    from bddmap.cli import describe_unexpected
    from bddmap.core.io import read_json

    msg = describe_unexpected(PermissionError(13, "Permission denied", str(tmp_path / "x.json")))
    assert msg == f"{tmp_path / 'x.json'}: Permission denied"
    assert "out of memory" in describe_unexpected(MemoryError("Unable to allocate 53.1 GiB"))
    # a real one: a dataset --out that is a file
    afile = tmp_path / "afile"
    afile.write_text("x")
    (tmp_path / "v").mkdir()
    (tmp_path / "v" / "a.mov").write_bytes(b"")
    assert main(["build-dataset", str(tmp_path / "v"), str(tmp_path), "--out", str(afile), "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "Traceback" not in err and str(afile) in err
    deep = tmp_path / "deep.json"
    deep.write_text("[" * 100000 + "]" * 100000)
    with pytest.raises(Exception, match="nested too deeply"):
        read_json(deep)


def _review_cli(clip, **env):
    e = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    e.update(env)
    return subprocess.run([sys.executable, "-m", "bddmap.cli", "review", str(clip)], env=e, capture_output=True,
                          text=True, timeout=120)


@pytest.mark.gui
@pytest.mark.parametrize("platform", ["xcb", "no-such-platform"])
def test_review_platform_that_cannot_load_is_one_line_not_an_abort(tmp_path, reviewed_clip_dir, platform):
    """xcb without a display (or without its libraries), or an unknown platform: Qt would abort the
    process (exit 134); the review checks in a child process first and ends in one line."""
    pytest.importorskip("labelme")
    from annotation_tool.app import check_platform  # PyQt5: imported by this test only

    clip = copy_clip_dir(reviewed_clip_dir[0], tmp_path / "clip")
    with pytest.raises(BddmapError, match=f"Qt platform plugin '{platform}'"):
        check_platform({k: v for k, v in os.environ.items() if k != "DISPLAY"} | {"QT_QPA_PLATFORM": platform})
    r = _review_cli(clip, QT_QPA_PLATFORM=platform)
    assert r.returncode == 1, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("bddmap review: error: the Qt platform plugin"), r.stderr
    assert "--prepare-only" in lines[0]
    if platform == "xcb" and "cannot load" in lines[0]:  # this machine lacks the xcb libraries
        assert "scripts/ci_system_deps.sh --desktop" in lines[0] and ".so" in lines[0]
    assert not (clip / "annotation.json").exists()
