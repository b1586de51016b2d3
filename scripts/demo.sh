#!/usr/bin/env bash
# The main job on a generated demo clip, then every export format and a small benchmark.
#   1. bddmap synth: a 20 s 1280x720 BDD-like clip with ground truth      -> demo/videos, demo/info, demo/truth
#   2. bddmap build-pixelmap: trajectory, calibration, pixel map, elements -> demo/clips/<id>/
#   3. bddmap export, all five formats                                     -> demo/export/<format>/
#   4. a tiny synthetic dataset, frontend + NeMO trained for a few seconds, and the benchmark
#      (scripts/make_synth_dataset.py)                                     -> demo/bench/dataset/benchmark/
# Idempotent: existing outputs are reused (exports included), up-to-date stages are skipped.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
bm=.venv/bin/bddmap
out="${DEMO_DIR:-demo}"
if ! ls "$out"/videos/*.mov >/dev/null 2>&1; then
    $bm synth "$out" --seed "${DEMO_SEED:-3}" --duration "${DEMO_DURATION:-20}" --scenario mixed --quiet
fi
video="$(ls "$out"/videos/*.mov | head -n 1)"
id="$(basename "$video" .mov)"
clip="$out/clips/$id"
$bm build-pixelmap "$video" --quiet
for fmt in bddmap nuscenes labelme geojson masks; do
    # an existing export is kept (it may hold a hand edit, e.g. a LabelMe file): delete it to export again
    if [ -d "$out/export/$fmt/$id" ]; then
        echo "kept $out/export/$fmt/$id (delete it to export again)"
    else
        $bm export "$clip" --format "$fmt" --out "$out/export/$fmt" --quiet >/dev/null
    fi
done
.venv/bin/python scripts/make_synth_dataset.py --out "$out/bench" --train 3 --val 1 --duration 11 --size 320x180 \
    --frontend-minutes 0.3 --fusion-minutes 0.3 --seed 2000 > "$out/bench.log" 2>&1 \
    || { tail -n 20 "$out/bench.log"; exit 1; }
echo
echo "demo outputs"
echo "  clip (video, info JSON, truth):  $video, $out/info/$id.json, $out/truth/$id/"
echo "  clip folder:                     $clip/"
for f in clip.json trajectory.json calibration.json pixelmap.png pixelmap_source.png pixelmap.json elements.json; do
    echo "    $f"
done
echo "  exports:                         $out/export/{bddmap,nuscenes,labelme,geojson,masks}/$id/"
echo "  review it:                       .venv/bin/bddmap review $clip"
echo "  benchmark (tiny, seconds of training; for the reference run see README):"
awk '/^## Table 2/{on=1; print; next} /^## /{on=0} on' "$out/bench/dataset/benchmark/results.md" | sed 's/^/    /'
echo "  tables + figures:                $out/bench/dataset/benchmark/results.md, $(ls "$out"/bench/dataset/benchmark/*.png | tr '\n' ' ')"
