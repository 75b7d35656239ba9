import pytest
import torch

from rede.core.config import from_dict, to_dict
from rede.network import (
    PRESETS,
    DenseFusionFeat,
    NetworkConfig,
    REDENet,
    count_parameters,
    sample_pixels,
    upsample_bilinear,
)

K = 9


def _inputs(B, N, S, n_objects, seed=0, obj=None):
    g = torch.Generator().manual_seed(seed)
    rgb = torch.randn(B, 3, S, S, generator=g)
    points = torch.randn(B, N, 3, generator=g) * 0.05 + torch.tensor([0.0, 0.0, 0.8])
    choose = torch.randint(0, S * S, (B, N), generator=g)
    if obj is None:
        obj = torch.arange(B) % n_objects
    return rgb, points, choose, torch.as_tensor(obj, dtype=torch.long)


# tiny sizes keep the resnet18 preset fast on two CPU cores
CASES = [("light", 128, 100), ("resnet18", 64, 64)]


@pytest.fixture(scope="module", params=[c[0] for c in CASES])
def preset_case(request):
    preset, S, N = next(c for c in CASES if c[0] == request.param)
    torch.manual_seed(0)
    return REDENet(NetworkConfig(preset=preset, n_objects=2, num_keypoints=K)), S, N


@pytest.mark.parametrize("B", [1, 4])
def test_output_shapes_and_normalised_confidence(preset_case, B):
    net, S, N = preset_case
    net.train()
    out = net(*_inputs(B, N, S, 2, seed=B))
    E = net.cfg.emb_dim
    assert out["offsets"].shape == (B, N, K, 3) and out["offsets"].dtype == torch.float32
    assert out["conf"].shape == (B, N, K) and out["conf"].dtype == torch.float32
    assert out["embedding"].shape == (B, N, E)
    assert out["center"].shape == (B, 3)
    for v in out.values():
        assert torch.isfinite(v).all()
    assert (out["conf"] > 0).all()
    torch.testing.assert_close(out["conf"].sum(dim=1), torch.ones(B, K), atol=1e-4, rtol=0)


