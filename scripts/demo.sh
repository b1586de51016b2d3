#!/usr/bin/env bash
# The main job on a generated demo clip, then every export format and a small benchmark.
#   1. bddmap synth: a 20 s 1280x720 BDD-like clip with ground truth      -> demo/videos, demo/info, demo/truth
#   2. bddmap build-pixelmap: trajectory, calibration, pixel map, elements -> demo/clips/<id>/
#   3. bddmap export, all five formats                                     -> demo/export/<format>/
#   4. a small synthetic dataset and the benchmark of Overwrite, Maxpool and NeMO with the weights bddmap
#      ships (scripts/make_synth_dataset.py --shipped; bddmap/weights/MODEL_CARD.md) -> demo/bench/dataset/benchmark/
# Steps 1-3 show their progress bars; step 4 prints a line per sub-step with the time since it began
# (its full output: demo/bench.log). At the end: the scene-level All mIoU of Overwrite, Maxpool and NeMO.
# Idempotent: existing outputs are reused (exports included), up-to-date stages are skipped.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
bm=.venv/bin/bddmap
out="${DEMO_DIR:-demo}"
if ! ls "$out"/videos/*.mov >/dev/null 2>&1; then
    echo "[1/4] bddmap synth: a 20 s demo clip"
    $bm synth "$out" --seed "${DEMO_SEED:-3}" --duration "${DEMO_DURATION:-20}" --scenario mixed
fi
video="$(ls "$out"/videos/*.mov | head -n 1)"
id="$(basename "$video" .mov)"
clip="$out/clips/$id"
echo "[2/4] bddmap build-pixelmap $video"
$bm build-pixelmap "$video"
echo "[3/4] bddmap export: bddmap, nuscenes, labelme, geojson, masks"
for fmt in bddmap nuscenes labelme geojson masks; do
    # an existing export is kept (it may hold a hand edit, e.g. a LabelMe file): delete it to export again
    if [ -d "$out/export/$fmt/$id" ]; then
        echo "  kept $out/export/$fmt/$id (delete it to export again)"
    else
        echo "  $fmt -> $out/export/$fmt/$id"
        $bm export "$clip" --format "$fmt" --out "$out/export/$fmt" >/dev/null  # bars on stderr, notes dropped
    fi
done

bench_lines() {  # make_synth_dataset's output into the log; here its sub-steps and their results, with the time
    local t0=$SECONDS line tables=0
    while IFS= read -r line; do
        printf '%s\n' "$line" >>"$out/bench.log"
        case "$line" in
            '# bddmap benchmark'*) tables=1 ;;  # results.md: summed up at the end
            make_synth_dataset:*) tables=0 ;;
        esac
        case "$line" in
            '' | '#'* | '|'*) ;;
            *) [ "$tables" = 1 ] || printf '  [%4ss] %.110s\n' "$((SECONDS - t0))" "${line#\$ }" ;;
        esac
    done
}
echo "[4/4] a small benchmark dataset (4 clips, 3 of them scored) and the benchmark with the shipped weights" \
     "(a few minutes; full log $out/bench.log)"
: >"$out/bench.log"
PYTHONUNBUFFERED=1 .venv/bin/python scripts/make_synth_dataset.py --out "$out/bench" --train 1 --val 3 --duration 15 \
    --size 640x360 --seed "${DEMO_BENCH_SEED:-2000}" --shipped --progress | bench_lines \
    || { tail -n 20 "$out/bench.log"; exit 1; }
bench="$out/bench/dataset/benchmark"
echo
echo "demo outputs"
echo "  clip (video, info JSON, truth):  $video, $out/info/$id.json, $out/truth/$id/"
echo "  clip folder:                     $clip/"
for f in clip.json trajectory.json calibration.json pixelmap.png pixelmap_source.png pixelmap.json elements.json; do
    echo "    $f"
done
echo "  exports:                         $out/export/{bddmap,nuscenes,labelme,geojson,masks}/$id/"
echo "  review it:                       .venv/bin/bddmap review $clip"
echo "  tables + figures:                $bench/results.md, $(cd "$bench" && ls ./*.png | sed 's|^\./||' | tr '\n' ' ')"
echo "  benchmark (the shipped weights, bddmap/weights/MODEL_CARD.md, on scenes they were not trained on):"
.venv/bin/python - "$bench/results.json" <<'EOF'
import json
import sys

r = json.load(open(sys.argv[1]))
scene = r["results"]["scene"]
lv = "0" if "0" in scene else min(scene, key=float)
names = {"overwrite": "Overwrite", "maxpool": "Maxpool", "nemo": "NeMO"}
a = {names[m]: scene[lv][m]["all"] for m in names if scene[lv].get(m, {}).get("all") is not None}
n = len(r["config"]["scene_ids"])
print(f"    scene-level All mIoU (pose noise {lv}, {n} val scene{'s' if n != 1 else ''}): "
      + ", ".join(f"{k} {v:.1f}" for k, v in a.items()))
base = max((k for k in ("Overwrite", "Maxpool") if k in a), key=lambda k: a[k], default=None)
if "NeMO" in a and base:
    d = a["NeMO"] - a[base]
    how = "about the same as" if abs(d) < 0.5 else f"{abs(d):.1f} points {'above' if d > 0 else 'below'}"
    scenes = "this new synthetic scene" if n == 1 else f"these {n} new synthetic scenes"
    print(f"    In words: on {scenes}, NeMO's fused map scores {how} the better hand-made fusion ({base}).")
    try:
        card = json.load(open("bddmap/weights/card.json"))["benchmark"]
        ref = card["scene_all"]["0"]
        print(f"    The reference run's {card['scenes']} validation scenes (bddmap/weights/MODEL_CARD.md), pose noise 0: "
              + ", ".join(f"{k} {ref[k]:.1f}" for k in ("Overwrite", "Maxpool", "NeMO") if ref.get(k) is not None) + ".")
    except (OSError, KeyError, ValueError):
        pass
row = r["comparisons"]["scene"].get(lv, {}).get(f"nemo - {base.lower()}") if base else None
if row and n >= 5:
    print(f"    NeMO - {base}: {row['delta']:+.1f}, 95 % interval [{row['ci95'][0]:+.1f}, {row['ci95'][1]:+.1f}] "
          f"(paired bootstrap over the {n} scenes)")
elif row:
    print(f"    No bootstrap interval: {n} scene{'s are' if n != 1 else ' is'} too few (at least 5 are needed).")
EOF
