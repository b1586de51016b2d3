"""``--focal auto``: the focal length from the lane's width (lateral scale) and the GPS speed (longitudinal)."""

import json

import pytest

from bddmap.calibration.config import CalibrationConfig
from bddmap.calibration.stage import calibrate
from bddmap.cli import main
from bddmap.core.errors import InputError

CLIP = dict(seed=4, scenario="straight", duration=12.0, width=640, height=360, vehicles=0, focal_px=450.0)  # 900 px at 1280


@pytest.fixture(scope="module")
def src(synth_clip):
    return synth_clip(**CLIP)


def test_focal_auto_finds_a_longer_lens(src, tmp_path, capsys):
    """Rendered at 900 px (at 1280 width), calibrated from the default 700 px: with the camera height known,
    the estimate is within 5 %; the record says how it got there."""
    cam = json.loads(src.camera.read_text())
    out = tmp_path / "clip"
    args = ["calibrate", str(src.video), "--info", str(src.info), "--out", str(out), "--quiet"]
    assert main(args + ["--height", f"{cam['camera_height']:.4f}"]) == 0  # at 700 px: the road runs too slow
    warn = capsys.readouterr().err
    assert "focal length" in warn  # the scale check's warning names the focal length as a cause
    assert main(args + ["--height", f"{cam['camera_height']:.4f}", "--focal", "auto"]) == 0
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["method"]["focal_source"] == "auto"
    fa = cal["method"]["focal_auto"]
    assert fa["estimated"] and not fa["clamped"] and fa["rounds"][0]["focal_px"] == pytest.approx(350.0)
    assert fa["rounds"][0]["ratio"] > 1.15  # 900 / 700 = 1.29 off at the start
    assert cal["focal"] == pytest.approx(cam["focal"], rel=0.05)
    assert abs(cal["quality"]["gps_to_visual_speed"]["median"] - 1.0) < 0.05  # and the scale check now agrees
    assert "warning" not in capsys.readouterr().err


def test_focal_auto_without_a_verdict_keeps_the_default(src):
    """No GPS trajectory, no scale check: the default focal length, and why."""
    cal = calibrate(src.video, config=CalibrationConfig(focal_auto=True))
    assert cal.method["focal_source"] == "default_700_at_1280"
    assert cal.method["focal_auto"]["estimated"] is False and "GPS" in cal.method["focal_auto"]["why"]
    assert cal.focal == pytest.approx(350.0)


def test_focal_is_a_number_or_auto(src, capsys):
    with pytest.raises(SystemExit) as e:
        main(["calibrate", str(src.video), "--focal", "wide"])
    assert e.value.code == 2 and "--focal" in capsys.readouterr().err
    assert main(["build-pixelmap", str(src.video), "--no-gps", "--focal", "auto"]) == 2  # nothing to estimate it from
    assert "needs the GPS" in capsys.readouterr().err
    with pytest.raises(InputError):
        CalibrationConfig(focal=700.0, focal_auto=True).check()
