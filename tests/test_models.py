"""The plain models: output shapes, exact parameter counts, plain cross-entropy, init, dropout."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from nbv.io import NBVError
from nbv.geometry.viewsphere import class_positions, look_at
from nbv.models import FCNet, NBVNet, ViewNet, VoxNet, build, count_parameters, nbvnet_stride2


def loss_fn(logits, labels):
    return F.cross_entropy(logits, labels)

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
    # world conv 1*8*27+8; view convs 8*16*27+16, 16*32*27+32; fc (32*4^3 + 1 height)*128+128,
    # 128+1 (one logit per view, 14 views)
    "viewnet": 224 + 3_472 + 13_856 + 262_400 + 129,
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
                               "voxnet": 918_382, "fc": 50_360_114, "viewnet": 280_081}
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


def _fc_layers(m):
    return [x for x in m.modules() if isinstance(x, torch.nn.Linear)]


@pytest.mark.parametrize("name", ["nbvnet", "voxnet", "fc"])
def test_fc_init_glorot_and_kaiming_against_their_formulas(name):
    """Glorot-uniform: |w| <= sqrt(6 / (fan_in + fan_out)), std = that bound / sqrt(3);
    He-normal: std sqrt(2 / fan_in); biases 0 for both. The convs keep their own init."""
    torch.manual_seed(0)
    ref = build(name)
    torch.manual_seed(0)
    g = build(name, fc_init="glorot")
    torch.manual_seed(0)
    k = build(name, fc_init="kaiming")
    for lg, lk in zip(_fc_layers(g), _fc_layers(k)):
        fan_out, fan_in = lg.weight.shape
        bound = math.sqrt(6.0 / (fan_in + fan_out))
        assert lg.weight.abs().max().item() <= bound + 1e-7
        assert lg.weight.std().item() == pytest.approx(bound / math.sqrt(3), rel=0.15)
        assert lk.weight.std().item() == pytest.approx(math.sqrt(2.0 / fan_in), rel=0.15)
        assert (lg.bias == 0).all() and (lk.bias == 0).all()
    convs = [x for x in ref.modules() if isinstance(x, torch.nn.Conv3d)]
    for c, cg in zip(convs, [x for x in g.modules() if isinstance(x, torch.nn.Conv3d)]):
        assert torch.equal(c.weight, cg.weight)


def test_fc_init_default_is_pytorchs_and_draws_nothing_more():
    """``fc_init=default`` gives the same weights as a model built without it, and the random
    stream after it is the same (so every earlier seed still gives the same network)."""
    torch.manual_seed(3)
    a = NBVNet()
    after_a = torch.rand(1)
    torch.manual_seed(3)
    b = NBVNet(fc_init="default")
    assert torch.equal(torch.rand(1), after_a)
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.equal(pa, pb)
    bound = 1 / math.sqrt(1500)   # PyTorch's: uniform, 1/sqrt(fan_in)
    assert a.fc2.weight.abs().max().item() <= bound + 1e-7
    with pytest.raises(NBVError, match="model.fc_init='xavier'"):
        NBVNet(fc_init="xavier")


def test_dropout_is_the_drop_probability():
    m = NBVNet(dropout=0.3)
    assert m.drop.p == pytest.approx(0.3) and m.conv_drop.p == pytest.approx(0.3)
    assert NBVNet(conv_dropout=False).conv_drop.p == 0.0
    v = VoxNet()
    assert (v.drop1.p, v.drop2.p, v.drop3.p) == (0.2, 0.3, 0.4)


def test_unknown_model_name():
    with pytest.raises(NBVError, match="unknown model 'resnet'"):
        build("resnet")


def test_stride2_last_pool_on_a_1_cube():
    m = NBVNet(stride=2).eval()
    assert m.pool.ceil_mode
    x = torch.rand(2, 1, 32, 32, 32)
    for conv in (m.conv1, m.conv2, m.conv3):
        x = m.pool(F.relu(conv(x)))
    assert x.shape == (2, 8, 1, 1, 1)
    assert m(torch.rand(2, 1, 32, 32, 32)).shape == (2, 14)


def test_plain_models_do_not_import_the_kernels():
    import subprocess
    import sys

    code = ("import sys, nbv.models; assert not any(m.startswith('nbv.kernels') "
            "for m in sys.modules), sorted(m for m in sys.modules if m.startswith('nbv'))")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_numpy_forward_beside_the_module_equals_it_without_torch():
    """nbv.models_numpy: NBV-Net's forward in NumPy from the module's own weights gives its
    logits (float32 rounding: the order of the additions differs), and importing it (or the
    planner of `nbv plan` over it) pulls in no torch."""
    import subprocess
    import sys

    from nbv.models_numpy import NumpyNBVNet
    from nbv.planning.numpy_net import NumpyNBVNet as Reexported

    assert Reexported is NumpyNBVNet
    torch.manual_seed(2)
    m = NBVNet().eval()
    net = NumpyNBVNet.from_module(m)
    rng = np.random.default_rng(2)
    for g in (rng.random((32, 32, 32)).astype(np.float32), np.full((32,) * 3, 0.5, np.float32)):
        with torch.no_grad():
            want = m(torch.from_numpy(g)[None, None])[0].numpy()
        got = net.logits(g)
        assert got.dtype == np.float32
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)
        assert int(np.argmax(got)) == int(np.argmax(want))
    with pytest.raises(NBVError, match="stride-1"):
        NumpyNBVNet.from_module(NBVNet(stride=2))
    code = ("import sys, nbv.models_numpy, nbv.planning.numpy_net; "
            "assert 'torch' not in sys.modules")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_nbvnet_trains_under_bf16_autocast():
    """train.precision=bf16 with the plain NBV-Net: its first layer's gradient follows fp32's."""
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


def direct_view_frame(f: np.ndarray, rot: np.ndarray) -> np.ndarray:
    """The slow reference of ViewNet.views for one (S, S, S) map [x, y, z] and one camera ->
    world rotation: cell (depth, y, x) takes the map's cell holding the world point rot @ (x, y,
    depth) (normalised coordinates, cell centres), or 0 outside the cube."""
    s = f.shape[0]
    out = np.zeros_like(f)
    for d in range(s):
        for y in range(s):
            for x in range(s):
                c = (np.array([x, y, d]) + 0.5) / s * 2 - 1
                ijk = np.floor((rot @ c + 1) / 2 * s).astype(int)
                if ((ijk >= 0) & (ijk < s)).all():
                    out[d, y, x] = f[tuple(ijk)]
    return out


def test_viewnet_view_frames_against_a_direct_rotation():
    m = ViewNet()
    rng = np.random.default_rng(0)
    f = rng.random((2, 3, 8, 8, 8)).astype(np.float32)
    got = m.views(torch.from_numpy(f)).numpy().reshape(2, 14, 3, 8, 8, 8)
    for v in (0, 5, 13):
        rot = look_at(class_positions("even", 14, 0.4)[v])
        for b in range(2):
            for c in range(3):
                np.testing.assert_array_equal(got[b, v, c], direct_view_frame(f[b, c], rot))
    # the authors' view set gives other rotations
    a = ViewNet(classes="authors")
    assert not torch.allclose(a.rot, m.rot)
    np.testing.assert_allclose(a.rot[2].numpy(), look_at(class_positions("authors", 14, 0.4)[2]),
                               atol=1e-6)


def test_viewnet_sees_a_cell_on_its_optical_axis_at_the_near_or_far_side():
    """A cell between the object centre and camera v lies on v's optical axis (image centre) at
    negative depth (towards the camera); the cell opposite it at positive depth."""
    m = ViewNet()
    s = 16
    for v in (0, 7, 13):
        d = class_positions("even", 14, 1.0)[v]
        for sign in (1, -1):
            f = torch.zeros(1, 1, s, s, s)
            ijk = np.floor((sign * 0.6 * d + 1) / 2 * s).astype(int)
            f[0, 0, ijk[0], ijk[1], ijk[2]] = 1.0
            frame = m.views(f)[v, 0]
            hits = np.argwhere(frame.numpy() > 0)
            assert len(hits) >= 1
            c = (hits.mean(0) + 0.5) / s * 2 - 1            # (depth, y, x), normalised
            assert c[0] == pytest.approx(-0.6 * sign, abs=0.15)
            assert abs(c[1]) < 0.15 and abs(c[2]) < 0.15


def test_viewnet_heights_and_config_follow_the_view_sphere():
    from hydra import compose, initialize_config_dir

    from nbv.app import CONF_DIR
    from nbv.learn.loop import build_model
    from nbv.stages.train import model_spec

    m = ViewNet()
    np.testing.assert_allclose(m.height.numpy(), class_positions("even", 14, 1.0)[:, 2], atol=1e-6)
    with initialize_config_dir(config_dir=str(CONF_DIR), version_base="1.3"):
        cfg = compose("config", overrides=["model=viewnet", "viewsphere.classes=authors"])
    built = build_model(model_spec(cfg))
    assert isinstance(built, ViewNet)
    np.testing.assert_allclose(built.rot.numpy(), ViewNet(classes="authors").rot.numpy())
    with pytest.raises(NBVError, match="model.n_classes=12"):
        ViewNet(n_classes=12)
    # height=False: the same network without the height column of fc1, so with that column
    # zeroed the two give the same logits
    torch.manual_seed(0)
    flat = ViewNet(height=False).eval()
    assert count_parameters(flat) == EXPECTED_PARAMS["viewnet"] - 128
    full = ViewNet().eval()
    sd = {k: v.clone() for k, v in flat.state_dict().items()}
    sd["fc1.weight"] = torch.cat([sd["fc1.weight"], torch.zeros(128, 1)], 1)
    full.load_state_dict(sd)
    x = torch.rand(2, 1, 32, 32, 32)
    torch.testing.assert_close(full(x), flat(x))
    with torch.no_grad():
        full.fc1.weight[:, -1] = 1.0
    assert not torch.allclose(full(x), flat(x))


def test_one_registry_for_configs_models_figures_and_rules(tmp_path, monkeypatch):
    """nbv/networks.py is the one list of networks: every conf/model/*.yaml is registered with its
    _target_, MODELS builds each, the figures draw each in its own colour and marker, and the
    training rule's runtime and memory come from it; a config the registry lacks is refused."""
    import importlib

    from omegaconf import OmegaConf

    from nbv import figures, networks
    from nbv.models import MODELS

    names = networks.model_names()
    assert names == tuple(sorted(MODELS)) == tuple(sorted(networks.NETWORKS))
    for n in names:
        doc = OmegaConf.load(networks.CONF_MODEL / f"{n}.yaml")
        mod, cls = networks.NETWORKS[n].target.rsplit(".", 1)
        assert doc._target_ == networks.NETWORKS[n].target and hasattr(importlib.import_module(mod), cls)
        assert figures.COLORS[n] == networks.NETWORKS[n].color and figures.MARKERS[n]
    assert len({figures.COLORS[n] for n in names}) == len(names)
    assert networks.train_minutes("nbvnet", "quick") == 30
    assert networks.train_minutes("nbvnet", "paper-1a2b3c4d") == 900
    assert networks.train_mem_mb("fc") == 6000 and networks.train_mem_mb("nbvnet") == 4000
    # a config without a registry entry
    conf = tmp_path / "model"
    conf.mkdir()
    for p in networks.CONF_MODEL.glob("*.yaml"):
        (conf / p.name).write_text(p.read_text())
    (conf / "resnet.yaml").write_text("_target_: x.ResNet\nname: resnet\n")
    monkeypatch.setattr(networks, "CONF_MODEL", conf)
    networks.model_names.cache_clear()
    try:
        with pytest.raises(NBVError, match="resnet.yaml: network 'resnet' is not registered"):
            networks.model_names()
    finally:
        networks.model_names.cache_clear()
