"""The speed door (nbv.kernels): each fast piece against the plain PyTorch reference, the two
paths end to end (losses, planner choices), one switch and one door (no module outside
nbv/kernels/ imports it at its top). With NBV_KERNELS=0 the C++ tests skip; the plain path is
then what every other test runs."""

import io
import pickle

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from nbv import kernels
from nbv.kernels import conv1, dropout, infer, pool_conv
from nbv.kernels.fast import conv
from nbv.models import FCNet, NBVNet, VoxNet
from nbv.shards import dequantise, quantise

needs_kernels = pytest.mark.skipif(not kernels.enabled(), reason="kernels switched off (NBV_KERNELS=0)")


def _no_dropout(m):
    for mod in m.modules():
        if isinstance(mod, torch.nn.Dropout):
            mod.p = 0.0
    return m


def test_switch_follows_the_environment_and_the_override(monkeypatch):
    try:
        monkeypatch.setenv("NBV_KERNELS", "0")
        kernels.set_enabled(None)
        assert not kernels.enabled() and kernels.accelerate(NBVNet()) is None
        assert conv1._FUSED1.get() is None
        monkeypatch.setenv("NBV_KERNELS", "1")
        assert kernels.enabled()
        kernels.set_enabled(False)
        assert not kernels.enabled()
    finally:
        kernels.set_enabled(None)


def test_switched_forces_the_switch_inside_a_block_only(monkeypatch):
    monkeypatch.setenv("NBV_KERNELS", "1")
    kernels.set_enabled(None)
    with kernels.switched(False):
        assert not kernels.enabled() and kernels.accelerate(NBVNet()) is None
        with kernels.switched(True):
            assert kernels.enabled()
        assert not kernels.enabled()
    assert kernels.enabled()
    monkeypatch.setenv("NBV_KERNELS", "0")
    with pytest.raises(RuntimeError), kernels.switched(True):
        assert kernels.enabled()
        raise RuntimeError
    assert not kernels.enabled()


def test_one_door_imported_where_it_is_used():
    """Planning, the training loop and the training run import nbv.kernels only inside the
    functions that use it; the registry names the networks with a fast path."""
    import subprocess
    import sys

    code = ("import sys, nbv.planning.network, nbv.planning, nbv.learn.loop, nbv.learn.fit, "
            "nbv.learn.dagger, nbv.learn.closed_loop; "
            "assert not any(m.startswith('nbv.kernels') for m in sys.modules), "
            "sorted(m for m in sys.modules if m.startswith('nbv.kernels'))")
    subprocess.run([sys.executable, "-c", code], check=True)
    assert [r[0] for r in kernels.registry()] == [NBVNet, VoxNet, FCNet]


def test_sources_ship_as_package_data():
    from nbv.kernels.build import SRC

    names = sorted(p.name for p in SRC.glob("*.cpp"))
    assert names == ["adam_bf16_shadow.cpp", "fused_conv1.cpp", "leaky_dropout.cpp",
                     "nbvnet_infer.cpp", "pool_conv_backward.cpp"]
    import tomllib
    from pathlib import Path

    py = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    assert "src/*.cpp" in py["tool"]["setuptools"]["package-data"]["nbv.kernels"]


@needs_kernels
@pytest.mark.parametrize("cls,kw", [(NBVNet, {}), (NBVNet, {"stride": 2}), (VoxNet, {}),
                                    (FCNet, {})])
def test_accelerated_forward_equals_plain(cls, kw):
    """Same weights, same input: outputs, loss and every gradient agree (float32, dropout off)."""
    torch.manual_seed(1)
    m = _no_dropout(cls(**kw)).train()
    fast = kernels.accelerate(m)
    x = torch.randint(0, 255, (4, 1, 32, 32, 32)).float() / 254
    y = torch.tensor([0, 5, 9, 13])
    lp = F.cross_entropy(m(x), y)
    gp = torch.autograd.grad(lp, list(m.parameters()))
    xf = x.contiguous(memory_format=fast.memory_format)
    lf = F.cross_entropy(fast(xf), y)
    gf = torch.autograd.grad(lf, list(m.parameters()))
    assert lf.item() == pytest.approx(lp.item(), abs=1e-5)
    for (n, _), a, b in zip(m.named_parameters(), gp, gf):
        assert torch.allclose(a, b, rtol=1e-4, atol=1e-6 * max(1.0, a.abs().max().item())), n


