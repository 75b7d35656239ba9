"""The REDE network: DenseFusion-style dense RGB-D fusion that votes for 3D keypoints.

For one object crop the network sees an RGB crop ``rgb (B, 3, H, W)`` (ImageNet-normalised),
``N`` scene points ``points (B, N, 3)`` in metres (camera frame) and ``choose (B, N)`` int64,
the row-major index ``v * W + u`` of each point's pixel in the crop.  It predicts, per point,

- ``offsets (B, N, K, 3)``: point -> keypoint vectors in metres, camera frame (keypoint
  ``k`` voted by point ``n`` is ``points[:, n] + offsets[:, n, k]``);
- ``conf (B, N, K)``: a sigmoid confidence normalised over the points, ``c / (eps + sum_n c)``
  as in the published REDE code, so it sums to 1 per keypoint.

Pipeline (Hua et al., RA-L 2021, after Wang et al., DenseFusion, CVPR 2019):

1. colour embedding: a CNN maps the crop to a ``emb_dim``-channel feature map, sampled
   bilinearly at each point's pixel centre (the exact value where the map is full resolution,
   "gather at choose with index scaling" where it is strided);
2. geometry embedding: a PointNet (shared per-point MLP = 1x1 ``conv1d``) on the points
   centred by their mean (translation invariance; offsets are translation invariant, so the
   mean need not be added back to them: it is returned as ``center``), in units of
   ``point_scale`` metres (the offsets come out in the same unit and are scaled back), so
   that with 0.1 m the geometry input and the offsets are of order 1, like the colour
   features, instead of a few hundredths;
3. dense fusion at two levels (``cat(geo_l, colour_l)`` for l = 1, 2) plus a global feature
   (two more per-point layers, averaged over the points) concatenated to every point;
4. two heads (offsets, confidences), each a per-point MLP whose last layer is per object.

Choices, documented here once:

- **Per-object heads** (as DenseFusion/REDE): the last layer of each head holds one weight
  matrix per object and ``obj_index`` selects it (a batched matmul, so objects may be mixed
  in a batch, unlike the published code which handles one object per batch).  Everything
  before it is shared by all objects.
- Per-point layers are ``nn.Linear`` on ``(B, N, C)`` tensors, mathematically the 1x1
  ``conv1d`` of DenseFusion, one GEMM each on the CPU.  The first head layer acting on
  ``cat(local, global)`` is split as ``W_l local + W_g global`` so the global part is computed
  once per crop instead of once per point (identical function, far fewer FLOPs).  The two
  heads' first layers stay two GEMMs: stacked into one, the confidence head's would get a
  zero gradient instead of none in steps that do not train it, and Adam would then move
  its state (a learning-rate spike when the pose loss starts).
- Layout choices that keep the function and cut the CPU training step
  (docs/learning.md, "The step's CPU cut further"):
  - the CNN runs channels-last through its input only.  The weights stay contiguous: a
    foreach or fused Adam step pairs a parameter's elements with its state's in memory
    order, so a checkpoint's contiguous state on channels-last weights would update the
    wrong elements;
  - the light CNN's coarse scales are upsampled by two interpolation matmuls
    (:func:`upsample_bilinear`);
  - the per-point ReLUs are out of place: an in-place ReLU on a ``Linear``'s reshaped
    output makes autograd copy its gradient back through the view.
- The global feature is a mean over the points (``AvgPool1d(N)`` in DenseFusion), so ``N``
  may differ between calls.
- Presets: ``"light"`` (CPU, ~0.6 M parameters, ~0.3 GFLOP per object at 128 px and 500
  points) is a small residual CNN whose stride 4, 8 and 16 features are projected to the
  embedding and summed at stride 4, with a narrower point branch (fusion 128, global 256,
  heads 128-64); ``"resnet18"`` (~20 M parameters, DenseFusion's sizes) is the paper's
  PSPNet: a dilated ResNet18 (output stride 8), the pyramid pooling module (bins 1, 2, 3, 6)
  and three x2 upsampling stages back to the crop resolution, written here in ``torch.nn``
  (no torchvision, no pretrained weights).
  DenseFusion ends the PSPNet with a ``LogSoftmax``; here the embedding is a plain conv
  output (the next layer applies a ReLU anyway).
"""
from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from typing import Optional

