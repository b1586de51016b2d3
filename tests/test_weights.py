"""The weights bddmap ships (bddmap/weights): present, verified, described, and what the benchmark uses by default."""

from __future__ import annotations

import hashlib
import json

from bddmap.cli import main
from bddmap.nemo.frontend import load_frontend
from bddmap.nemo.train import load_fusion
from bddmap.weights import shipped


def test_the_shipped_weights_load_verified_and_match_their_card():
    s = shipped()
    assert s is not None, "bddmap/weights/ must hold frontend.pt, fusion.pt, MODEL_CARD.md and card.json"
    front, fmeta = load_frontend(s.frontend)  # weights-only load + digest check
    fusion, umeta = load_fusion(s.fusion)
    assert fmeta["stage"] == "frontend" and umeta["stage"] == "fusion"
    for p in (s.frontend, s.fusion):
        assert hashlib.sha256(p.read_bytes()).hexdigest() == s.facts["sha256"][p.name]
        assert p.stat().st_size < 5e6  # a few MB at most
    assert s.facts["frontend"]["config"] == front.cfg.to_dict()
    assert s.facts["fusion"]["config"] == fusion.cfg.to_dict()
    # the fusion was trained on this frontend's grid
    g = umeta["bev_grid"]
    assert (g["rows"], g["cols"], g["resolution"]) == (front.cfg.rows, front.cfg.cols, front.cfg.resolution)
    card = s.card.read_text()
    assert s.facts["date"] in card and s.facts["sha256"]["fusion.pt"] in card
    assert "NeMO" in s.facts["benchmark"]["methods"] and "## Limits" in card
    # no paths of the machine it was made on
    assert '"/' not in json.dumps(fmeta) and '"/' not in json.dumps(umeta) and '"/' not in json.dumps(s.facts)


def test_benchmark_without_weights_options_uses_the_shipped_ones(nemo_dataset, tmp_path, capsys):
    from conftest import copy_dataset

    s = shipped()
    ds = copy_dataset(nemo_dataset, tmp_path / "ds")
    out = tmp_path / "out"
    rc = main(["benchmark", str(ds), "--noise", "0", "--out", str(out), "--quiet", "--figures", "0"])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert err.count("using the shipped weights") == 1 and str(s.card) in err
    r = json.loads((out / "results.json").read_text())
    assert r["config"]["methods"] == ["overwrite", "maxpool", "nemo"]
    assert r["config"]["predictions"]["frontend_sha256"] == s.facts["sha256"]["frontend.pt"]
    assert r["results"]["scene"]["0"]["nemo"]["all"] is not None
