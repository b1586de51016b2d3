"""``--device auto|cpu|cuda`` of ``bddmap train`` and ``bddmap benchmark`` (``bddmap.nemo.device``).

On the CPU: ``--device cpu`` gives exactly what no flag gives (the results of today), the benchmark's
device wrapper gives the same scores as the bare model, and ``--device cuda`` without CUDA is a
one-line usage error.  With CUDA: a few training steps of both stages and a small benchmark run there.
"""

import contextlib
import json

import numpy as np
import pytest
import torch

from bddmap.benchmark.scoring import score_scene
from bddmap.cli import main
from bddmap.nemo import NeMO, preset, save_checkpoint
from bddmap.nemo.device import DeviceFuser, DeviceLoader, autocast, resolve_device, to_device
from bddmap.nemo.frontend import FrontendConfig, load_frontend
from bddmap.nemo.predictions import read_predictions
from bddmap.nemo.train import load_fusion, train_frontend, train_fusion

from conftest import TINY_FRONTEND, copy_dataset
from test_benchmark import make_dataset

torch.set_num_threads(1)
CUDA = torch.cuda.is_available()
needs_cuda = pytest.mark.skipif(not CUDA, reason="no CUDA device (torch.cuda.is_available() is False)")
no_cuda = pytest.mark.skipif(CUDA, reason="here no flag means CUDA, not the CPU")
TINY = FrontendConfig(**TINY_FRONTEND)  # conftest: the training tests' coarse grid


@pytest.fixture(scope="module")
def ds(nemo_dataset, tmp_path_factory):
    return copy_dataset(nemo_dataset, tmp_path_factory.mktemp("device") / "ds")


@pytest.fixture(scope="module")
def tiny_frontend(ds):
    return train_frontend(ds, ds / "ck" / "tiny_frontend.pt", cfg=TINY, epochs=1, seed=1, quiet=True).checkpoint


def _same_state(a, b) -> bool:
    a, b = a.state_dict(), b.state_dict()
    return set(a) == set(b) and all(torch.equal(a[k].cpu(), b[k].cpu()) for k in a)


def _scores(res: dict) -> dict:
    """results.json without what differs between two identical runs (time, output paths)."""
    return {"results": res["results"], "per_scene": {c: {k: v for k, v in s.items() if k != "annotation"}
                                                     for c, s in res["per_scene"].items()},
            "comparisons": res["comparisons"], "methods": res["config"]["methods"]}


# --------------------------------------------------------------------------- resolving the device
def test_auto_cpu_and_cuda():
    assert resolve_device("auto").type == ("cuda" if CUDA else "cpu") == resolve_device(None).type
    assert resolve_device("cpu") == torch.device("cpu")
    if not CUDA:
        with pytest.raises(ValueError, match="no CUDA device"):
            resolve_device("cuda")
    with pytest.raises(ValueError, match="expected auto, cpu or cuda"):
        resolve_device("meta")
    assert isinstance(autocast(torch.device("cpu")), contextlib.nullcontext)  # the CPU computes as before
    b = {"image": torch.zeros(2, 3), "clip_id": "x"}
    assert to_device(b, torch.device("cpu"), ("image",)) is b  # the CPU path touches nothing
    loader = torch.utils.data.DataLoader(list(range(5)), batch_size=2)
    wrapped = DeviceLoader(loader, torch.device("cpu"), ())
    assert len(wrapped) == 3 and wrapped.dataset is loader.dataset and [t.tolist() for t in wrapped] == [[0, 1], [2, 3], [4]]