@needs_kernels
def test_fused_first_layer_matches_float64_reference():
    if not conv1.available():
        pytest.skip("no C++ compiler")
    torch.manual_seed(3)
    x = torch.randint(0, 255, (5, 1, 32, 32, 32)).float() / 254
    x[:2, :, 20:] = 127 / 254                  # ties in constant regions
    c = torch.nn.Conv3d(1, 10, 3, padding=1)
    out = conv1.Fused1.apply(x, c.weight, c.bias)
    w = c.weight.detach().double().requires_grad_()
    b = c.bias.detach().double().requires_grad_()
    ref = F.relu(F.max_pool3d(F.conv3d(x.double(), w, b, padding=1), 2))
    assert torch.allclose(out.double(), ref, atol=2e-6)
    g = torch.randn(ref.shape, dtype=torch.float64)
    gr = torch.autograd.grad((ref * g).sum(), (w, b))
    go = torch.autograd.grad((out * g.float()).sum(), (c.weight, c.bias))
    for a, o in zip(gr, go):
        assert torch.allclose(o.double(), a, rtol=1e-5, atol=1e-6 * a.abs().max().item())


@needs_kernels
@pytest.mark.parametrize("cin,cout,side", [(10, 12, 16), (12, 8, 8), (1, 3, 4), (3, 5, 6)])
def test_sparse_block_backward_matches_float64_reference(cin, cout, side):
    """relu(max_pool3d(conv3d(x))) with the backward from the pooling positions: output and the
    gradients of x, weight and bias against float64 autograd (ties in a constant region, windows
    that ReLU zeroes); the input gradient is the same bytes on 1 and 2 threads."""
    if not pool_conv.available():
        pytest.skip("no C++ compiler")
    torch.manual_seed(cin * 100 + side)
    x = torch.randn(3, cin, side, side, side)
    x[0, :, :side // 2] = 0.25
    c = torch.nn.Conv3d(cin, cout, 3, padding=1)
    with torch.no_grad():
        c.bias -= 1.4 * c.weight.flatten(1).norm(dim=1)     # ReLU zeroes part of the windows
    xr = x.double().requires_grad_()
    w, b = (t.detach().double().requires_grad_() for t in (c.weight, c.bias))
    ref = F.relu(F.max_pool3d(F.conv3d(xr, w, b, padding=1), 2))
    assert 0.1 < (ref == 0).double().mean().item() < 0.9
    g = torch.randn(ref.shape, dtype=torch.float64)
    want = torch.autograd.grad((ref * g).sum(), (xr, w, b))
    threads = torch.get_num_threads()
    got = {}
    try:
        for t in (1, 2):
            torch.set_num_threads(t)
            xf = x.contiguous(memory_format=torch.channels_last_3d).requires_grad_()
            assert pool_conv.applies(xf, c)
            out = pool_conv.ConvPoolReLU.apply(xf, c.weight, c.bias)
            assert torch.allclose(out.double(), ref, atol=5e-6)
            got[t] = torch.autograd.grad((out * g.float()).sum(), (xf, c.weight, c.bias))
    finally:
        torch.set_num_threads(threads)
    for a, o in zip(want, got[2]):
        assert torch.allclose(o.double(), a, rtol=1e-5, atol=2e-6 * a.abs().max().item())
    assert got[1][0].numpy().tobytes() == got[2][0].numpy().tobytes()
    assert torch.allclose(got[1][1], got[2][1], rtol=1e-6, atol=1e-7)
    with torch.no_grad():
        assert not pool_conv.applies(x, c)                     # inference: the stock block
    assert not pool_conv.applies(x.requires_grad_(), torch.nn.Conv3d(cin, cout, 3, padding=1,
                                                                     stride=2))


@needs_kernels
def test_inference_kernel_matches_float64_reference():
    """The one-grid kernel (the whole stride-1 NBV-Net) against the plain network in float64, on
    grids with ties and constant regions; 1 and 2 threads give the same bytes; it repacks when the
    weights change; the probability input is quantised bit for bit as the shards are."""
    if not infer.available():
        pytest.skip("no C++ compiler")
    torch.manual_seed(5)
    m = NBVNet().eval()
    ref = NBVNet().eval().double()
    ref.load_state_dict(m.state_dict())
    rng = np.random.default_rng(2)
    q = rng.integers(0, 255, (32, 32, 32)).astype(np.float32) / 254
    q[20:] = 127 / 254
    grids = [q, np.full((32,) * 3, 0.5, np.float32), np.zeros((32,) * 3, np.float32),
             np.ones((32,) * 3, np.float32), rng.random((32, 32, 32)).astype(np.float32)]
    packed = infer.PackedNBVNet(m)
    fast = kernels.accelerate(m)
    with torch.no_grad():
        for g in grids:
            want = ref(torch.from_numpy(g).double()[None, None])[0].numpy()
            one, two = packed(g, threads=1), packed(g, threads=2)
            assert one.tobytes() == two.tobytes()
            np.testing.assert_allclose(one, want, rtol=1e-5, atol=1e-6 * max(1, abs(want).max()))
            got = fast(torch.from_numpy(g)[None, None])        # dispatches to the kernel
            assert got.shape == (1, 14) and np.array_equal(got[0].numpy(), one)
        before = fast(torch.from_numpy(q)[None, None]).clone()
        m.fc5.bias += 1.0                                     # repacked after an in-place change
        after = fast(torch.from_numpy(q)[None, None])
        assert torch.allclose(after, before + 1.0, atol=1e-5)
    p = rng.random((32, 32, 32))
    p.flat[:254] = (np.arange(254) + 0.5) / 254
    p.flat[300:310] = [-0.2, 1.3, 0.0, 1.0, 0.5, -1e-9, 1 + 1e-9, 0.25, 0.75, 1e-300]
    assert packed.from_prob(p).tobytes() == packed(dequantise(quantise(p))).tobytes()
    pickle.dumps(m)                       # nothing of the kernel is attached to the module
    torch.save(m, io.BytesIO())
    with pytest.raises(ValueError, match="stride-1"):
        infer.PackedNBVNet(NBVNet(stride=2))


@needs_kernels
def test_fused_leaky_dropout_kernel():
    """Keep rate 1 - p, the values and gradient of leaky_relu(x) * keep / (1 - p) for its own
    mask, fixed by the seed whatever the threads; bfloat16 rounds the float result once."""
    if not dropout.dropout_available():
        pytest.skip("no C++ compiler")
    torch.manual_seed(0)
    x = torch.randn(8, 32, 14, 14, 14).contiguous(memory_format=torch.channels_last_3d)
    x.requires_grad_()
    torch.manual_seed(1)
    y = dropout.LeakyDropout.apply(x, 0.2, 0.1)
    assert y.stride() == x.stride()
    keep = y != 0
    assert abs(keep.float().mean().item() - 0.8) < 4 * (0.16 / keep.numel()) ** 0.5
    ref = F.leaky_relu(x, 0.1) * keep * (1 / 0.8)
    assert torch.allclose(y, ref, rtol=1e-6, atol=0)
    g = torch.randn_like(y)
    (gy,) = torch.autograd.grad((y * g).sum(), x)
    (gr,) = torch.autograd.grad((ref * g).sum(), x)
    assert torch.allclose(gy, gr, rtol=1e-6, atol=0)
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(1)
        torch.manual_seed(1)
        y1 = dropout.LeakyDropout.apply(x, 0.2, 0.1)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(y1, y)
    xb = x.detach().bfloat16().requires_grad_()
    torch.manual_seed(1)
    yb = dropout.LeakyDropout.apply(xb, 0.2, 0.1)
    torch.manual_seed(1)
    yf = dropout.LeakyDropout.apply(xb.detach().float(), 0.2, 0.1)
    assert yb.dtype == torch.bfloat16 and torch.equal(yb, yf.bfloat16())
    drop = torch.nn.Dropout(0.3).train()
    h = torch.randn(2, 32, 14, 14, 14, requires_grad=True)
    torch.manual_seed(4)
    a = dropout.act_dropout(h, drop, 0.1)
    torch.manual_seed(4)
    assert torch.equal(a, dropout.LeakyDropout.apply(h, 0.3, 0.1))
    r = dropout.act_dropout(h, drop)
    assert (r >= 0).all() and not torch.signbit(r).any()
    assert torch.equal(dropout.act_dropout(h, drop.eval(), 0.1), F.leaky_relu(h, 0.1))


def test_small_batch_convolution_equals_the_layer():
    layer = torch.nn.Conv3d(10, 12, 3, padding=1)
    x = torch.rand(1, 10, 16, 16, 16)
    with torch.no_grad():
        assert torch.allclose(conv(x, layer), layer(x), atol=1e-5)


def _train_losses(model_cls, on: bool, steps: int = 4) -> list[float]:
    kernels.set_enabled(on)
    try:
        torch.manual_seed(2)
        m = _no_dropout(model_cls())
        fast = kernels.accelerate(m)
        fwd = fast or m
        opt = fast.optimizer("fp32", lr=1e-3) if fast else torch.optim.Adam(m.parameters(), 1e-3)
        x = torch.randint(0, 255, (16, 1, 32, 32, 32)).float() / 254
        y = torch.randint(0, 14, (16,))
        xs = x.contiguous(memory_format=fast.memory_format) if fast else x
        out = []
        for _ in range(steps):
            opt.zero_grad(set_to_none=True)
            loss = F.cross_entropy(fwd(xs), y)
            loss.backward()
            opt.step()
            out.append(loss.item())
        return out
    finally:
        kernels.set_enabled(None)


LOSS_TOL = 1e-4
"""Training losses of the two paths agree to this (absolute, dropout off: the fused dropout draws
other masks) over a few float32 Adam steps."""


@needs_kernels
@pytest.mark.parametrize("cls", [NBVNet, VoxNet, FCNet])
def test_both_paths_train_alike(cls):
    on, off = _train_losses(cls, True), _train_losses(cls, False)
    assert on == pytest.approx(off, abs=LOSS_TOL)


@needs_kernels
def test_nbvnet_training_gives_the_same_weights_on_one_and_two_threads():
    """Every kernel of NBV-Net's training step splits the batch and sums the parts in a fixed
    order (the input gradients per example), so one and two threads train the same weights."""
    if not (pool_conv.available() and conv1.available()):
        pytest.skip("no C++ compiler")
    threads = torch.get_num_threads()
    got = []
    try:
        for t in (1, 2):
            torch.set_num_threads(t)
            torch.manual_seed(0)
            m = NBVNet().train()
            fast = kernels.accelerate(m)
            opt = fast.optimizer("fp32", lr=1e-3)
            g = torch.Generator().manual_seed(1)
            for _ in range(3):
                x = (torch.rand(16, 1, 32, 32, 32, generator=g) > 0.6).float()
                y = torch.randint(0, 14, (16,), generator=g)
                opt.zero_grad(set_to_none=True)
                F.cross_entropy(fast(x.contiguous(memory_format=fast.memory_format)), y).backward()
                opt.step()
            got.append(m.state_dict())
    finally:
        torch.set_num_threads(threads)
    for k, v in got[0].items():
        assert torch.equal(v, got[1][k]), k


@needs_kernels
def test_both_paths_choose_the_same_views():
    """NetworkPlanner: the kernel path and the plain path pick the same class on varied grids."""
    from nbv.planning import NetworkPlanner, State

    torch.manual_seed(7)
    rng = np.random.default_rng(7)
    for cls in (NBVNet, VoxNet, FCNet):
        m = cls().eval()
        fast = NetworkPlanner(m, "n")
        with kernels.switched(False):
            plain = NetworkPlanner(m, "n")
        assert plain.path == "torch" and fast.path == "kernel"
        for _ in range(20):
            p = np.full((32, 32, 32), 0.5)
            p[rng.integers(0, 32, 500), rng.integers(0, 32, 500), rng.integers(0, 32, 500)] = 0.97
            p[:, :, :rng.integers(1, 20)] = 0.12
            st = State(p)
            np.testing.assert_allclose(fast.scores(st), plain.scores(st), rtol=1e-4, atol=1e-5)
            assert fast.select(st) == plain.select(st)


@needs_kernels
def test_planner_one_grid_kernel_is_the_accelerated_forward_bit_for_bit():
    """The planner's one-grid entry (a probability grid, quantised while copied in) gives the
    bytes of the accelerated forward on the quantised grid: one rule, two doors closed."""
    from nbv.planning import NetworkPlanner, State

    if not infer.available():
        pytest.skip("no C++ compiler")
    torch.manual_seed(8)
    m = NBVNet().eval()
    pl = NetworkPlanner(m, "n")
    assert pl._one_grid is not None and pl.path == "kernel"
    assert kernels.accelerate(NBVNet(stride=2)).grid_scorer() is None
    assert kernels.accelerate(VoxNet()).grid_scorer() is None
    fast = kernels.accelerate(m)
    rng = np.random.default_rng(8)
    for p in (rng.random((32, 32, 32)), np.full((32, 32, 32), 0.5)):
        with torch.no_grad():
            want = fast(torch.from_numpy(dequantise(quantise(p)))[None, None])[0].double().numpy()
        assert pl.scores(State(p)).tobytes() == want.tobytes()


@needs_kernels
def test_fast_decision_equals_the_plain_forward_on_the_recorded_grids():
    """The decision by the path the rule picks (``NetworkPlanner`` with the kernels on) against
    the plain PyTorch forward of the same module, on the recorded grids of
    tests/data/shipped_choices.npz: the shipped NBV-Net and a random one, scores equal to float32
    rounding and the same argmax (for the shipped one, the recorded choice)."""
    from pathlib import Path

    from nbv.planning import State
    from nbv.planning.network import NetworkPlanner, load_network

    repo = Path(__file__).resolve().parents[1]
    rec = np.load(repo / "tests" / "data" / "shipped_choices.npz")
    shipped = load_network(repo / "nbv" / "data" / "nbvnet.pt", "nbvnet").model
    torch.manual_seed(11)
    for m, choices in ((shipped, rec["choices"].tolist()), (NBVNet().eval(), None)):
        fast = NetworkPlanner(m, "n")
        assert fast.path == "kernel"
        got = []
        for g in rec["grids"]:
            prob = g / 254.0
            x = torch.from_numpy(dequantise(quantise(prob)))[None, None]
            with torch.no_grad():
                want = m(x)[0].double().numpy()
            s = fast.scores(State(prob))
            scale = max(1.0, float(np.abs(want).max()))
            np.testing.assert_allclose(s, want, rtol=1e-5, atol=2e-6 * scale)
            assert int(np.argmax(s)) == int(np.argmax(want))
            got.append(fast.select(State(prob)))
        if choices is not None:
            assert got == choices


@needs_kernels
def test_inference_kernel_builds_agree_bit_for_bit():
    """The 16-lane build (AVX-512's tiles and FC chunks; GCC lowers them to narrower vectors
    where the machine has none) and the 8-lane build (AVX2's) give the bytes of the build this
    machine uses: every output is summed in the same order whatever the vector width."""
    from nbv.kernels import build

    if not infer.available():
        pytest.skip("no C++ compiler")
    torch.manual_seed(12)
    m = NBVNet().eval()
    native = infer.PackedNBVNet(m)
    rng = np.random.default_rng(12)
    grids = [rng.random((32, 32, 32)), np.full((32, 32, 32), 0.5)]
    grids[1][8:20, 4:30, 10:12] = 0.97
    for lanes in (8, 16):
        try:
            lib = build.compile_library("nbvnet_infer", infer._LIB.source, (f"-DNBV_LN={lanes}",))
        except Exception as e:                 # a compiler without GCC's vector extensions
            pytest.skip(f"{lanes}-lane build: {e}")
        infer._declare(lib)
        assert lib.nbvnet_lanes() == lanes
        other = infer.PackedNBVNet(m, lib)
        for p in grids:
            assert other.from_prob(p, threads=2).tobytes() == native.from_prob(p, threads=1).tobytes()
