"""LSA, HomoGridFusion, smoothing and config of bddmap.nemo: shapes, locality, presets."""

import doctest

import pytest
import torch

from bddmap.nemo import config, fusion, lsa
from bddmap.nemo.config import NemoConfig, ablation, preset
from bddmap.nemo.fusion import GaussianSmoother, HomoGridFusion
from bddmap.nemo.lsa import LocalSpatialAttention


@pytest.mark.parametrize("mod", [config, fusion, lsa])
def test_doctests(mod):
    assert doctest.testmod(mod).failed == 0


# --------------------------------------------------------------------------- LSA
@pytest.mark.parametrize("kernel", [3, 5])
@pytest.mark.parametrize("pos", ["sine", "learned"])
@pytest.mark.parametrize("residual", [True, False])
def test_lsa_shapes(kernel, pos, residual):
    m = LocalSpatialAttention(4, dim=8, heads=2, kernel=kernel, pos=pos, residual=residual)
    for B, H, W in [(1, 7, 9), (3, 12, 12)]:
        assert m(torch.rand(B, 4, H, W)).shape == (B, 4, H, W)


@pytest.mark.parametrize("kernel", [3, 5])
def test_lsa_is_local(kernel):
    torch.manual_seed(0)
    m = LocalSpatialAttention(4, dim=8, heads=2, kernel=kernel)
    x = torch.rand(1, 4, 15, 15)
    y0 = m(x)
    x2 = x.clone()
    r = kernel // 2
    x2[0, :, 7, 7 + r + 1] += 5.0  # just outside the neighbourhood of (7, 7)
    x2[0, :, 7 + r + 1, 7] += 5.0
    y1 = m(x2)
    assert torch.allclose(y0[0, :, 7, 7], y1[0, :, 7, 7])
    x3 = x.clone()
    x3[0, :, 7 + r, 7 - r] += 5.0  # inside: changes the output
    assert not torch.allclose(y0[0, :, 7, 7], m(x3)[0, :, 7, 7])


def test_lsa_query_depends_on_position():
    torch.manual_seed(0)
    m = LocalSpatialAttention(4, dim=8, heads=2, kernel=3, residual=False)
    y = m(torch.ones(1, 4, 9, 9))  # constant input: only the query varies over the grid
    assert not torch.allclose(y[0, :, 4, 4], y[0, :, 1, 7])


@pytest.mark.parametrize("kernel,pos", [(3, "sine"), (5, "learned")])
def test_lsa_shifted_views_match_unfold(kernel, pos):
    torch.manual_seed(0)
    m = LocalSpatialAttention(4, dim=8, heads=2, kernel=kernel, pos=pos)
    for p in m.parameters():
        torch.nn.init.normal_(p, std=0.5)
    x = torch.rand(2, 4, 11, 13, requires_grad=True)
    a, b = m(x), m.forward_unfold(x)
    assert (a - x).abs().max() > 0.1 and torch.allclose(a, b, atol=1e-5)
    ga = torch.autograd.grad(a.square().sum(), [x, m.rel_k, m.rel_v])
    gb = torch.autograd.grad(b.square().sum(), [x, m.rel_k, m.rel_v])
    assert all(torch.allclose(u, v, atol=1e-4) for u, v in zip(ga, gb))


