"""Models: output shapes, exact parameter counts, plain cross-entropy, fast path == reference."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from nbv.io import NBVError
from nbv.models import (FCNet, NBVNet, VoxNet, build, conv1_pool_relu, count_parameters,
                        loss_fn, nbvnet_stride2)

# Hand-counted: weights + biases of every layer for a 1 x 32^3 input and 14 classes.
EXPECTED_PARAMS = {
    # conv 1*10*27+10, 10*12*27+12, 12*8*27+8; fc 512*1500+1500, 1500*500+500, 500*100+100,
    # 100*50+50, 50*14+14
    "nbvnet": 280 + 3252 + 2600 + 769_500 + 750_500 + 50_100 + 5_050 + 714,
    # same convs; flatten 8 (1^3 map): fc1 8*1500+1500
    "nbvnet_stride2": 280 + 3252 + 2600 + 13_500 + 750_500 + 50_100 + 5_050 + 714,
    # conv 32*125+32, 32*32*27+32; fc 6912*128+128, 128*14+14
    "voxnet": 4_032 + 27_680 + 884_864 + 1_806,
    # 32768*1500+1500, 1500*750+750, 750*100+100, 100*50+50, 50*14+14
    "fc": 49_153_500 + 1_125_750 + 75_100 + 5_050 + 714,
}


@pytest.mark.parametrize("name", list(EXPECTED_PARAMS))
def test_shapes_and_parameter_counts(name):
    torch.manual_seed(0)
    m = build(name).eval()
    assert count_parameters(m) == EXPECTED_PARAMS[name]
    out = m(torch.rand(3, 1, 32, 32, 32))
    assert out.shape == (3, 14) and out.dtype == torch.float32
    assert torch.isfinite(out).all()


def test_parameter_totals_are_the_expected_numbers():
    assert EXPECTED_PARAMS == {"nbvnet": 1_581_996, "nbvnet_stride2": 825_996,
                               "voxnet": 918_382, "fc": 50_360_114}
    assert NBVNet().flat == 512 and nbvnet_stride2().flat == 8


def test_outputs_are_logits_and_loss_is_plain_cross_entropy():
    torch.manual_seed(0)
    m = NBVNet().eval()
    logits = m(torch.rand(4, 1, 32, 32, 32))
    assert (logits < 0).any()            # no ReLU/softmax on the output
    assert not torch.allclose(logits.sum(1), torch.ones(4))
    y = torch.tensor([0, 3, 7, 13])
    manual = -(logits.log_softmax(1)[torch.arange(4), y]).mean()
    assert loss_fn(logits, y).item() == pytest.approx(manual.item(), rel=1e-6)
    # uniform logits give log(14), well below the double-softmax floor of the authors' code
    assert loss_fn(torch.zeros(2, 14), torch.tensor([1, 2])).item() == pytest.approx(math.log(14))
    big = torch.full((1, 14), -20.0)
    big[0, 5] = 20.0
    assert loss_fn(big, torch.tensor([5])).item() < 1e-6


def test_truncated_normal_init_and_default():
    torch.manual_seed(0)
    w = NBVNet(init="trunc_normal").conv2.weight
    assert w.abs().max() <= 0.2 + 1e-6 and 0.07 < w.std().item() < 0.1
    assert (NBVNet(init="trunc_normal").conv1.bias == 0).all()
    torch.manual_seed(0)
    wd = NBVNet(init="default").conv2.weight   # Kaiming-uniform bound 1/sqrt(270)
    assert wd.abs().max() <= 1 / math.sqrt(270) + 1e-6
    with pytest.raises(NBVError, match="init"):
        NBVNet(init="xavier")


def test_dropout_is_the_drop_probability():
    m = NBVNet(dropout=0.3)
    assert m.drop.p == pytest.approx(0.3) and m.conv_drop.p == pytest.approx(0.3)
    assert NBVNet(conv_dropout=False).conv_drop.p == 0.0
    v = VoxNet()
    assert (v.drop1.p, v.drop2.p, v.drop3.p) == (0.2, 0.3, 0.4)


def test_unknown_model_name():
    with pytest.raises(NBVError, match="unknown model 'resnet'"):
        build("resnet")


def test_fused_first_layer_equals_conv_pool_relu():
    torch.manual_seed(0)
    x = torch.randint(0, 255, (6, 1, 32, 32, 32)).float() / 254
    x[:3, :, :12] = 127 / 254                  # constant regions: ties inside pooling windows
    conv = torch.nn.Conv3d(1, 10, 3, padding=1)
    w = conv.weight.detach().double().requires_grad_()
    b = conv.bias.detach().double().requires_grad_()
    ref = F.relu(F.max_pool3d(F.conv3d(x.double(), w, b, padding=1), 2))
    out = conv1_pool_relu(x.double(), w, b)
    assert out.shape == ref.shape == (6, 10, 16, 16, 16)
    assert torch.allclose(out, ref, atol=1e-12)
    g = torch.randn_like(ref)
    gr = torch.autograd.grad((ref * g).sum(), (w, b))
    go = torch.autograd.grad((out * g).sum(), (w, b))
    for a, c in zip(gr, go):
        assert torch.allclose(a, c, rtol=1e-10, atol=1e-10)
    # float32, the training dtype
    out32 = conv1_pool_relu(x, conv.weight, conv.bias)
    ref32 = F.relu(F.max_pool3d(conv(x), 2))
    assert torch.allclose(out32, ref32, atol=1e-5)


@pytest.mark.parametrize("cls,kw", [(NBVNet, {}), (NBVNet, {"stride": 2}), (VoxNet, {}),
                                    (FCNet, {})])
def test_fast_path_equals_reference(cls, kw):
    """Same weights, same input: outputs, loss and every gradient agree (float64, dropout off)."""
    torch.manual_seed(1)
    fast = cls(fast=True, **kw).double()
    ref = cls(fast=False, **kw).double()
    ref.load_state_dict(fast.state_dict())
    for m in (fast, ref):
        for mod in m.modules():
            if isinstance(mod, torch.nn.Dropout):
                mod.p = 0.0
    x = (torch.randint(0, 255, (4, 1, 32, 32, 32)).double() / 254)
    xf = x.contiguous(memory_format=torch.channels_last_3d)
    y = torch.tensor([0, 5, 9, 13])
    lf, lr = loss_fn(fast(xf), y), loss_fn(ref(x), y)
    assert lf.item() == pytest.approx(lr.item(), abs=1e-10)
    lf.backward()
    lr.backward()
    for (n, p), q in zip(fast.named_parameters(), ref.parameters()):
        assert torch.allclose(p.grad, q.grad, rtol=1e-8, atol=1e-10), n


def test_fast_path_float32_training_steps_match_reference():
    """A few fp32 Adam steps of the fast NBV-Net follow the reference's losses (dropout off: the
    fast path draws its masks with its own generator, tested in test_fused_leaky_dropout_kernel)."""
    torch.manual_seed(2)
    fast, ref = NBVNet(fast=True, dropout=0.0), NBVNet(fast=False, dropout=0.0)
    ref.load_state_dict(fast.state_dict())
    opts = [torch.optim.Adam(m.parameters(), 1e-3) for m in (fast, ref)]
    x = torch.randint(0, 255, (16, 1, 32, 32, 32)).float() / 254
    y = torch.randint(0, 14, (16,))
    for step in range(4):
        losses = []
        for m, o in zip((fast, ref), opts):
            o.zero_grad(set_to_none=True)
            loss = loss_fn(m(x), y)
            loss.backward()
            o.step()
            losses.append(loss.item())
        assert losses[0] == pytest.approx(losses[1], abs=1e-4)


def test_stride2_last_pool_on_a_1_cube():
    m = NBVNet(stride=2).eval()
    assert m.pool.ceil_mode
    assert m.features(torch.rand(2, 1, 32, 32, 32)).shape == (2, 8, 1, 1, 1)


def test_c_kernel_first_layer_matches_float64_reference():
    from nbv import train_kernels

    if not train_kernels.available():
        pytest.skip("no C++ compiler: the PyTorch space-to-depth path is used instead")
    torch.manual_seed(3)
    x = torch.randint(0, 255, (5, 1, 32, 32, 32)).float() / 254
    x[:2, :, 20:] = 127 / 254                  # ties in constant regions
    conv = torch.nn.Conv3d(1, 10, 3, padding=1)
    out = conv1_pool_relu(x, conv.weight, conv.bias)      # C kernel
    w = conv.weight.detach().double().requires_grad_()
    b = conv.bias.detach().double().requires_grad_()
    ref = F.relu(F.max_pool3d(F.conv3d(x.double(), w, b, padding=1), 2))
    assert torch.allclose(out.double(), ref, atol=2e-6)
    g = torch.randn(ref.shape, dtype=torch.float64)
    gr = torch.autograd.grad((ref * g).sum(), (w, b))
    go = torch.autograd.grad((out * g.float()).sum(), (conv.weight, conv.bias))
    for a, c in zip(gr, go):
        assert torch.allclose(c.double(), a, rtol=1e-5, atol=1e-4 * a.abs().max().item() * 1e-2)
    # the same through the model, and single-grid inference
    m = NBVNet().eval()
    ref_m = NBVNet(fast=False).eval()
    ref_m.load_state_dict(m.state_dict())
    with torch.no_grad():
        assert torch.allclose(m(x[:1]), ref_m(x[:1]), atol=1e-5)


def test_inference_kernel_matches_float64_reference():
    """The one-grid C kernel (the whole stride-1 NBV-Net) against the stock network in float64,
    on grids with ties and constant regions; 1 and 2 threads give the same bytes; it repacks when
    the weights change; batches, training mode and grads keep the PyTorch path."""
    from nbv import infer_kernels

    if not infer_kernels.available():
        pytest.skip("no C++ compiler: single-grid inference uses the PyTorch path")
    torch.manual_seed(5)
    m = NBVNet().eval()
    ref = NBVNet(fast=False).eval().double()
    ref.load_state_dict(m.state_dict())
    rng = np.random.default_rng(2)
    q = rng.integers(0, 255, (32, 32, 32)).astype(np.float32) / 254
    q[20:] = 127 / 254                              # uniformly unknown slab: exact ties
    grids = [q, np.full((32,) * 3, 0.5, np.float32), np.zeros((32,) * 3, np.float32),
             np.ones((32,) * 3, np.float32), rng.random((32, 32, 32)).astype(np.float32)]
    packed = infer_kernels.PackedNBVNet(m)
    with torch.no_grad():
        for g in grids:
            want = ref(torch.from_numpy(g).double()[None, None])[0].numpy()
            one, two = packed(g, threads=1), packed(g, threads=2)
            assert one.tobytes() == two.tobytes()
            np.testing.assert_allclose(one, want, rtol=1e-5, atol=1e-6 * max(1, abs(want).max()))
            got = m(torch.from_numpy(g)[None, None])      # the module dispatches to the kernel
            assert got.shape == (1, 14) and np.array_equal(got[0].numpy(), one)
        # weights changed in place: the module's cached packing is refreshed
        before = m(torch.from_numpy(q)[None, None]).clone()
        m.fc5.bias += 1.0
        after = m(torch.from_numpy(q)[None, None])
        assert torch.allclose(after, before + 1.0, atol=1e-5)
        # a batch of 2 does not take the kernel but agrees with it
        b = m(torch.from_numpy(np.stack([q, grids[4]]))[:, None])
        assert torch.allclose(b[0], after[0], rtol=1e-4, atol=1e-5)
    # probabilities in, quantised on the way exactly as nbv.shards does (ties, out of range)
    from nbv.shards import dequantise, quantise

    p = rng.random((32, 32, 32))
    p.flat[:254] = (np.arange(254) + 0.5) / 254            # exact .5 codes: round half to even
    p.flat[300:310] = [-0.2, 1.3, 0.0, 1.0, 0.5, -1e-9, 1 + 1e-9, 0.25, 0.75, 1e-300]
    assert packed.from_prob(p).tobytes() == packed(dequantise(quantise(p))).tobytes()
    assert not m._one_grid_kernel(torch.zeros(2, 1, 32, 32, 32))
    import io
    import pickle

    pickle.dumps(m)                     # the packed kernel state is kept off the module
    buf = io.BytesIO()
    torch.save(m, buf)                  # (mlflow.pytorch.log_model pickles the whole module)
    assert not m.train()._one_grid_kernel(torch.zeros(1, 1, 32, 32, 32))
    with pytest.raises(ValueError, match="stride-1"):
        infer_kernels.PackedNBVNet(NBVNet(stride=2))


def test_fused_leaky_dropout_kernel():
    """VoxNet's fused leaky ReLU + dropout: keep rate 1 - p, the values and gradient of
    leaky_relu(x) * keep / (1 - p) for its own mask, fixed by the seed whatever the threads."""
    from nbv import train_kernels as tk

    if not tk.dropout_available():
        pytest.skip("no C++ compiler: PyTorch's dropout is used")
    torch.manual_seed(0)
    x = torch.randn(8, 32, 14, 14, 14).contiguous(memory_format=torch.channels_last_3d)
    x.requires_grad_()
    torch.manual_seed(1)
    y = tk.LeakyDropout.apply(x, 0.2, 0.1)
    assert y.stride() == x.stride()
    keep = y != 0
    n = keep.numel()
    assert abs(keep.float().mean().item() - 0.8) < 4 * (0.16 / n) ** 0.5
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
        y1 = tk.LeakyDropout.apply(x, 0.2, 0.1)
    finally:
        torch.set_num_threads(threads)
    assert torch.equal(y1, y)
    torch.manual_seed(2)
    assert not torch.equal(tk.LeakyDropout.apply(x, 0.2, 0.1), y)
    # bfloat16 (autocast): the same mask, the float result rounded once to nearest even
    xb = x.detach().bfloat16().requires_grad_()
    torch.manual_seed(1)
    yb = tk.LeakyDropout.apply(xb, 0.2, 0.1)
    torch.manual_seed(1)
    yf = tk.LeakyDropout.apply(xb.detach().float(), 0.2, 0.1)
    assert yb.dtype == torch.bfloat16 and torch.equal(yb, yf.bfloat16())
    gb = g.bfloat16()
    (gxb,) = torch.autograd.grad((yb.float() * gb.float()).sum(), xb)
    want = (gb.float() * torch.where(yf != 0, torch.where(xb.detach().float() > 0, 1.25, 0.125),
                                     0.0)).bfloat16()
    assert torch.allclose(gxb.float(), want.float(), rtol=1e-2, atol=0)
    # the models' dispatch: training mode, a rate, float32/bfloat16 with a gradient
    from nbv.models import act_dropout

    drop = torch.nn.Dropout(0.3).train()
    h = torch.randn(2, 32, 14, 14, 14, requires_grad=True)
    torch.manual_seed(4)
    a = act_dropout(h, drop, 0.1)
    torch.manual_seed(4)
    assert torch.equal(a, tk.LeakyDropout.apply(h, 0.3, 0.1))
    r = act_dropout(h, drop)                                  # slope 0: ReLU, no -0.0
    assert (r >= 0).all() and not torch.signbit(r).any()
    assert torch.equal(act_dropout(h, drop.eval(), 0.1), F.leaky_relu(h, 0.1))
    assert torch.equal(act_dropout(h, torch.nn.Dropout(0.0).train()), F.relu(h))
    torch.manual_seed(4)
    ref = F.dropout(F.leaky_relu(h.double(), 0.1), 0.3, True)
    torch.manual_seed(4)
    assert torch.equal(act_dropout(h.double(), drop.train(), 0.1), ref)   # float64: PyTorch's


def test_nbvnet_trains_under_bf16_autocast():
    """train.precision=bf16 with NBV-Net: the space-to-depth first layer's backward runs in the
    dtype its forward ran in, and its gradient follows fp32's."""
    torch.manual_seed(0)
    m = NBVNet(dropout=0.0).train()
    x = (torch.randint(0, 255, (8, 1, 32, 32, 32)).float() / 254).contiguous(
        memory_format=torch.channels_last_3d)
    y = torch.randint(0, 14, (8,))
    grads, losses = {}, {}
    for prec in ("fp32", "bf16"):
        m.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=prec == "bf16"):
            out = m(x)
        loss = loss_fn(out.float(), y)
        loss.backward()
        grads[prec], losses[prec] = m.conv1.weight.grad.clone(), loss.item()
    assert grads["bf16"].dtype == torch.float32 and torch.isfinite(grads["bf16"]).all()
    assert losses["bf16"] == pytest.approx(losses["fp32"], abs=0.02)
    # bf16 rounding also moves some max-pool winners, so the directions agree only roughly
    cos = F.cosine_similarity(grads["fp32"].flatten(), grads["bf16"].flatten(), dim=0)
    assert cos > 0.9, float(cos)
