#!/usr/bin/env bash
# The main job on a generated demo clip: synth -> build-pixelmap (trajectory,
# calibration, IPM pixel map) -> prints where the outputs are.
# Idempotent: an existing demo clip is reused and up-to-date stages are skipped.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
bash scripts/setup.sh
bm=.venv/bin/bddmap
out="${DEMO_DIR:-demo}"
seed="${DEMO_SEED:-3}"
duration="${DEMO_DURATION:-20}"
if ! ls "$out"/videos/*.mov >/dev/null 2>&1; then
    $bm synth "$out" --seed "$seed" --duration "$duration" --scenario mixed
fi
video="$(ls "$out"/videos/*.mov | head -n 1)"
if $bm --help | grep -q "build-pixelmap"; then
    $bm build-pixelmap "$video"
fi
echo
echo "demo outputs:"
echo "  video + info + truth: $out/videos, $out/info, $out/truth"
if [ -d "$out/clips" ]; then
    for f in "$out"/clips/*/*.json "$out"/clips/*/*.png; do
        [ -f "$f" ] && echo "  $f"
    done
fi