def test_lsa_gradcheck():
    torch.manual_seed(0)
    m = LocalSpatialAttention(2, dim=4, heads=2, kernel=3).double()
    x = torch.rand(1, 2, 4, 5, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(m, (x,), eps=1e-6, atol=1e-5)


# --------------------------------------------------------------------------- fusion
def test_paper_preset_conv_channels():
    f = HomoGridFusion(preset("paper"))
    assert f.conv_channels == [64, 128, 256]
    convs = [m for m in f.convs if isinstance(m, torch.nn.Conv2d)]
    assert [c.kernel_size for c in convs] == [(3, 3)] * 3
    layers = [type(m).__name__ for m in f.convs]
    assert layers == ["Conv2d", "ReLU", "MaxPool3x3", "Conv2d", "ReLU", "MaxPool3x3", "Conv2d", "BatchNorm2d", "ReLU"]
    assert f.block1.lstm.bidirectional and f.block1.lstm.input_size == 256
    assert f.block2.mlp[-1].out_features == 4 and f.block2.summary


@pytest.mark.parametrize("mode", ["conv2d", "conv1d", "none"])
def test_fusion_shapes_and_cell_subset(mode):
    torch.manual_seed(0)
    f = HomoGridFusion(preset("cpu", conv_mode=mode)).eval()
    seq = torch.rand(2, 3, 5, 9, 10)
    full = f(seq)
    assert full.shape == (2, 4, 9, 10)
    cells = torch.rand(2, 9, 10) > 0.5
    sub = f(seq, cells).permute(0, 2, 3, 1)
    assert torch.allclose(sub[cells], full.permute(0, 2, 3, 1)[cells], atol=1e-6)
    assert not sub[~cells].any()


def test_fusion_in_cell_chunks_is_the_same(monkeypatch):
    """Without autograd the per-cell BiLSTMs run in chunks of CELL_CHUNK cells: the same values as all at
    once (cells are independent), with and without a cell subset, and with gradients nothing is chunked."""
    torch.manual_seed(0)
    f = HomoGridFusion(preset("cpu")).eval()
    for p in f.parameters():  # the prior's zero-initialised last layer would make every output equal
        torch.nn.init.normal_(p, std=0.3)
    seq = torch.rand(1, 2, 5, 40, 50)
    cells = torch.rand(1, 40, 50) > 0.3
    with torch.no_grad():
        whole, whole_sub = f(seq), f(seq, cells)
    monkeypatch.setattr(HomoGridFusion, "CELL_CHUNK", 97)  # 2000 cells: 21 chunks, the last one short
    with torch.no_grad():
        chunked, chunked_sub = f(seq), f(seq, cells)
    assert whole.abs().max() > 0.1
    assert torch.allclose(chunked, whole, atol=1e-6) and torch.allclose(chunked_sub, whole_sub, atol=1e-6)
    calls = []
    monkeypatch.setattr(f.block1, "forward", lambda x, _f=f.block1.forward: calls.append(len(x)) or _f(x))
    f(seq.requires_grad_())
    assert calls == [2000]


@pytest.mark.parametrize("mode,halo", [("conv2d", 5), ("conv1d", 0), ("none", 0)])
def test_fusion_halo_is_receptive_field(mode, halo):
    torch.manual_seed(0)
    f = HomoGridFusion(preset("cpu", conv_mode=mode)).eval()
    assert f.halo == halo
    seq = torch.rand(1, 2, 5, 15, 15)
    y0 = f(seq)[0, :, 7, 7]
    s2 = seq.clone()
    s2[0, :, :, 7, 7 + halo + 1] += 3.0
    assert torch.allclose(y0, f(s2)[0, :, 7, 7])
    if halo:
        s3 = seq.clone()
        s3[0, :, :, 7, 7 + halo] += 3.0
        assert not torch.allclose(y0, f(s3)[0, :, 7, 7])


def test_fast_maxpool_matches_maxpool2d():
    x = torch.randn(2, 3, 9, 11)
    with torch.no_grad():
        assert torch.equal(fusion.MaxPool3x3()(x), torch.nn.MaxPool2d(3, 1, 1)(x))
        cl = x.contiguous(memory_format=torch.channels_last)
        y = fusion.MaxPool3x3()(cl)
        assert torch.equal(y, torch.nn.MaxPool2d(3, 1, 1)(x)) and torch.equal(cl, x)  # the input is left as it was
        assert y.is_contiguous(memory_format=torch.channels_last)
        assert torch.equal(fusion.MaxPool3x3()(x[..., :1, :1]), x[..., :1, :1])  # a 1 x 1 grid
    xg = x.clone().requires_grad_()
    y = fusion.MaxPool3x3()(xg)
    y.sum().backward()
    assert torch.equal(y.detach(), torch.nn.MaxPool2d(3, 1, 1)(x)) and xg.grad is not None


@pytest.mark.parametrize("steps", [1, 2, 3])
def test_unrolled_bilstm_matches_nn_lstm_values_and_gradients(steps):
    torch.manual_seed(0)
    lstm = torch.nn.LSTM(5, 7, batch_first=True, bidirectional=True)
    x = torch.randn(11, steps, 5, requires_grad=True)
    y, (h, _) = lstm(x)
    gy, gh = torch.randn_like(y), torch.randn_like(h)
    ref = torch.autograd.grad((y * gy).sum() + (h * gh).sum(), [x, *lstm.parameters()])
    y2, h2 = fusion.bilstm_unrolled(lstm, x)
    assert y2.shape == y.shape and h2.shape == h.shape
    assert torch.allclose(y2, y, atol=1e-6) and torch.allclose(h2, h, atol=1e-6)
    got = torch.autograd.grad((y2 * gy).sum() + (h2 * gh).sum(), [x, *lstm.parameters()], allow_unused=True,
                              materialize_grads=True)  # one step: the recurrent weights are unused (zero grads)
    for a, b in zip(got, ref):
        assert torch.allclose(a, b, atol=1e-5)
    with pytest.raises(ValueError, match="bidirectional"):
        fusion.bilstm_unrolled(torch.nn.LSTM(5, 7, batch_first=True), x)


def test_fast_training_kernels_give_the_reference_loss_and_gradients(monkeypatch):
    """Training's unrolled LSTM and channels-last convolutions against nn.LSTM and contiguous ones."""
    torch.manual_seed(0)
    f = HomoGridFusion(preset("cpu")).train()
    seq, cells = torch.rand(2, 2, 5, 12, 13), torch.rand(2, 12, 13) > 0.3
    calls = []
    unrolled = fusion.bilstm_unrolled
    monkeypatch.setattr(fusion, "bilstm_unrolled", lambda *a: calls.append(1) or unrolled(*a))
    runs = []
    for fast in (True, False):
        monkeypatch.setattr(fusion, "FAST_TRAINING", fast)
        f.zero_grad()
        n = len(calls)
        out = f(seq, cells)
        assert len(calls) - n == (2 if fast else 0)  # both LSTM blocks unrolled, or neither
        (out**2).sum().backward()
        runs.append((out.detach(), [p.grad.clone() for p in f.parameters()]))
    monkeypatch.setattr(fusion, "FAST_TRAINING", True)
    with torch.no_grad():
        n = len(calls)
        f(seq, cells)
        assert len(calls) == n  # inference keeps nn.LSTM
    (o1, g1), (o2, g2) = runs
    assert torch.allclose(o1, o2, atol=1e-5)
    assert all(torch.allclose(a, b, rtol=1e-4, atol=1e-4) for a, b in zip(g1, g2))
    assert any(float(g.abs().sum()) > 0 for g in g1)


def test_gaussian_smoother():
    s = GaussianSmoother(7, 5.0)
    assert s.weight.shape == (1, 1, 7, 7) and torch.isclose(s.weight.sum(), torch.tensor(1.0))
    x = torch.full((1, 4, 12, 12), 0.25)
    mask = torch.zeros(1, 12, 12, dtype=torch.bool)
    mask[:, 3:, 2:9] = True
    y = s(x, mask)
    assert torch.allclose(y[0][:, mask[0]], torch.tensor(0.25))  # no fading at the field-of-view edge
    assert not y[0][:, ~mask[0]].any()


# --------------------------------------------------------------------------- config
def test_config_json_round_trip_and_strictness():
    for name in ("cpu", "paper"):
        c = preset(name)
        assert NemoConfig.from_json(c.to_json()) == c
    with pytest.raises(ValueError, match="unknown keys"):
        NemoConfig.from_dict({**preset().to_dict(), "lstm_layers": 3})
    with pytest.raises(ValueError, match="conv_mode"):
        preset("cpu", conv_mode="conv3d")
    with pytest.raises(ValueError, match="preset"):
        preset("gpu")


def test_ablations():
    base = preset("cpu")
    assert ablation(base, "no_lsa").use_lsa is False
    assert ablation(base, "many_to_many").supervision == "many_to_many"
    assert ablation(base, "lstm_only").conv_mode == "none"
    assert ablation(base, "conv1d_lstm").conv_mode == "conv1d"
    assert ablation(base, "full") == base