import torch
import torch.nn.functional as F
from torch import Tensor, nn

#: Added to the confidence sum over points before normalising (published REDE code: 1e-5).
CONF_EPS = 1e-5

#: Feature sizes of each preset; any ``None`` field of :class:`NetworkConfig` takes these.
PRESETS: dict[str, dict] = {
    "light": dict(emb_dim=32, cnn_widths=(16, 32, 64, 128), point_dims=(64, 128),
                  fusion_dim=128, global_dim=256, head_dims=(128, 64)),
    "resnet18": dict(emb_dim=32, cnn_widths=(64, 128, 256, 512), point_dims=(64, 128),
                     fusion_dim=512, global_dim=1024, head_dims=(640, 256, 128)),
}


@dataclass
class NetworkConfig:
    """Architecture of :class:`REDENet`; fields left ``None`` take the preset's value."""
    preset: str = field(default="light", metadata={
        "help": "backbone and feature sizes: 'light' (CPU) or 'resnet18' (paper-like PSPNet)",
        "choices": tuple(PRESETS)})
    n_objects: int = field(default=21, metadata={"help": "number of objects (per-object heads)"})
    num_keypoints: int = field(default=9, metadata={"help": "keypoints per object (K)"})
    emb_dim: Optional[int] = field(default=None, metadata={
        "help": "channels of the per-pixel colour embedding"})
    cnn_widths: Optional[tuple[int, ...]] = field(default=None, metadata={
        "help": "CNN stage widths (4 stages)"})
    point_dims: Optional[tuple[int, int]] = field(default=None, metadata={
        "help": "PointNet / colour widths at the two fusion levels"})
    fusion_dim: Optional[int] = field(default=None, metadata={
        "help": "width of the per-point layer before the global feature"})
    global_dim: Optional[int] = field(default=None, metadata={
        "help": "width of the average-pooled global feature"})
    head_dims: Optional[tuple[int, ...]] = field(default=None, metadata={
        "help": "hidden widths of the offset and confidence heads"})
    point_scale: float = field(default=1.0, metadata={
        "help": "length unit of the point branch, metres: the centred points are divided by "
                "it before the PointNet and the offset head's output is multiplied by it "
                "(0.1: decimetres, inputs and outputs of order 1; 1.0: metres, as the first "
                "models were trained)"})

    def resolved(self) -> "NetworkConfig":
        """A copy with every ``None`` field filled from :data:`PRESETS` (and validated)."""
        cfg = fill_preset(self, PRESETS, ValueError)
        if cfg.n_objects < 1 or cfg.num_keypoints < 1:
            raise ValueError(f"NetworkConfig: n_objects ({cfg.n_objects}) and num_keypoints "
                             f"({cfg.num_keypoints}) must be >= 1")
        want = 4
        if len(cfg.cnn_widths) != want:
            raise ValueError(f"NetworkConfig.cnn_widths: preset {cfg.preset!r} wants {want} "
                             f"widths, got {cfg.cnn_widths}")
        if not cfg.point_scale > 0:
            raise ValueError(f"NetworkConfig.point_scale must be > 0 metres, got {cfg.point_scale}")
        if len(cfg.point_dims) != 2 or not cfg.head_dims:
            raise ValueError("NetworkConfig: point_dims needs 2 widths and head_dims at least 1")
        return cfg


