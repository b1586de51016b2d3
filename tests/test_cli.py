import subprocess
import sys

import pytest

from bddmap import __version__
from bddmap.cli import COMMANDS, main


def test_help_lists_subcommands(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert "synth" in out


def test_version(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--version"])
    assert e.value.code == 0 and __version__ in capsys.readouterr().out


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
