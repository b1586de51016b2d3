#!/usr/bin/env python
"""Benchmark NeMO's stream inference on this CPU (2 torch threads).

For each fuser (NeMO ``cpu`` and ``paper`` presets, Overwrite, Maxpool), two
big maps are pre-grown to 512 x 512 and 4096 x 4096 cells (every tile
allocated and marked observed) and ``StreamFuser.step`` + ``read_ego`` is timed
per frame on the paper's fcam bev grid (200 x 200 at 0.15 m) while driving
through the middle of both maps, the frames of the two maps interleaved so that
load from other processes hits both alike.  The cost must not grow with the
map: the ratio of the median per-frame times is printed (target <= 1.15).
Each fuser runs in a fresh subprocess; its peak RSS (``resource.getrusage``)
holds both maps; tracemalloc reports the peak of Python-level allocations
(torch tensor storage is not counted by it).

Also times training iterations of the ``cpu`` preset (forward_clip + loss +
backward + Adam on B = 2 clips of T = 4 frames) for the paper's geometry
(bev 200 x 200 @ 0.15 m, 256 x 256 plane) and a CPU one (100 x 100 @ 0.3 m,
128 x 128 plane), with training's CPU kernels (``bddmap.nemo.fusion.FAST_TRAINING``:
the unrolled LSTM, channels-last convolutions) and with the reference ones
(``nn.LSTM``, contiguous convolutions), alternating, and prints the speed-up.
``nemo-cpu-before`` is the ``cpu`` preset as inference ran before its two speed-ups (the
per-cell network on all cells of a frame at once, ``HomoGridFusion.CELL_CHUNK`` unlimited;
LSA by ``F.unfold``), timed beside ``nemo-cpu`` for the ratio.

    .venv/bin/python scripts/bench_nemo.py [--frames N] [--json OUT] [--no-train | --train-only]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import resource
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import torch  # noqa: E402

from bddmap.core.geometry import BevGrid  # noqa: E402
from bddmap.nemo import Maxpool, NeMO, Overwrite, preset  # noqa: E402
from bddmap.nemo import fusion  # noqa: E402
from bddmap.nemo.lsa import LocalSpatialAttention  # noqa: E402

GRID = BevGrid()  # 200 x 200 at 0.15 m
def _before() -> NeMO:
    """NeMO ``cpu`` as inference ran before: the per-cell network on all cells of a frame at once and
    LSA's neighbourhood materialised by ``F.unfold`` (``LocalSpatialAttention.forward_unfold``)."""
    fusion.HomoGridFusion.CELL_CHUNK = 1 << 62
    LocalSpatialAttention.forward = LocalSpatialAttention.forward_unfold
    return NeMO(preset("cpu"))


FUSERS = {
    "nemo-cpu": lambda: NeMO(preset("cpu")),
    "nemo-cpu-before": _before,
    "nemo-paper": lambda: NeMO(preset("paper")),
    "overwrite": Overwrite,
    "maxpool": Maxpool,
}


def _drive(i: int):
    d = 0.5 * i - 10.0  # 0.5 m per frame through the map centre, heading 30 degrees
    yaw = math.radians(30.0)
    return (d * math.cos(yaw), d * math.sin(yaw), yaw + 0.01 * math.sin(i))