def count_parameters(model: nn.Module, trainable_only: bool = True) -> int:
    """Number of (trainable) scalar parameters of ``model``."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


# --------------------------------------------------------------------------------------------
# CNN building blocks
# --------------------------------------------------------------------------------------------

def _conv_bn_relu(c_in: int, c_out: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c_in, c_out, k, stride, k // 2, bias=False),
                         nn.BatchNorm2d(c_out), nn.ReLU(inplace=True))


class BasicBlock(nn.Module):
    """The ResNet18/34 residual block (two 3x3 convs), with optional stride and dilation."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, c_out, 3, stride, dilation, dilation, bias=False)
        self.bn1 = nn.BatchNorm2d(c_out)
        self.conv2 = nn.Conv2d(c_out, c_out, 3, 1, dilation, dilation, bias=False)
        self.bn2 = nn.BatchNorm2d(c_out)
        self.down = None
        if stride != 1 or c_in != c_out:
            self.down = nn.Sequential(nn.Conv2d(c_in, c_out, 1, stride, bias=False),
                                      nn.BatchNorm2d(c_out))

    def forward(self, x: Tensor) -> Tensor:
        out = F.relu(self.bn1(self.conv1(x)), inplace=True)
        out = self.bn2(self.conv2(out))
        return F.relu(out + (x if self.down is None else self.down(x)), inplace=True)


class LightCNN(nn.Module):
    """Small residual encoder (strides 4, 8, 16) whose three scales are projected to the
    embedding and summed at stride 4 (FPN-style): ``(B, 3, H, W) -> (B, E, H/4, W/4)``."""

    def __init__(self, widths: tuple[int, int, int, int], emb_dim: int):
        super().__init__()
        w0, w1, w2, w3 = widths
        self.stem = _conv_bn_relu(3, w0, 3, 2)                       # H/2
        self.stage1 = BasicBlock(w0, w1, stride=2)                   # H/4
        self.stage2 = BasicBlock(w1, w2, stride=2)                   # H/8
        self.stage3 = BasicBlock(w2, w3, stride=2)                   # H/16
        self.proj = nn.ModuleList(nn.Conv2d(w, emb_dim, 1) for w in (w1, w2, w3))

    def forward(self, x: Tensor) -> Tensor:
        s1 = self.stage1(self.stem(x))
        s2 = self.stage2(s1)
        s3 = self.stage3(s2)
        out = self.proj[0](s1)
        for proj, s in zip(self.proj[1:], (s2, s3)):
            out = out + upsample_bilinear(proj(s), s1.shape[-2:])
        return out


@functools.lru_cache(maxsize=32)
def _interpolation_matrix(n_out: int, n_in: int, dtype: torch.dtype,
                          device: torch.device) -> Tensor:
    """(n_out, n_in): 1-D linear interpolation (``align_corners=False``) as a matrix, the
    response of ``F.interpolate`` to each unit impulse.  Built outside inference mode and
    without gradient, so that the cached matrix serves training after an inference call."""
    with torch.inference_mode(False), torch.no_grad():
        eye = torch.eye(n_in, dtype=torch.float64, device=device).unsqueeze(0)  # n_in channels
        return F.interpolate(eye, size=n_out, mode="linear",
                             align_corners=False)[0].T.to(dtype).contiguous()


def upsample_bilinear(x: Tensor, size: tuple[int, int]) -> Tensor:
    """``F.interpolate(x, size, mode="bilinear", align_corners=False)`` as two small matmuls
    with its separable interpolation matrices: x (B, C, h, w) -> (B, C, H, W).

    The same function (bilinear weights are products of the two 1-D ones), in ``x``'s dtype
    as ``F.interpolate`` keeps it; its backward is two GEMMs instead of the CPU's
    ``upsample_bilinear2d_backward`` loop (docs/learning.md, "The step's CPU cut further")."""
    H, W = int(size[0]), int(size[1])
    with torch.autocast(x.device.type, enabled=False):
        Mh = _interpolation_matrix(H, x.shape[-2], x.dtype, x.device)
        Mw = _interpolation_matrix(W, x.shape[-1], x.dtype, x.device)
        return Mh @ x @ Mw.T