@pytest.mark.skipif(CUDA, reason="CUDA is available here")
@pytest.mark.parametrize("command", [["train", "--stage", "frontend"], ["benchmark", "--predictions", "."]])
def test_cuda_without_cuda_is_a_one_line_usage_error(tmp_path, capsys, command):
    rc = main([command[0], str(tmp_path), *command[1:], "--device", "cuda", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and err[0].startswith(f"bddmap {command[0]}: error: --device cuda: no CUDA")


# --------------------------------------------------------------------------- the CPU: unchanged
@no_cuda
def test_train_device_cpu_is_no_flag(ds, tiny_frontend, tmp_path, capsys):
    base = ["train", str(ds), "--stage", "frontend", "--epochs", "1", "--quiet", "--seed", "3", "--batch-size", "4"]
    for name, extra in (("none", []), ("cpu", ["--device", "cpu"]), ("auto", ["--device", "auto"])):
        assert main([*base, "--out", str(tmp_path / f"{name}.pt"), *extra]) == 0
    nets = [load_frontend(tmp_path / f"{n}.pt") for n in ("none", "cpu", "auto")]
    assert _same_state(nets[0][0], nets[1][0]) and _same_state(nets[0][0], nets[2][0])
    assert nets[0][1]["train_loss"] == nets[1][1]["train_loss"]
    fus = [train_fusion(ds, tiny_frontend, tmp_path / f"f{k}.pt", max_steps=2, seed=4, quiet=True, **kw)
           for k, kw in enumerate(({}, {"device": "cpu"}))]
    assert fus[0].train_loss == fus[1].train_loss and fus[0].val_loss == fus[1].val_loss
    assert _same_state(load_fusion(fus[0].checkpoint)[0], load_fusion(fus[1].checkpoint)[0])


@no_cuda
def test_benchmark_device_cpu_is_no_flag(tmp_path):
    torch.manual_seed(0)
    data, pred = make_dataset(tmp_path, prob_noise=0.2, n_scenes=1)
    ck = save_checkpoint(tmp_path / "nemo.pt", NeMO(preset("cpu")), {})
    runs = []
    for name, extra in (("none", []), ("cpu", ["--device", "cpu"])):
        out = tmp_path / name
        assert main(["benchmark", str(data), "--predictions", str(pred), "--checkpoint", str(ck), "--noise", "0,0.5",
                     "--figures", "0", "--out", str(out), "--quiet", *extra]) == 0
        runs.append(json.loads((out / "results.json").read_text()))
    assert _scores(runs[0]) == _scores(runs[1]) and runs[1]["config"]["device"] == "cpu"


def test_device_fuser_scores_as_the_bare_model(tmp_path):
    """The benchmark's wrapper (the CUDA path: networks on the device, the map on the CPU), run on the CPU."""
    torch.manual_seed(1)
    _, pred = make_dataset(tmp_path, prob_noise=0.3, n_scenes=1)
    from bddmap.core.annotation import load_annotation

    preds = read_predictions(pred / "scene0.npz")
    ann = load_annotation(tmp_path / "ds" / "clips" / "scene0" / "annotation.json")
    model = NeMO(preset("cpu"))
    with torch.no_grad():  # a trained-looking model: its correction is not zero
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    bare = score_scene(preds, ann, {"nemo": model}, [0.0, 0.5], seed=0)
    wrapped = score_scene(preds, ann, {"nemo": DeviceFuser(model, torch.device("cpu"))}, [0.0, 0.5], seed=0)
    assert bare.counts.keys() == wrapped.counts.keys()
    for k in bare.counts:
        assert all(np.array_equal(a, b) for a, b in zip(bare.counts[k], wrapped.counts[k])), k


# --------------------------------------------------------------------------- CUDA
@needs_cuda
def test_training_steps_on_cuda(ds, tiny_frontend, tmp_path):
    front = train_frontend(ds, tmp_path / "front.pt", cfg=TINY, max_steps=2, seed=1, quiet=True, device="cuda",
                           augment=True)
    assert front.steps == 2 and np.isfinite(front.train_loss) and np.isfinite(front.val_loss)
    net, _ = load_frontend(front.checkpoint)  # saved as CPU tensors: loads on any machine
    assert next(net.parameters()).device.type == "cpu"
    fus = train_fusion(ds, tiny_frontend, tmp_path / "fusion.pt", max_steps=2, seed=1, quiet=True, device="cuda",
                       class_weight=(1.0, 2.0, 2.0, 2.0), lovasz=0.5)
    assert fus.steps == 2 and np.isfinite(fus.train_loss) and np.isfinite(fus.val_loss)
    model, _ = load_fusion(fus.checkpoint)
    assert next(model.parameters()).device.type == "cpu"


@needs_cuda
def test_benchmark_on_cuda_matches_the_cpu(tmp_path):
    torch.manual_seed(0)
    data, pred = make_dataset(tmp_path, prob_noise=0.2, n_scenes=1)
    ck = save_checkpoint(tmp_path / "nemo.pt", NeMO(preset("cpu")), {})
    res = {}
    for dev in ("cpu", "cuda"):
        out = tmp_path / dev
        assert main(["benchmark", str(data), "--predictions", str(pred), "--checkpoint", str(ck), "--noise", "0",
                     "--figures", "0", "--out", str(out), "--quiet", "--device", dev]) == 0
        res[dev] = json.loads((out / "results.json").read_text())
    assert res["cuda"]["config"]["device"] == "cuda"
    a, b = (res[d]["results"]["scene"]["0"]["nemo"]["all"] for d in ("cpu", "cuda"))
    assert abs(a - b) < 1e-2  # float32 on both: rounding may flip a few cells' argmax, no more
