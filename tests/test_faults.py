"""Bad input and faults (issue 27): each way bddmap once lost, misplaced or misreported data,
reproduced on a real clip folder; a full disk on a small tmpfs where this machine lets us mount one."""

import contextlib
import json
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from bddmap.cli import main
from bddmap.core.clipdir import ClipDir
from bddmap.core.errors import InputError, RejectedClip
from bddmap.trajectory.config import TrajectoryConfig
from bddmap.trajectory.stage import run_stage as run_trajectory

from conftest import write_test_video

CLIP = dict(seed=21, scenario="straight", duration=11.0, width=256, height=144, vehicles=0)
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def clip_src(synth_clip):
    return synth_clip(**CLIP)


@pytest.fixture(scope="module")
def built(clip_src, tmp_path_factory):
    """An accepted clip folder of the synthetic clip (read-only for the tests: copy it to change it)."""
    clip = tmp_path_factory.mktemp("built") / "clip"
    assert main(["build-pixelmap", str(clip_src.video), "--info", str(clip_src.info), "--out", str(clip),
                 "--quiet"]) == 0
    return clip


def _copy_clip(src: Path, dst: Path) -> Path:
    """A clip folder elsewhere: clip.json's source paths are made absolute so the copy still finds them."""
    shutil.copytree(src, dst)
    m = json.loads((dst / "clip.json").read_text())
    m["video"], m["info"] = str((src / m["video"]).resolve()), str((src / m["info"]).resolve())
    (dst / "clip.json").write_text(json.dumps(m))
    return dst


def _cli(*args, timeout=300):
    """The CLI in a child process (its exit code is what a user sees, an abort included)."""
    return subprocess.run([sys.executable, "-m", "bddmap", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


@contextlib.contextmanager
def tmpfs(path: Path, size: str):
    """A small tmpfs at ``path`` (a full disk made to order); skips where mounting is not allowed."""
    path.mkdir(parents=True, exist_ok=True)
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                       capture_output=True, text=True)
    if p.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root in a mount namespace): {p.stderr.strip()[:120]}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], capture_output=True)


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())