class ResNet18Dilated(nn.Module):
    """ResNet18 with dilated layer3/layer4 (output stride 8), as DenseFusion's PSPNet extractor."""

    def __init__(self, widths: tuple[int, int, int, int] = (64, 128, 256, 512)):
        super().__init__()
        w1, w2, w3, w4 = widths
        self.stem = nn.Sequential(nn.Conv2d(3, w1, 7, 2, 3, bias=False), nn.BatchNorm2d(w1),
                                  nn.ReLU(inplace=True), nn.MaxPool2d(3, 2, 1))      # H/4
        self.layer1 = nn.Sequential(BasicBlock(w1, w1), BasicBlock(w1, w1))          # H/4
        self.layer2 = nn.Sequential(BasicBlock(w1, w2, 2), BasicBlock(w2, w2))       # H/8
        self.layer3 = nn.Sequential(BasicBlock(w2, w3, 1, 2), BasicBlock(w3, w3, 1, 2))
        self.layer4 = nn.Sequential(BasicBlock(w3, w4, 1, 4), BasicBlock(w4, w4, 1, 4))

    def forward(self, x: Tensor) -> Tensor:
        return self.layer4(self.layer3(self.layer2(self.layer1(self.stem(x)))))


class PSPModule(nn.Module):
    """Pyramid pooling: ``cat(x, up(conv(avgpool_s(x))) for s in sizes)`` -> 1x1 conv -> ReLU."""

    def __init__(self, c_in: int, c_out: int, sizes: tuple[int, ...] = (1, 2, 3, 6)):
        super().__init__()
        self.sizes = sizes
        self.stages = nn.ModuleList(nn.Conv2d(c_in, c_in, 1, bias=False) for _ in sizes)
        self.bottleneck = nn.Conv2d(c_in * (len(sizes) + 1), c_out, 1)

    def forward(self, x: Tensor) -> Tensor:
        h, w = x.shape[-2:]
        pyramid = [F.interpolate(conv(F.adaptive_avg_pool2d(x, s)), size=(h, w),
                                 mode="bilinear", align_corners=False)
                   for s, conv in zip(self.sizes, self.stages)]
        return F.relu(self.bottleneck(torch.cat(pyramid + [x], dim=1)), inplace=True)


class PSPUpsample(nn.Module):
    """x2 bilinear upsampling, 3x3 conv, BatchNorm, PReLU (DenseFusion's ``PSPUpsample``)."""

    def __init__(self, c_in: int, c_out: int):
        super().__init__()
        self.conv = nn.Sequential(nn.Conv2d(c_in, c_out, 3, padding=1, bias=False),
                                  nn.BatchNorm2d(c_out), nn.PReLU())

    def forward(self, x: Tensor, size: tuple[int, int]) -> Tensor:
        return self.conv(F.interpolate(x, size=size, mode="bilinear", align_corners=False))


