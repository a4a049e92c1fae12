"""ResNet encoders, DepthNet / PoseNet shapes and conventions, the inference copy, ImageNet
weight loading."""
import pytest
import torch
from torch import nn

from stages.depth.geometry import compose, invert, pose_from_axis_angle
from stages.depth import fused_inference
from stages.depth.fused_inference import PREPACKED_OPS, DispHead, FusedConv, InferenceDepthNet
from stages.depth.nets import (
    DepthNet,
    PoseNet,
    UpConv,
    check_input_size,
    disp_to_depth,
    subpixel_kernel,
)
from stages.depth.resnet import ResNetEncoder, WeightLoadError, load_imagenet_weights


def _randomise_bn(module: nn.Module) -> None:
    """Non-trivial eval statistics, so folding BatchNorm is actually exercised."""
    g = torch.Generator().manual_seed(5)
    for m in module.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.copy_(torch.rand(m.num_features, generator=g) - 0.5)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.bias.data.copy_(torch.rand(m.num_features, generator=g) * 0.4 - 0.2)


# --- encoder ------------------------------------------------------------------------------

@pytest.mark.parametrize("layers,width,channels", [
    (18, 1.0, (64, 64, 128, 256, 512)),
    (34, 0.25, (16, 16, 32, 64, 128)),
    (50, 0.25, (16, 64, 128, 256, 512)),
])
def test_encoder_channels_and_strides(layers, width, channels):
    enc = ResNetEncoder(layers, width=width)
    assert enc.num_ch_enc == channels
    feats = enc(torch.rand(1, 3, 64, 96))
    assert [tuple(f.shape) for f in feats] == [
        (1, c, 64 // 2 ** (i + 1), 96 // 2 ** (i + 1)) for i, c in enumerate(channels)
    ]


def test_encoder_normalises_inside_and_has_no_maxpool():
    enc = ResNetEncoder(18, width=0.25)
    assert not any(isinstance(m, nn.MaxPool2d) for m in enc.modules())
    assert isinstance(enc.layer1[0].act, nn.LeakyReLU)
    assert isinstance(ResNetEncoder(18, width=0.25, activation="relu").layer1[0].act, nn.ReLU)
    # a constant 0.45 input normalises to exactly 0: the stem sees zeros
    enc.eval()
    with torch.no_grad():
        f0 = enc(torch.full((1, 3, 32, 32), 0.45))[0]
        ref = enc.relu(enc.bn1(torch.zeros_like(f0)))
    assert torch.allclose(f0, ref)


def test_encoder_exceptions():
    with pytest.raises(ValueError, match="num_layers must be one of"):
        ResNetEncoder(101)
    with pytest.raises(ValueError, match="width must be > 0"):
        ResNetEncoder(18, width=0)
    with pytest.raises(ValueError, match="activation must be"):
        ResNetEncoder(18, activation="gelu")
    with pytest.raises(ValueError, match=r"expects \(B, 6, H, W\)"):
        ResNetEncoder(18, width=0.25, in_channels=6)(torch.rand(1, 3, 32, 32))


# --- depth net ----------------------------------------------------------------------------

@pytest.mark.parametrize("layers,width,scales", [(18, 0.25, 5), (34, 0.125, 4), (50, 0.125, 1)])
def test_depthnet_output_shapes_and_range(layers, width, scales):
    net = DepthNet(layers, width=width, num_scales=scales)
    with torch.no_grad():
        disps = net(torch.rand(2, 3, 64, 96))
    assert len(disps) == scales
    for s, d in enumerate(disps):
        assert d.shape == (2, 1, 64 // 2**s, 96 // 2**s)
        assert float(d.min()) >= 0.0 and float(d.max()) <= 1.0


def test_depthnet_and_posenet_train_backward():
    depth, pose = DepthNet(18, width=0.125, num_scales=2).train(), PoseNet(18, width=0.125).train()
    disps = depth(torch.rand(2, 3, 64, 64))
    T = pose.pose(torch.rand(2, 3, 64, 64), torch.rand(2, 3, 64, 64), -1)
    (sum(d.mean() for d in disps) + T[:, :3].sum()).backward()
    for name, p in [*depth.named_parameters(), *pose.named_parameters()]:
        assert p.grad is not None, name


def test_depthnet_release_decoder_channels_at_width_1():
    net = DepthNet(18, width=1.0, num_scales=5)
    assert net.decoder.channels == (64, 64, 128, 256, 512)
    assert DepthNet(18, width=0.5).decoder.channels == (32, 32, 64, 128, 256)
    assert DepthNet(18, width=0.5, decoder_channels=(8, 8, 8, 8, 8)).decoder.channels == (8,) * 5


def test_depthnet_size_must_be_multiple_of_32():
    net = DepthNet(18, width=0.125)
    with pytest.raises(ValueError, match=r"multiples of 32 and at least 64, got 60x96 \(e.g. use 64x96\)"):
        net(torch.rand(1, 3, 60, 96))
    with pytest.raises(ValueError, match=r"got 64x100 \(e.g. use 64x96\)"):
        check_input_size(64, 100)
    # 32 is a multiple of the stride, but the decoder's reflect padding at 1/32 needs 2 pixels:
    # the size check names it instead of a padding error from deep inside the decoder
    with pytest.raises(ValueError, match=r"at least 64, got 32x64 \(e.g. use 64x64\)"):
        net(torch.rand(1, 3, 32, 64))
    check_input_size(64, 64)
    net(torch.rand(1, 3, 64, 64))
    with pytest.raises(ValueError, match="num_scales must be in 1..5"):
        DepthNet(18, width=0.125, num_scales=6)


def test_disp_to_depth_known_values():
    d = disp_to_depth(torch.tensor([0.0, 1.0, 0.5]))
    assert torch.allclose(d, torch.tensor([100.0, 0.1, 1 / (0.01 + 9.99 * 0.5)]))
    with pytest.raises(ValueError, match="min_depth < max_depth"):
        disp_to_depth(torch.rand(3), 10.0, 1.0)


def test_subpixel_kernel_known_values():
    # a single tap at the centre of the 3x3 kernel: every output pixel copies its low-res
    # parent, so the 4x4 kernel's rows/cols 1 and 2 (one per parity) carry it
    w = torch.zeros(1, 1, 3, 3)
    w[0, 0, 1, 1] = 1.0
    k = subpixel_kernel(w)
    expected = torch.zeros(1, 1, 4, 4)
    expected[0, 0, 1:3, 1:3] = 1.0
    assert torch.equal(k, expected)
    # total weight is preserved per output parity: each 2x2 phase sums to sum(w)
    w = torch.rand(2, 3, 3, 3)
    k = subpixel_kernel(w)
    for a in (0, 1):
        for b in (0, 1):
            assert torch.allclose(k[:, :, a::2, b::2].sum(dim=(2, 3)), w.sum(dim=(2, 3)).T)
    with pytest.raises(ValueError, match=r"\(Cout, Cin, 3, 3\)"):
        subpixel_kernel(torch.rand(2, 3, 5, 5))


def test_subpixel_upconv_equals_upsample_then_conv():
    torch.manual_seed(2)
    literal = UpConv(5, 3, subpixel=False)
    fast = UpConv(5, 3, subpixel=True)
    fast.load_state_dict(literal.state_dict())  # same parameters either way
    x = torch.randn(2, 5, 4, 7, requires_grad=True)
    ref = literal(x)
    assert ref.shape == (2, 3, 8, 14)
    assert torch.allclose(fast(x), ref, atol=1e-5)
    assert torch.allclose(fast(x.contiguous(memory_format=torch.channels_last)), ref, atol=1e-5)
    deconv = fast.to_transposed()
    assert deconv.weight.shape == (5, 3, 4, 4)
    frozen = nn.functional.leaky_relu(deconv(nn.functional.pad(x, (1, 1, 1, 1), mode="replicate")), 0.01)
    assert torch.allclose(frozen, ref, atol=1e-5)
    # gradients agree too (it trains the same parameters)
    g = torch.randn_like(ref)
    ga = torch.autograd.grad((fast(x) * g).sum(), [x, fast.conv.weight, fast.conv.bias])
    gb = torch.autograd.grad((ref * g).sum(), [x, literal.conv.weight, literal.conv.bias])
    for p, q in zip(ga, gb):
        assert torch.allclose(p, q, atol=1e-4)


def test_subpixel_upconv_gradcheck():
    up = UpConv(2, 2, subpixel=True).double()
    x = torch.randn(1, 2, 3, 4, dtype=torch.float64, requires_grad=True)
    w = up.conv.weight.detach().clone().requires_grad_(True)
    b = up.conv.bias.detach().clone().requires_grad_(True)

    def f(x, w, b):
        return torch.func.functional_call(up, {"conv.weight": w, "conv.bias": b}, (x,))

    assert torch.autograd.gradcheck(f, (x, w, b))


def test_depthnet_literal_and_subpixel_agree():
    literal = DepthNet(18, width=0.125, subpixel_upconv=False).eval()
    fast = DepthNet(18, width=0.125, subpixel_upconv=True).eval()
    fast.load_state_dict(literal.state_dict())
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        for a, b in zip(literal(x), fast(x)):
            assert torch.allclose(a, b, atol=1e-5)


@pytest.mark.parametrize("layers", [18, 50])
def test_inference_copy_matches_eval_mode(layers):
    net = DepthNet(layers, width=0.125, num_scales=5)
    _randomise_bn(net)
    net.train()
    x = torch.rand(1, 3, 64, 96)
    fast = net.fuse_for_inference(scales=(0, 3))
    assert net.training, "fuse_for_inference must not touch the source network"
    assert any(isinstance(m, nn.BatchNorm2d) for m in net.modules())
    assert not any(isinstance(m, nn.BatchNorm2d) for m in fast.modules())
    net.eval()
    with torch.no_grad():
        ref = net(x)
    out = fast(x)
    assert len(out) == 2
    assert torch.allclose(out[0], ref[0], atol=1e-5) and torch.allclose(out[1], ref[3], atol=1e-5)
    assert out[0].is_contiguous()
    # every variant computes the same function; train() cannot switch it out of eval
    for channels_last in (False, True):
        for prepack in (False, True):
            variant = InferenceDepthNet(net, scales=(0,), channels_last=channels_last, prepack=prepack)
            assert torch.allclose(variant(x)[0], ref[0], atol=1e-5), (channels_last, prepack)
    assert not fast.train().training


@pytest.mark.parametrize("prepack", [False, True])
def test_fused_conv_matches_reference(prepack):
    if prepack and not PREPACKED_OPS:
        pytest.skip("oneDNN prepacked convolution ops not available in this torch build")
    torch.manual_seed(4)
    x = torch.randn(2, 6, 9, 11).contiguous(memory_format=torch.channels_last)
    conv = nn.Conv2d(6, 5, 3, padding=1, padding_mode="reflect")
    out = FusedConv(conv, "leaky_relu", prepack=prepack)(x)
    assert torch.allclose(out, nn.functional.leaky_relu(conv(x), 0.01), atol=1e-5)
    strided = nn.Conv2d(6, 4, 1, stride=2, bias=False)
    assert torch.allclose(FusedConv(strided, None, prepack=prepack)(x), strided(x), atol=1e-5)
    res = torch.randn(2, 5, 9, 11).contiguous(memory_format=torch.channels_last)
    plain = nn.Conv2d(6, 5, 3, padding=1)
    acts = (("relu", torch.relu), ("leaky_relu", lambda t: nn.functional.leaky_relu(t, 0.01)), (None, lambda t: t))
    for act, fn in acts:
        got = FusedConv(plain, act, prepack=prepack)(x, residual=res)
        assert torch.allclose(got, fn(plain(x) + res), atol=1e-5), act
    deconv = nn.ConvTranspose2d(6, 3, 4, stride=2, padding=3)
    ref = nn.functional.leaky_relu(deconv(nn.functional.pad(x, (1, 1, 1, 1), mode="replicate")), 0.01)
    got = FusedConv(deconv, "leaky_relu", pre_pad=(1, 1, 1, 1), prepack=prepack)(x)
    assert got.shape == (2, 3, 18, 22) and torch.allclose(got, ref, atol=1e-5)
    with pytest.raises(ValueError, match="act must be None, 'relu' or 'leaky_relu'"):
        FusedConv(conv, "elu")


def test_disp_head_matches_conv_then_sigmoid():
    torch.manual_seed(6)
    conv = nn.Conv2d(7, 1, 3, padding=1, padding_mode="reflect")
    x = torch.randn(2, 7, 6, 10).contiguous(memory_format=torch.channels_last)
    assert torch.allclose(DispHead(conv)(x), torch.sigmoid(conv(x)), atol=1e-6)
    with pytest.raises(ValueError, match="one output channel"):
        DispHead(nn.Conv2d(7, 2, 3, padding=1))


@pytest.mark.skipif(not fused_inference.bf16_supported(), reason="this CPU has no native bfloat16 (AVX512-BF16 / AMX)")
@pytest.mark.parametrize("prepack", [False, True])
def test_bfloat16_inference_copy_is_close_to_float32(prepack):
    torch.manual_seed(3)
    net = DepthNet(18, width=0.25, num_scales=4)
    _randomise_bn(net)
    x = torch.rand(2, 3, 64, 96)
    ref = net.fuse_for_inference(scales=(0, 2), prepack=prepack)(x)
    out = net.fuse_for_inference(scales=(0, 2), prepack=prepack, dtype=torch.bfloat16)(x)
    for a, b in zip(out, ref):
        assert a.dtype == torch.float32 and a.shape == b.shape and a.is_contiguous()
        rel = (a - b).abs() / b.abs()
        assert float(rel.max()) < 0.02 and float(rel.mean()) < 0.005  # bfloat16's 8-bit mantissa
        assert not torch.equal(a, b)  # it did compute in bfloat16


def test_bfloat16_is_refused_where_the_cpu_would_emulate_it(monkeypatch):
    net = DepthNet(18, width=0.125, num_scales=2)
    monkeypatch.setattr(fused_inference, "bf16_supported", lambda: False)
    with pytest.raises(ValueError, match="no native bfloat16"):
        net.fuse_for_inference(dtype=torch.bfloat16)
    with pytest.raises(ValueError, match="dtype must be one of"):
        net.fuse_for_inference(dtype=torch.float16)
    # float32 is untouched by the check
    assert net.fuse_for_inference().dtype == torch.float32


def test_inference_copy_exceptions():
    net = DepthNet(18, width=0.125, num_scales=2)
    with pytest.raises(ValueError, match="scales must be a non-empty subset of 0..1"):
        net.fuse_for_inference(scales=(2,))
    with pytest.raises(ValueError, match="multiples of 32"):
        net.fuse_for_inference()(torch.rand(1, 3, 40, 64))


# --- pose net -----------------------------------------------------------------------------

def test_posenet_shapes_and_small_initial_motion():
    net = PoseNet(18, width=0.125)
    with torch.no_grad():
        aa, t = net(torch.rand(3, 6, 64, 96))
    assert aa.shape == (3, 3) and t.shape == (3, 3)
    assert float(aa.abs().max()) < 0.1 and float(t.abs().max()) < 0.1  # outputs are x 0.01
    with torch.no_grad():
        T = net.pose(torch.rand(3, 3, 64, 96), torch.rand(3, 3, 64, 96), 1)
    assert T.shape == (3, 4, 4)
    assert torch.allclose(T[:, 3], torch.tensor([0.0, 0.0, 0.0, 1.0]).expand(3, 4))


class _StubPose(PoseNet):
    """Returns a fixed motion M (earlier -> later) and records the pair it was fed."""

    def __init__(self, aa, t):
        super().__init__(18, width=0.0625)
        self.aa, self.t, self.pairs = aa, t, []

    def forward(self, pair):
        self.pairs.append(pair)
        return self.aa.expand(pair.shape[0], 3), self.t.expand(pair.shape[0], 3)


def test_posenet_pose_is_target_to_source_for_both_directions():
    aa, t = torch.tensor([[0.02, -0.01, 0.03]]), torch.tensor([[0.1, 0.0, 0.5]])
    M = pose_from_axis_angle(aa, t)  # the stub's "earlier -> later" motion
    net = _StubPose(aa, t)
    tgt, prev, nxt = torch.zeros(1, 3, 32, 32), torch.ones(1, 3, 32, 32), torch.full((1, 3, 32, 32), 0.5)
    T_next = net.pose(tgt, nxt, +1)
    assert torch.equal(net.pairs[-1], torch.cat([tgt, nxt], 1))  # [I0, I+1]
    assert torch.allclose(T_next, M, atol=1e-6)  # target (earlier) -> source (later)
    T_prev = net.pose(tgt, prev, -1)
    assert torch.equal(net.pairs[-1], torch.cat([prev, tgt], 1))  # [I-1, I0]
    assert torch.allclose(T_prev, invert(M), atol=1e-6)  # M is source -> target: inverted
    # a constant-velocity camera: going back then forward is the identity
    assert torch.allclose(compose(T_prev, T_next), torch.eye(4)[None], atol=1e-6)
    with pytest.raises(ValueError, match="frame_id must be non-zero"):
        net.pose(tgt, nxt, 0)


# --- ImageNet weights ---------------------------------------------------------------------

def _torchvision_like_state(layers: int) -> dict:
    """A state dict with torchvision's key names for resnet<layers> (which has no
    layer1.0.downsample for the basic-block nets, and an fc head)."""
    enc = ResNetEncoder(layers, width=1.0)
    _randomise_bn(enc)
    state = {k: v.clone() for k, v in enc.state_dict().items()}
    if layers in (18, 34):
        state = {k: v for k, v in state.items() if not k.startswith("layer1.0.downsample.")}
    state["fc.weight"] = torch.zeros(1000, enc.num_ch_enc[-1])
    state["fc.bias"] = torch.zeros(1000)
    return state


def test_load_imagenet_weights_resnet18(tmp_path):
    state = _torchvision_like_state(18)
    path = tmp_path / "resnet18.pth"
    torch.save(state, path)
    enc = ResNetEncoder(18)
    info = load_imagenet_weights(enc, path)
    own = enc.state_dict()
    for k, v in state.items():
        if not k.startswith("fc."):
            assert torch.equal(own[k], v), k
    assert info["ignored"] == ["fc.bias", "fc.weight"]
    assert info["kept_init"] and all(k.startswith("layer1.0.downsample.") for k in info["kept_init"])
    assert info["loaded"] == len(state) - 2


def test_load_imagenet_weights_six_channel_stem(tmp_path):
    state = _torchvision_like_state(50)
    path = tmp_path / "resnet50.pth"
    torch.save(state, path)
    enc = ResNetEncoder(50, in_channels=6, activation="relu")
    info = load_imagenet_weights(enc, path)
    w = enc.conv1.weight
    assert w.shape[1] == 6
    assert torch.allclose(w[:, :3], state["conv1.weight"] / 2) and torch.allclose(w[:, 3:], state["conv1.weight"] / 2)
    assert info["kept_init"] == []


def test_load_imagenet_weights_errors(tmp_path):
    with pytest.raises(WeightLoadError, match=r"not found: .*missing\.pth"):
        load_imagenet_weights(ResNetEncoder(18), tmp_path / "missing.pth")
    state = _torchvision_like_state(18)
    path = tmp_path / "r18.pth"
    torch.save(state, path)
    shape_msg = r"r18\.pth: key 'conv1\.weight' has shape \(64, 3, 7, 7\).*\(32, 3, 7, 7\).*width 0\.5"
    with pytest.raises(WeightLoadError, match=shape_msg):
        load_imagenet_weights(ResNetEncoder(18, width=0.5), path)
    broken = dict(state)
    del broken["layer2.0.conv1.weight"]
    torch.save(broken, tmp_path / "broken.pth")
    with pytest.raises(WeightLoadError, match=r"broken\.pth: key 'layer2\.0\.conv1\.weight' is missing"):
        load_imagenet_weights(ResNetEncoder(18), tmp_path / "broken.pth")
    torch.save(state, tmp_path / "r18_as_50.pth")
    with pytest.raises(WeightLoadError, match=r"r18_as_50\.pth: key '.*' is missing \(is this a ResNet-50 file\?\)"):
        load_imagenet_weights(ResNetEncoder(50), tmp_path / "r18_as_50.pth")
    extra = dict(state)
    extra["layer1.2.conv3.weight"] = torch.zeros(1)
    torch.save(extra, tmp_path / "extra.pth")
    extra_msg = r"extra\.pth: key 'layer1\.2\.conv3\.weight' has no counterpart in ResNet-18"
    with pytest.raises(WeightLoadError, match=extra_msg):
        load_imagenet_weights(ResNetEncoder(18), tmp_path / "extra.pth")
    (tmp_path / "garbage.pth").write_bytes(b"not a checkpoint")
    with pytest.raises(WeightLoadError, match=r"corrupt or unreadable checkpoint .*garbage\.pth"):
        load_imagenet_weights(ResNetEncoder(18), tmp_path / "garbage.pth")


def test_init_depth_sets_the_untrained_prediction_and_inverts_disp_to_depth():
    from stages.depth.nets import depth_to_disp, disp_to_depth
    from stages.methods.common import build_depth_net
    from stages.methods.train_stage_config import ModelConfig

    for d in (0.5, 1.5, 30.0):
        assert float(disp_to_depth(torch.tensor(depth_to_disp(d)))) == pytest.approx(d, rel=1e-5)
    torch.manual_seed(0)
    x = torch.rand(2, 3, 64, 96)
    released = build_depth_net(ModelConfig(encoder_width=0.25)).eval()
    with torch.no_grad():
        assert float(disp_to_depth(released(x)[0]).median()) == pytest.approx(0.2, rel=0.2)  # sigmoid(0)
    net = build_depth_net(ModelConfig(encoder_width=0.25, init_depth=1.5)).eval()
    with torch.no_grad():
        for disp in net(x):
            assert float(disp_to_depth(disp).median()) == pytest.approx(1.5, rel=0.15)
    with pytest.raises(ValueError):
        depth_to_disp(200.0)
    depths = torch.tensor([[0.1, 0.5], [30.0, 100.0]])
    disps = depth_to_disp(depths)
    assert disps.shape == depths.shape and float(disps[0, 0]) == pytest.approx(1.0) and float(disps[1, 1]) == pytest.approx(0.0)
    assert torch.allclose(disp_to_depth(disps), depths, rtol=1e-5)
    with pytest.raises(ValueError, match="0.05"):
        depth_to_disp(torch.tensor([0.05, 1.0]))


def test_init_depth_outside_the_depth_range_is_refused():
    from stages.config import ConfigError, build
    from stages.methods.train_stage_config import ModelConfig

    with pytest.raises(ConfigError, match="init_depth"):
        build(ModelConfig, {"init_depth": 500.0}, "train_common.model")
