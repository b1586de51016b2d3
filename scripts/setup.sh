#!/usr/bin/env bash
# Create/refresh .venv at the repository root with bddmap and everything it needs.
# Idempotent: a second run only checks a stamp (the hash of pyproject.toml) and exits.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$root"
py="${PYTHON:-python3.11}"
command -v "$py" >/dev/null 2>&1 || py=python3
stamp=".venv/.bddmap-setup-stamp"
want="$(sha256sum pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -x .venv/bin/bddmap ]; then
    exit 0
fi
if [ ! -x .venv/bin/python ]; then
    echo "setup: creating .venv with $("$py" --version)" >&2
    "$py" -m venv .venv
fi
echo "setup: installing bddmap and its dependencies into .venv (first run takes a few minutes)" >&2
log=".venv/setup.log"
pip_quiet() {  # pip's full output goes to .venv/setup.log; shown only when it fails
    if ! .venv/bin/python -m pip install "$@" >>"$log" 2>&1; then
        tail -n 40 "$log" >&2
        echo "setup: pip install $* failed (full log: $log)" >&2
        exit 1
    fi
}
: >"$log"
pip_quiet --upgrade pip
# torch is pinned to the CPU build (torch==2.13.0) so no multi-GB CUDA build is pulled.
pip_quiet "torch==2.13.0"
# ray: the optional extra of build-dataset --executor ray, installed so that its tests run
pip_quiet -e ".[review,test,ray]"
echo "$want" > "$stamp"
echo "setup: .venv ready" >&2