def test_obj_index_selects_heads_and_batches_mix_objects(preset_case):
    net, S, N = preset_case
    net.eval()
    rgb, points, choose, _ = _inputs(1, N, S, 2, seed=7)
    with torch.no_grad():
        o0 = net(rgb, points, choose, torch.tensor([0]))
        o2 = net(rgb, points, choose, torch.tensor([1]))
        both = net(rgb.expand(2, -1, -1, -1), points.expand(2, -1, -1),
                   choose.expand(2, -1), torch.tensor([0, 1]))
    assert (o0["offsets"] - o2["offsets"]).abs().max() > 1e-4
    assert (o0["conf"] - o2["conf"]).abs().max() > 1e-6
    torch.testing.assert_close(o0["embedding"], o2["embedding"])  # the shared part
    torch.testing.assert_close(both["offsets"][0], o0["offsets"][0], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(both["offsets"][1], o2["offsets"][0], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(both["conf"][1], o2["conf"][0], atol=1e-6, rtol=1e-4)


def test_translation_invariant_offsets(preset_case):
    net, S, N = preset_case
    net.eval()
    rgb, points, choose, obj = _inputs(2, N, S, 2, seed=3)
    shift = torch.tensor([0.3, -0.2, 0.5])
    with torch.no_grad():
        a = net(rgb, points, choose, obj)
        b = net(rgb, points + shift, choose, obj)
    torch.testing.assert_close(a["offsets"], b["offsets"], atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(b["center"] - a["center"], shift.expand(2, 3), atol=1e-5, rtol=0)


def test_embed_matches_forward_embedding(preset_case):
    net, S, N = preset_case
    net.eval()
    rgb, points, choose, obj = _inputs(2, N, S, 2, seed=4)
    with torch.no_grad():
        torch.testing.assert_close(net.embed(rgb, choose), net(rgb, points, choose, obj)["embedding"])


def test_gradients_reach_every_parameter(preset_case):
    net, S, N = preset_case
    net.train()
    net.zero_grad()
    rgb, points, choose, obj = _inputs(2, N, S, 2, seed=5, obj=[0, 1])
    out = net(rgb, points, choose, obj)
    w = torch.randn(out["conf"].shape, generator=torch.Generator().manual_seed(1))
    # conf sums to 1 over points, so weight it: a plain sum would have zero gradient
    loss = out["offsets"].square().mean() + (w * out["conf"]).sum()
    loss.backward()
    for name, p in net.named_parameters():
        assert p.grad is not None, name
        assert torch.isfinite(p.grad).all(), name
        assert p.grad.abs().max() > 0, name


def test_sample_pixels_exact_at_full_resolution_and_interpolates_strided_maps():
    g = torch.Generator().manual_seed(0)
    H, W = 12, 16
    fmap = torch.randn(2, 5, H, W, generator=g)
    choose = torch.randint(0, H * W, (2, 30), generator=g)
    exact = fmap.flatten(2).gather(2, choose.unsqueeze(1).expand(-1, 5, -1)).transpose(1, 2)
    torch.testing.assert_close(sample_pixels(fmap, choose, (H, W)), exact)
    # stride-4 map holding each feature pixel's centre in image coordinates (u, v): bilinear
    # sampling of a linear function is exact away from the border
    s = 4
    j = torch.arange(W // s, dtype=torch.float32) * s + (s - 1) / 2
    i = torch.arange(H // s, dtype=torch.float32) * s + (s - 1) / 2
    coarse = torch.stack([j.expand(H // s, -1), i[:, None].expand(-1, W // s)])[None]
    v, u = torch.meshgrid(torch.arange(2, H - 2), torch.arange(2, W - 2), indexing="ij")
    pick = (v * W + u).reshape(1, -1)
    got = sample_pixels(coarse, pick, (H, W))[0]
    want = torch.stack([u.reshape(-1), v.reshape(-1)], dim=-1).float()
    torch.testing.assert_close(got, want, atol=1e-4, rtol=0)


@pytest.mark.parametrize("shape,size", [((2, 3, 12, 12), (24, 24)), ((1, 2, 6, 6), (24, 24)),
                                        ((2, 1, 5, 7), (13, 9)), ((1, 1, 1, 1), (4, 4))])
def test_upsample_bilinear_is_f_interpolate_with_its_gradient(shape, size):
    x = torch.randn(*shape, dtype=torch.float64, requires_grad=True)
    w = torch.randn(shape[0], shape[1], *size, dtype=torch.float64)
    out = upsample_bilinear(x, size)
    ref = torch.nn.functional.interpolate(x, size=size, mode="bilinear", align_corners=False)
    torch.testing.assert_close(out, ref)
    g, = torch.autograd.grad((out * w).sum(), x)
    g_ref, = torch.autograd.grad((ref * w).sum(), x)
    torch.testing.assert_close(g, g_ref)
    with torch.inference_mode():                         # its cached matrices then train
        upsample_bilinear(torch.randn(1, 1, 3, 5, dtype=torch.float64), (7, 11))
    y = torch.randn(1, 1, 3, 5, dtype=torch.float64, requires_grad=True)
    upsample_bilinear(y, (7, 11)).sum().backward()
    assert y.grad is not None
    with torch.autocast("cpu", dtype=torch.bfloat16):    # keeps the input's dtype
        assert upsample_bilinear(x.detach().bfloat16(), size).dtype == torch.bfloat16
        assert upsample_bilinear(x.detach().float(), size).dtype == torch.float32


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("N", [64, 50])
def test_global_feature_is_the_mean_over_points_with_its_gradient(dtype, N):
    """The pooled feature is the points' mean of the last per-point layer, and its backward
    mean's, written as sum / N (which skips the expanded division of mean's backward).
    To the bit in float32, and in bf16 where N is a power of two, as in the recipe (256
    points); otherwise bf16 rounds the sum before the division, within one bf16 step."""
    torch.manual_seed(0)
    feat = DenseFusionFeat(emb_dim=8, point_dims=(16, 32), fusion_dim=24, global_dim=20)
    xyz, emb = torch.randn(3, N, 3), torch.randn(3, N, 8)
    w = torch.randn(3, 20)

    def reference(m, xyz, emb):          # the definition, with torch's mean
        g1, c1 = torch.relu(m.geo1(xyz)), torch.relu(m.col1(emb))
        level2 = torch.cat([torch.relu(m.geo2(g1)), torch.relu(m.col2(c1))], dim=-1)
        return torch.relu(m.fuse2(torch.relu(m.fuse1(level2)))).mean(dim=1)

    grads = []
    for fn in (lambda m, a, b: m(a, b)[1], reference):
        feat.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
            glob = fn(feat, xyz, emb)
        assert glob.shape == (3, 20) and glob.dtype == dtype
        (glob.float() * w).sum().backward()
        grads.append((glob.detach(), {n: p.grad.clone() for n, p in feat.named_parameters()}))
    (out, g_out), (ref, g_ref) = grads
    exact = dtype == torch.float32 or N & (N - 1) == 0
    tol = dict(rtol=0, atol=0) if exact else dict(rtol=2.0 ** -7, atol=1e-3)
    torch.testing.assert_close(out, ref, **tol)
    for n in g_ref:
        torch.testing.assert_close(g_out[n], g_ref[n], **tol)


def test_an_unused_head_gets_no_gradient():
    """Steps that train the offsets only (no confidence or pose loss) leave the confidence
    head without gradient (None, not zeros), so that Adam does not step its state."""
    torch.manual_seed(0)
    net = REDENet(NetworkConfig(preset="light", n_objects=2, num_keypoints=K))
    net(*_inputs(2, 50, 64, 2))["offsets"].square().sum().backward()
    assert all(p.grad is None for p in net.conf_head.parameters())
    assert all(p.grad is not None for p in net.offset_head.parameters())


def test_without_conf_the_same_offsets_and_gradients():
    """``with_conf=False`` skips the confidence head only: the same offsets, embedding and
    centre, and the same gradients for every other parameter, as the full forward."""
    torch.manual_seed(0)
    net = REDENet(NetworkConfig(preset="light", n_objects=2, num_keypoints=K)).train()
    inputs = _inputs(3, 50, 64, 2, seed=5)
    runs = []
    for with_conf in (True, False):
        net.zero_grad(set_to_none=True)
        out = net(*inputs, with_conf=with_conf)
        out["offsets"].square().sum().backward()
        runs.append((out, {n: p.grad.clone() for n, p in net.named_parameters()
                           if p.grad is not None}))
    (full, g_full), (lean, g_lean) = runs
    assert lean["conf"] is None and full["conf"].shape == (3, 50, K)
    for key in ("offsets", "embedding", "center"):
        torch.testing.assert_close(lean[key], full[key], rtol=0, atol=0)
    assert g_lean.keys() == g_full.keys()
    assert not any(n.startswith("conf_head") for n in g_lean)
    for n in g_full:
        torch.testing.assert_close(g_lean[n], g_full[n], rtol=0, atol=0)


def test_weights_keep_the_default_layout():
    """Optimiser states from checkpoints made before must match the weights' strides."""
    net = REDENet(NetworkConfig(preset="light", n_objects=2, num_keypoints=K))
    assert all(p.is_contiguous() for p in net.parameters())


def test_config_presets_and_validation():
    cfg = NetworkConfig(preset="light").resolved()
    assert cfg.fusion_dim == PRESETS["light"]["fusion_dim"] and cfg.emb_dim is not None
    custom = from_dict(NetworkConfig, {"preset": "light", "head_dims": [32, 16], "n_objects": 4})
    assert custom.resolved().head_dims == (32, 16)
    assert from_dict(NetworkConfig, to_dict(cfg)).resolved() == cfg
    with pytest.raises(ValueError, match="preset"):
        NetworkConfig(preset="vgg").resolved()
    with pytest.raises(ValueError, match="cnn_widths"):
        NetworkConfig(cnn_widths=(8, 16)).resolved()


def test_input_validation():
    net = REDENet(NetworkConfig(n_objects=2))
    rgb, points, choose, _ = _inputs(1, 20, 32, 2)
    with pytest.raises(ValueError, match="obj_index"):
        net(rgb, points, choose, torch.tensor([2]))
    with pytest.raises(ValueError, match="choose"):
        net(rgb, points, choose + 32 * 32, torch.tensor([0]))
    with pytest.raises(ValueError, match="points"):
        net(rgb, points[:, :10], choose, torch.tensor([0]))


def test_light_model_size_budget():
    net = REDENet(NetworkConfig(preset="light", n_objects=21))
    n = count_parameters(net)
    assert 1e5 < n < 5e6
    assert n * 4 <= 25 * 2 ** 20  # float32 checkpoint within 25 MB
    for p in net.cnn.parameters():
        p.requires_grad_(False)
    assert count_parameters(net) == n - sum(p.numel() for p in net.cnn.parameters())
    assert count_parameters(net, trainable_only=False) == n