def run_case(fuser_name: str, sizes: list[int], frames: int, warmup: int) -> dict:
    """Both map sizes in one process, frames interleaved, so machine load hits them alike."""
    torch.set_num_threads(2)
    torch.manual_seed(0)
    tracemalloc.start()
    fuser = FUSERS[fuser_name]()
    S = fuser.state_channels
    fill = torch.zeros(S + 1)
    fill[0], fill[S] = 1.0, 1.0  # observed background everywhere
    streams = {}
    for cells in sizes:
        s = fuser.stream(GRID)
        s.map.grow(-cells // 2, -cells // 2, cells, cells, fill)
        streams[cells] = s
    bevs = [torch.softmax(torch.randn(4, 200, 200) * 2, 0) for _ in range(4)]
    mask = torch.ones(200, 200, dtype=torch.bool)
    wall = {c: [] for c in sizes}
    cpu = {c: [] for c in sizes}
    for i in range(warmup + frames):
        pose = _drive(i)
        for c, s in streams.items():
            t, tc = time.perf_counter(), time.process_time()
            s.step(bevs[i % 4], pose, mask)
            s.read_ego(pose)
            if i >= warmup:
                wall[c].append(time.perf_counter() - t)
                cpu[c].append(time.process_time() - tc)
    _, py_peak = tracemalloc.get_traced_memory()

    def med(v):
        return sorted(v)[len(v) // 2]

    return {
        "fuser": fuser_name,
        "frames": frames,
        "sizes": {
            str(c): {"tiles": s.map.n_tiles, "map_mib": s.map.nbytes / 2**20, "median_wall_s": med(wall[c]),
                     "min_wall_s": min(wall[c]), "median_cpu_s": med(cpu[c])}  # fmt: skip
            for c, s in streams.items()
        },
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "py_peak_mib": py_peak / 2**20,
    }


def run_train_case(rows: int, res: float, plane: int, fast: bool = True) -> dict:
    fusion.FAST_TRAINING = fast
    torch.set_num_threads(2)
    torch.manual_seed(0)
    grid = BevGrid(rows=rows, cols=rows, resolution=res)
    m = NeMO(preset("cpu")).train()
    B, T = 2, 4
    poses = torch.zeros(B, T, 3, dtype=torch.float64)
    for b in range(B):
        for t in range(T):
            poses[b, t] = torch.tensor([1.5 * t, 0.1 * b, 0.05 * t + 0.3 * b])
    bev = torch.softmax(torch.randn(B, T, 4, rows, rows), 2)
    spec = m.plane_for(poses, grid, plane, plane)
    target = torch.randint(0, 4, (B, plane, plane))
    opt = torch.optim.Adam(m.parameters(), lr=1e-3, weight_decay=1e-7)
    wall, cpu = [], []
    for _ in range(3):
        t, tc = time.perf_counter(), time.process_time()
        opt.zero_grad()
        m.loss(m.forward_clip(bev, poses, spec, grid), target).backward()
        opt.step()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - tc)
    return {"case": f"nemo-cpu train iteration, B=2 T=4, bev {rows}x{rows} @ {res} m, plane {plane}x{plane}",
            "kernels": "fast" if fast else "reference", "min_wall_s": min(wall), "min_cpu_s": min(cpu),
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}  # fmt: skip


def subprocess_case(args: list[str]) -> dict:
    out = subprocess.run([sys.executable, __file__, *args], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20, help="timed frames per map size (paper preset: 5)")
    ap.add_argument("--json", type=Path, help="also write the results here")
    ap.add_argument("--only", nargs="*", choices=list(FUSERS), help="fusers to run (default: all)")
    ap.add_argument("--no-train", action="store_true", help="skip the training-iteration timings")
    ap.add_argument("--train-only", action="store_true", help="only the training-iteration timings")
    ap.add_argument("--case", metavar="FUSER", help=argparse.SUPPRESS)
    ap.add_argument("--train-case", nargs=4, metavar=("ROWS", "RES", "PLANE", "KERNELS"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.train_only and (a.no_train or a.only):
        ap.error("--train-only excludes --no-train and --only")
    if a.case:
        paper = a.case == "nemo-paper"
        print(json.dumps(run_case(a.case, [512, 4096], 5 if paper else a.frames, 1 if paper else 3)))
        return
    if a.train_case:
        print(json.dumps(run_train_case(int(a.train_case[0]), float(a.train_case[1]), int(a.train_case[2]),
                                        a.train_case[3] == "fast")))
        return

    print(f"torch {torch.__version__}, 2 threads, bev {GRID.rows}x{GRID.cols} @ {GRID.resolution} m; "
          f"load average at start {os.getloadavg()[0]:.1f}", flush=True)  # fmt: skip
    results = []
    if not a.train_only:
        print(f"{'fuser':<11} {'map cells':>10} {'tiles':>6} {'map MiB':>8} {'ms/frame':>9} {'min ms':>7} {'cpu ms':>7} {'fps':>6}")
        for name in a.only or list(FUSERS):
            r = subprocess_case(["--case", name, "--frames", str(a.frames)])
            results.append(r)
            for c, v in r["sizes"].items():
                print(f"{name:<11} {c:>5}x{c:<4} {v['tiles']:>6} {v['map_mib']:>8.1f} {1e3 * v['median_wall_s']:>9.1f} "
                      f"{1e3 * v['min_wall_s']:>7.1f} {1e3 * v['median_cpu_s']:>7.1f} {1 / v['median_wall_s']:>6.2f}")  # fmt: skip
            small, big = r["sizes"]["512"], r["sizes"]["4096"]
            r["ratio_4096_over_512"] = ratio = big["median_wall_s"] / small["median_wall_s"]
            r["ratio_min"] = big["min_wall_s"] / small["min_wall_s"]
            r["ratio_cpu"] = big["median_cpu_s"] / small["median_cpu_s"]
            print(f"{name:<11} ratio 4096/512: median wall {ratio:.3f}, min wall {r['ratio_min']:.3f}, "
                  f"median cpu {r['ratio_cpu']:.3f} (target <= 1.15); peak RSS {r['peak_rss_mib']:.0f} MiB with both maps, "
                  f"Python peak {r['py_peak_mib']:.1f} MiB", flush=True)  # fmt: skip
        by = {r["fuser"]: r for r in results}
        if "nemo-cpu" in by and "nemo-cpu-before" in by:
            w = [by[k]["sizes"][c]["median_wall_s"] for k in ("nemo-cpu-before", "nemo-cpu") for c in ("512", "4096")]
            print(f"nemo-cpu against nemo-cpu-before (all cells at once, LSA by F.unfold): {w[0] / w[2]:.2f}x faster "
                  f"on the 512 map, {w[1] / w[3]:.2f}x on the 4096 map (median wall)", flush=True)
    if not a.no_train:
        for args in (["200", "0.15", "256"], ["100", "0.3", "128"]):
            best = {}
            for _ in range(2):  # alternating, so that load from other processes hits both kernels alike
                for kernels in ("reference", "fast"):
                    tr = subprocess_case(["--train-case", *args, kernels])
                    if kernels not in best or tr["min_wall_s"] < best[kernels]["min_wall_s"]:
                        best[kernels] = tr
            for tr in best.values():
                results.append(tr)
                print(f"{tr['case']}, {tr['kernels']} kernels: {tr['min_wall_s']:.2f} s wall ({tr['min_cpu_s']:.2f} s cpu), "
                      f"peak RSS {tr['peak_rss_mib']:.0f} MiB", flush=True)  # fmt: skip
            print(f"  training kernels speed-up: {best['reference']['min_wall_s'] / best['fast']['min_wall_s']:.2f}x wall",
                  flush=True)
    print(f"load average at end {os.getloadavg()[0]:.1f} (other processes on this machine inflate wall and cpu times)")
    if a.json:
        a.json.write_text(json.dumps(results, indent=1))


if __name__ == "__main__":
    main()