# ----------------------------------------------------------------------------------------- 1
@pytest.mark.parametrize("name", ["...mov", "..mov", ".hidden.mov"])
def test_a_video_name_that_is_no_clip_id_writes_nothing(clip_src, tmp_path, capsys, name):
    top = tmp_path / "T"
    (top / "videos").mkdir(parents=True)
    video = top / "videos" / name
    shutil.copy(clip_src.video, video)
    info = shutil.copy(clip_src.info, top / "info.json")
    (top / "calibration.json").write_text('{"mine": true}')  # a user's file where the clip id '..' points
    before = {p: p.read_bytes() for p in top.rglob("*") if p.is_file()}
    assert main(["build-pixelmap", str(video), "--info", str(info), "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot be a clip id" in err[0] and "rename the video" in err[0] and name in err[0]
    assert {p: p.read_bytes() for p in top.rglob("*") if p.is_file()} == before


def test_clip_folder_names_stay_inside_the_folder(tmp_path):
    clip = ClipDir(tmp_path)
    assert clip.path("calibration") == tmp_path / "calibration.json"
    for bad in ("../x.json", "/etc/passwd", "reports/../../x"):
        with pytest.raises(ValueError):
            clip.path(bad)


# ----------------------------------------------------------------------------------------- 2, 3
def test_disk_full_during_build_pixelmap_names_the_file_and_leaves_no_partial_file(clip_src, tmp_path):
    with tmpfs(tmp_path / "small", "600k") as disk:
        p = _cli("build-pixelmap", clip_src.video, "--info", clip_src.info, "--out", disk / "clip", "--quiet")
        left = _files(disk)
    assert p.returncode == 1, p.stderr[-500:]  # one line, never Qt's or C++'s abort (134)
    err = p.stderr.strip().splitlines()
    assert len(err) == 1 and "No space left on device" in err[0] and str(disk / "clip") in err[0]
    assert not [f for f in left if ".tmp" in f]  # no temporary file
    # the stages that finished keep their complete outputs (a rerun resumes there); the one that
    # failed left nothing of its own
    assert not {"clip/pixelmap.json", "clip/pixelmap.png", "clip/pixelmap_source.png", "clip/elements.json"} & set(left)


def test_disk_full_during_a_labelme_export_leaves_nothing_that_blocks_the_rerun(built, tmp_path):
    with tmpfs(tmp_path / "small", "2m") as disk:
        ballast = disk / "ballast"
        ballast.write_bytes(b"\0" * (1400 << 10))  # ~600 kB left: labelme.json fits, pixelmap.png does not
        out = disk / "out"
        p = _cli("export", built, "--format", "labelme", "--out", out)
        assert p.returncode == 1
        err = [line for line in p.stderr.strip().splitlines() if "error" in line]
        assert len(err) == 1 and "No space left on device" in err[0] and "pixelmap.png" in err[0]
        assert _files(out) == []  # not labelme.json without its image
        ballast.unlink()
        p = _cli("export", built, "--format", "labelme", "--out", out)  # space again: the rerun works
        assert p.returncode == 0, p.stderr
        cid = json.loads((built / "clip.json").read_text())["clip_id"]
        assert _files(out) == [f"{cid}/labelme.json", f"{cid}/pixelmap.png"]


def _sigint_default():
    """In the child: Ctrl-C as a terminal delivers it.  A test run started in the background by a
    shell without job control ignores SIGINT, the child inherits that, and Python then installs no
    KeyboardInterrupt handler: the signal would be ignored and the pass always finish."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_a_native_thread_is_joined_when_the_pixel_map_pass_is_interrupted(clip_src, tmp_path):
    """Ctrl-C in the middle of the pixel-map pass: exit 130 and the interrupted line, no abort."""
    for attempt in range(3):
        out = tmp_path / f"clip{attempt}"
        proc = subprocess.Popen([sys.executable, "-m", "bddmap", "build-pixelmap", str(clip_src.video), "--info",
                                 str(clip_src.info), "--out", str(out), "--quiet"], cwd=ROOT,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                preexec_fn=_sigint_default)
        t0 = time.time()
        while not (out / "calibration.json").is_file() and proc.poll() is None and time.time() - t0 < 120:
            time.sleep(0.01)
        time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode in (0, 130), err[-500:]  # 0: it finished before the signal came
        assert "terminate called" not in err and "Traceback" not in err
        if proc.returncode == 130:
            assert err.strip().splitlines()[-1].endswith("interrupted")
            return
    pytest.fail("the pass always finished before the interrupt; nothing was tested")


# ----------------------------------------------------------------------------------------- 5, 6
def test_an_info_json_that_is_a_long_array_gives_a_short_line(clip_src, tmp_path, capsys):
    info = tmp_path / "info.json"
    info.write_text(json.dumps([{"latitude": 40.0, "longitude": -74.0, "timestamp": i} for i in range(5000)]))
    assert main(["build-pixelmap", str(clip_src.video), "--info", str(info), "--out", str(tmp_path / "c"),
                 "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and len(err[0]) < 400 and str(info) in err[0] and "array" in err[0]


def test_a_still_image_or_a_one_frame_video_is_blamed_on_the_video(clip_src, tmp_path, capsys):
    cid = clip_src.video.stem
    image = tmp_path / "img" / f"{cid}.mov"
    image.parent.mkdir()
    cv2.imwrite(str(tmp_path / "frame.jpg"), np.full((144, 256, 3), 90, np.uint8))
    shutil.copy(tmp_path / "frame.jpg", image)  # a JPEG renamed .mov
    (tmp_path / "one").mkdir()
    one = write_test_video(tmp_path / "one" / f"{cid}.mov", n_frames=1, size=(256, 144))
    for video in (image, one):
        assert main(["build-pixelmap", str(video), "--info", str(clip_src.info), "--out",
                     str(tmp_path / f"c-{video.parent.name}"), "--quiet"]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(video) in err[0] and str(clip_src.info) not in err[0], err


def test_labelme_points_far_away_are_blamed_on_the_labelme_file(built, tmp_path, capsys):
    clip = _copy_clip(built, tmp_path / "clip")
    assert main(["export", str(clip), "--format", "labelme", "--out", str(tmp_path / "x")]) == 0
    cid = json.loads((clip / "clip.json").read_text())["clip_id"]
    doc_path = tmp_path / "x" / cid / "labelme.json"
    doc = json.loads(doc_path.read_text())
    doc["shapes"][0]["points"][0] = [1e9, -1e9]
    doc_path.write_text(json.dumps(doc))
    capsys.readouterr()
    assert main(["import-labelme", str(doc_path), str(clip)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(doc_path) in err[0] and "$.shapes[0].points[0]" in err[0]
    assert not (clip / "annotation.json").exists()


# ----------------------------------------------------------------------------------------- 8
def test_a_rejection_removes_the_stale_outputs_and_later_commands_refuse_the_clip(built, tmp_path, capsys):
    from annotation_tool.session import open_review
    from bddmap.benchmark.inputs import load_scene

    ds = tmp_path / "ds"
    clip_dir = _copy_clip(built, ds / "clips" / json.loads((built / "clip.json").read_text())["clip_id"])
    shutil.copy(clip_dir / "elements.json", clip_dir / "annotation.json")  # a reviewer's work
    clip = ClipDir(clip_dir)
    with pytest.raises(RejectedClip):
        run_trajectory(clip, TrajectoryConfig(min_duration_s=20.0), force=True)  # stricter: too_short
    left = set(_files(clip_dir))
    assert not {"trajectory.json", "calibration.json", "pixelmap.json", "pixelmap.png", "pixelmap_source.png",
                "elements.json"} & left
    assert "annotation.json" in left  # a person's work is never removed
    assert main(["export", str(clip_dir), "--format", "bddmap", "--out", str(tmp_path / "out")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rejected" in err[0] and "too_short" in err[0] and "clip.json" in err[0]
    assert not (tmp_path / "out").exists() or _files(tmp_path / "out") == []
    with pytest.raises(InputError, match="too_short"):
        open_review(clip_dir)
    with pytest.raises(InputError, match="too_short"):
        load_scene(ds, tmp_path / "predictions", clip_dir.name)


# ----------------------------------------------------------------------------------------- 4, 7, 9
def test_build_dataset_refuses_to_replace_a_users_file(clip_src, tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "summary.md").write_text("my notes\n")
    assert main(["build-dataset", str(clip_src.video.parent), str(clip_src.info.parent), "--out", str(out),
                 "--quiet"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(out / "summary.md") in err[0] and "not written by bddmap build-dataset" in err[0]
    assert _files(out) == ["summary.md"] and (out / "summary.md").read_text() == "my notes\n"


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_pool_workers_die_with_a_killed_build_dataset(clip_src, tmp_path):
    videos, infos = tmp_path / "videos", tmp_path / "info"
    videos.mkdir()
    infos.mkdir()
    for k in range(4):  # four clips: the pool is busy when the main process is killed
        shutil.copy(clip_src.video, videos / f"clip{k}.mov")
        shutil.copy(clip_src.info, infos / f"clip{k}.json")
    proc = subprocess.Popen([sys.executable, "-m", "bddmap", "build-dataset", str(videos), str(infos), "--out",
                             str(tmp_path / "ds"), "--workers", "2", "--quiet"], cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        t0, workers = time.time(), []
        while time.time() - t0 < 120 and proc.poll() is None:
            workers = [p for p in _children(proc.pid)
                       if "spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes().decode(errors="replace")]
            if workers:
                break
            time.sleep(0.05)
        assert workers, "no pool worker started"
        while time.time() - t0 < 120 and not list((tmp_path / "ds").glob("clips/*/clip.json")):
            time.sleep(0.05)  # a worker is mapping a clip
        everyone = _children(proc.pid)
        proc.kill()  # SIGKILL: the pool cannot be shut down
        proc.wait(timeout=30)
        t0 = time.time()
        while time.time() - t0 < 30 and any(_alive(p) for p in everyone):
            time.sleep(0.1)
        assert not [p for p in everyone if _alive(p)]  # the workers and the resource tracker are gone
    finally:
        if proc.poll() is None:
            proc.kill()


def test_a_failed_ray_join_says_what_to_check_and_leaves_no_folder(clip_src, tmp_path):
    pytest.importorskip("ray")
    from bddmap.core.errors import BddmapError
    from bddmap.dataset.build import build_dataset
    from bddmap.dataset.ray_executor import RayExecutor

    out = tmp_path / "ds"
    with pytest.raises(BddmapError) as e:  # 'auto' with no `ray start` on this machine: refused at once
        build_dataset(clip_src.video.parent, clip_src.info.parent, out, quiet=True,
                      executor=RayExecutor(address="auto"))
    msg = str(e.value)
    assert "\n" not in msg and "cannot start or join Ray (auto)" in msg
    assert "RAY_AUTH_MODE=token" in msg and "runs Ray" in msg
    assert not out.exists()