class PSPNet18(nn.Module):
    """Paper-like colour embedding: dilated ResNet18 + PSP + 3 upsampling stages, ``(B,E,H,W)``."""

    def __init__(self, widths: tuple[int, int, int, int], emb_dim: int):
        super().__init__()
        w4 = widths[3]
        self.encoder = ResNet18Dilated(widths)
        self.psp = PSPModule(w4, 2 * w4)
        self.drop1, self.drop2 = nn.Dropout2d(0.3), nn.Dropout2d(0.15)
        self.up1 = PSPUpsample(2 * w4, w4 // 2)
        self.up2 = PSPUpsample(w4 // 2, widths[0])
        self.up3 = PSPUpsample(widths[0], widths[0])
        self.out = nn.Conv2d(widths[0], emb_dim, 1)

    def forward(self, x: Tensor) -> Tensor:
        H, W = x.shape[-2:]
        f = self.drop1(self.psp(self.encoder(x)))                       # H/8
        sizes = [(-(-H // s), -(-W // s)) for s in (4, 2)] + [(H, W)]   # ceil division
        f = self.drop2(self.up1(f, sizes[0]))
        f = self.drop2(self.up2(f, sizes[1]))
        f = self.up3(f, sizes[2])
        return self.out(f)


def fill_preset(cfg, presets: dict[str, dict], error: type[Exception] = ValueError):
    """A copy of the config dataclass ``cfg`` with each ``None`` field taken from
    ``presets[cfg.preset]`` (lists from YAML become tuples); ``error`` for an unknown preset.
    Shared by :class:`NetworkConfig` and :class:`rede.refiner.RefinerConfig`."""
    name = type(cfg).__name__
    if cfg.preset not in presets:
        raise error(f"{name}.preset: unknown preset {cfg.preset!r}; known: {sorted(presets)}")
    values = {k: (tuple(v) if isinstance(v, list) else v) for k, v in dataclasses.asdict(cfg).items()}
    for key, default in presets[cfg.preset].items():
        if values[key] is None:
            values[key] = default
    return type(cfg)(**values)


# --------------------------------------------------------------------------------------------
# point branch and heads
# --------------------------------------------------------------------------------------------

def sample_pixels(feature_map: Tensor, choose: Tensor, image_size: tuple[int, int]) -> Tensor:
    """Per-point features: ``feature_map`` sampled bilinearly at the centre of each chosen pixel.

    feature_map (B, C, h, w) covering an image of ``image_size = (H, W)`` pixels (any stride),
    choose (B, N) int64 row-major pixel indices in ``[0, H*W)`` -> (B, N, C).  Where
    ``(h, w) == (H, W)`` this is an exact gather.
    """
    H, W = image_size
    v = torch.div(choose, W, rounding_mode="floor").to(feature_map.dtype)
    u = (choose % W).to(feature_map.dtype)
    grid = torch.stack([(u + 0.5) * (2.0 / W) - 1.0, (v + 0.5) * (2.0 / H) - 1.0], dim=-1)
    out = F.grid_sample(feature_map, grid.unsqueeze(1), mode="bilinear",
                        padding_mode="border", align_corners=False)      # (B, C, 1, N)
    return out.squeeze(2).transpose(1, 2)


class DenseFusionFeat(nn.Module):
    """Two-level per-point fusion of geometry and colour plus a pooled global feature.

    xyz (B, N, 3) centred points, emb (B, N, E) colour embedding ->
    (local (B, N, 2 p0 + 2 p1), global (B, G)).
    """

    def __init__(self, emb_dim: int, point_dims: tuple[int, int], fusion_dim: int,
                 global_dim: int):
        super().__init__()
        p0, p1 = point_dims
        self.geo1, self.col1 = nn.Linear(3, p0), nn.Linear(emb_dim, p0)
        self.geo2, self.col2 = nn.Linear(p0, p1), nn.Linear(p0, p1)
        self.fuse1 = nn.Linear(2 * p1, fusion_dim)
        self.fuse2 = nn.Linear(fusion_dim, global_dim)
        self.local_dim = 2 * p0 + 2 * p1

    def forward(self, xyz: Tensor, emb: Tensor) -> tuple[Tensor, Tensor]:
        g1, c1 = F.relu(self.geo1(xyz)), F.relu(self.col1(emb))
        g2, c2 = F.relu(self.geo2(g1)), F.relu(self.col2(c1))
        level2 = torch.cat([g2, c2], dim=-1)
        g = F.relu(self.fuse2(F.relu(self.fuse1(level2))))
        # sum / N and not mean: mean's backward divides the expanded (B, N, G) gradient
        # and, in bf16, its forward first copies g to float32; here the division
        # touches only (B, G).  The same bits in float32, and in bf16 for a power-of-two
        # N (the recipe's 256); otherwise bf16 rounds the sum first (one bf16 step)
        return torch.cat([g1, c1, level2], dim=-1), g.sum(dim=1) / g.shape[1]


class PerObjectLinear(nn.Module):
    """A linear layer with one weight matrix per object: x (B, N, I), obj (B,) -> (B, N, O)."""

    def __init__(self, n_objects: int, c_in: int, c_out: int):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(n_objects, c_out, c_in))
        self.bias = nn.Parameter(torch.empty(n_objects, c_out))
        bound = 1.0 / c_in ** 0.5          # nn.Linear's default initialisation, per object
        nn.init.uniform_(self.weight, -bound, bound)
        nn.init.uniform_(self.bias, -bound, bound)

    def forward(self, x: Tensor, obj: Tensor) -> Tensor:
        return torch.baddbmm(self.bias[obj].unsqueeze(1), x, self.weight[obj].transpose(1, 2))


class PointHead(nn.Module):
    """Per-point MLP on ``cat(local, global)`` ending in a per-object layer -> (B, N, out)."""

    def __init__(self, local_dim: int, global_dim: int, hidden: tuple[int, ...],
                 n_objects: int, c_out: int):
        super().__init__()
        self.first_local = nn.Linear(local_dim, hidden[0])
        self.first_global = nn.Linear(global_dim, hidden[0], bias=False)
        self.hidden = nn.ModuleList(nn.Linear(a, b) for a, b in zip(hidden[:-1], hidden[1:]))
        self.last = PerObjectLinear(n_objects, hidden[-1], c_out)

    def forward(self, local: Tensor, glob: Tensor, obj: Tensor) -> Tensor:
        x = F.relu(self.first_local(local) + self.first_global(glob).unsqueeze(1))
        for layer in self.hidden:
            x = F.relu(layer(x))
        return self.last(x, obj)


# --------------------------------------------------------------------------------------------
# the network
# --------------------------------------------------------------------------------------------

class REDENet(nn.Module):
    """REDE's keypoint-voting network for all objects (per-object output layers)."""

    def __init__(self, cfg: NetworkConfig | None = None):
        super().__init__()
        cfg = (cfg or NetworkConfig()).resolved()
        self.cfg = cfg
        if cfg.preset == "light":
            self.cnn = LightCNN(cfg.cnn_widths, cfg.emb_dim)
        else:
            self.cnn = PSPNet18(cfg.cnn_widths, cfg.emb_dim)
        self.feat = DenseFusionFeat(cfg.emb_dim, cfg.point_dims, cfg.fusion_dim, cfg.global_dim)
        K = cfg.num_keypoints
        self.offset_head = PointHead(self.feat.local_dim, cfg.global_dim, cfg.head_dims,
                                     cfg.n_objects, 3 * K)
        self.conf_head = PointHead(self.feat.local_dim, cfg.global_dim, cfg.head_dims,
                                   cfg.n_objects, K)

    def embed(self, rgb: Tensor, choose: Tensor) -> Tensor:
        """Per-point colour embedding (the refiner's input): rgb (B,3,H,W), choose (B,N) -> (B,N,E)."""
        _check_image(rgb, choose)
        # a channels-last input makes the convolutions run channels-last (oneDNN's and
        # cuDNN's fast layout), the same function; the weights keep the default layout, so
        # that optimiser states saved before load into matching strides
        return sample_pixels(self.cnn(rgb.contiguous(memory_format=torch.channels_last)),
                             choose, rgb.shape[-2:])

    def forward(self, rgb: Tensor, points: Tensor, choose: Tensor, obj_index: Tensor,
                with_conf: bool = True) -> dict:
        """Predict keypoint offsets and confidences for each point.

        rgb (B, 3, H, W) float, points (B, N, 3) metres, choose (B, N) int64 row-major pixel
        indices into the crop, obj_index (B,) int64 in ``[0, n_objects)`` (``(B, 1)`` accepted)
        -> dict with

        - ``offsets`` (B, N, K, 3): keypoint minus point, metres, camera frame;
        - ``conf`` (B, N, K): confidences normalised over the points (sum 1 per keypoint);
          None with ``with_conf=False``, which skips the confidence head: a training step
          that reads no confidence (the offset loss alone) then neither computes it nor
          gives that head a gradient, as it would not have had one anyway;
        - ``embedding`` (B, N, E): the per-point colour embedding (not detached; detach it
          for a refiner trained on a frozen estimator);
        - ``center`` (B, 3): the mean of ``points`` that was subtracted before the PointNet.
        """
        B, N = choose.shape[:2]
        if points.shape != (B, N, 3):
            raise ValueError(f"REDENet: points must be (B, N, 3) = ({B}, {N}, 3) like choose, "
                             f"got {tuple(points.shape)}")
        obj = obj_index.reshape(-1).long()
        if obj.shape[0] != B:
            raise ValueError(f"REDENet: obj_index must hold {B} indices, got {tuple(obj_index.shape)}")
        if B and (int(obj.min()) < 0 or int(obj.max()) >= self.cfg.n_objects):
            raise ValueError(f"REDENet: obj_index outside [0, {self.cfg.n_objects}): "
                             f"{obj.tolist()}")
        emb = self.embed(rgb, choose)
        center = points.mean(dim=1)
        scale = self.cfg.point_scale
        local, glob = self.feat((points - center.unsqueeze(1)) / scale, emb)
        K = self.cfg.num_keypoints
        offsets = self.offset_head(local, glob, obj).view(B, N, K, 3)
        if scale != 1.0:
            offsets = offsets * scale
        conf = None
        if with_conf:
            conf = torch.sigmoid(self.conf_head(local, glob, obj))
            conf = conf / (CONF_EPS + conf.sum(dim=1, keepdim=True))
        return {"offsets": offsets, "conf": conf, "embedding": emb, "center": center}


class REDEEnsemble(nn.Module):
    """Several :class:`REDENet` of one configuration, run side by side on the same inputs.

    Their votes are stacked, not averaged: :func:`rede.doe.estimate_pose` solves every
    member's keypoints with the DOE bank and lets the residual pick among all members'
    fits, which gains more than averaging their keypoints (docs/learning.md, "Two networks'
    banks pooled").  ``cfg`` is the members' shared :class:`NetworkConfig`.
    """

    def __init__(self, members: list[REDENet]):
        super().__init__()
        if len(members) < 2:
            raise ValueError(f"REDEEnsemble wants at least 2 members, got {len(members)}")
        cfg = members[0].cfg
        if any(m.cfg != cfg for m in members[1:]):
            raise ValueError("REDEEnsemble: the members' network configurations differ")
        self.cfg = cfg
        self.members = nn.ModuleList(members)

    def embed(self, rgb: Tensor, choose: Tensor) -> Tensor:
        """The first member's colour embedding (B, N, E) (the refiner's input)."""
        return self.members[0].embed(rgb, choose)

    def forward(self, rgb: Tensor, points: Tensor, choose: Tensor, obj_index: Tensor) -> dict:
        """As :meth:`REDENet.forward`, with the members stacked first: ``offsets`` (E, B, N,
        K, 3), ``conf`` (E, B, N, K); ``embedding`` and ``center`` are the first member's."""
        outs = [m(rgb, points, choose, obj_index) for m in self.members]
        return {"offsets": torch.stack([o["offsets"] for o in outs]),
                "conf": torch.stack([o["conf"] for o in outs]),
                "embedding": outs[0]["embedding"], "center": outs[0]["center"]}


def _check_image(rgb: Tensor, choose: Tensor) -> None:
    if rgb.ndim != 4 or rgb.shape[1] != 3 or choose.ndim != 2 or rgb.shape[0] != choose.shape[0]:
        raise ValueError(f"REDENet: want rgb (B, 3, H, W) and choose (B, N), got "
                         f"{tuple(rgb.shape)} and {tuple(choose.shape)}")
    if choose.dtype not in (torch.int64, torch.int32):
        raise ValueError(f"REDENet: choose must be an integer tensor, got {choose.dtype}")
    n_pix = rgb.shape[2] * rgb.shape[3]
    if choose.numel() and (int(choose.min()) < 0 or int(choose.max()) >= n_pix):
        raise ValueError(f"REDENet: choose indices outside [0, {n_pix}) for a "
                         f"{rgb.shape[2]}x{rgb.shape[3]} crop")
