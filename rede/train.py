"""``rede train``: train the REDE estimator on a split of a BOP data set.

One step: the network predicts per-point keypoint offsets and confidences
(:class:`rede.network.REDENet`), the DOE turns them into a pose (:func:`rede.api.predict_pose`,
the inference code path, with random point subsets for speed), and :func:`rede.loss.rede_loss`
combines the offset loss with the pose loss.  As in the paper the pose loss is switched on
only from epoch ``pose_loss_start_epoch`` (0-based), once the offsets are reasonable; the
DOE residuals that weight its candidates are computed without gradient unless
``pose_weight_gradient`` (their gradient is mostly sampling noise, docs/learning.md).
Samples come from a crop cache of the split (:mod:`rede.crop_cache`, ``crop_cache``) built
once before the first epoch, and the data loader and its workers persist across epochs.

Validation (each epoch, at most ``val_max_samples`` samples): a separate split
(``--val-split``) or a held-out fraction of the *scenes* of the training split
(``--val-fraction``; frames of one scene are never on both sides).  Metrics from
:mod:`rede.metrics`: ADD-S AUC, ADD(-S) AUC, ADD-S < 2 cm, ADD(-S) < 0.1 d, mean over objects,
and the learning diagnostics: rotation median and 90th percentile of the non-symmetric
objects, keypoint error and spread ratio, and the floor's ADD(-S) AUC (true centroid +
random rotation on the same samples).

Run folder ``RUN``: ``config.yaml`` (the full configuration), ``log.csv`` (one ``step`` row
every ``log_every`` steps, one ``epoch`` row per epoch with the validation metrics),
``curves.png`` (loss and validation figures against the epoch, redrawn after each epoch),
``last.pt`` after every epoch and ``best.pt`` at the best validation ADD(-S) AUC
(:mod:`rede.checkpoint`, written atomically), TensorBoard events under ``tb/`` when
``tensorboard`` is on and the package is installed.

Determinism and resuming: every random choice is derived from ``(seed, epoch)`` - the model
initialisation from ``seed``, each epoch's shuffling, DOE subsets and torch RNG (dropout)
from ``(seed, epoch)``, the samples from :class:`rede.data.PoseDataset`'s per-item seeds.
``--resume`` restores the model, optimiser, epoch, step and metrics history from
``RUN/last.pt`` and continues with the next epoch, so on the CPU an interrupted run ends
with the same weights as an uninterrupted one.  The configuration must be the stored one;
only ``epochs``, ``num_workers``, ``device``, ``log_every`` and ``tensorboard`` may change.

Several processes (``torchrun --nproc_per_node=N -m rede.cli train ...``): each process
trains a ``DistributedDataParallel`` replica on ``batch_size / N`` samples per step (the
configured ``batch_size`` is the global batch, so a configuration means the same run whatever
``N``); :class:`rede.distributed.ShardSampler` deals each epoch's shuffled order out to the
processes so that a step sees the same samples as in one process.  Rank 0 alone prints,
logs and writes the run folder; epoch losses are averaged over the processes and validation
is split between them (:mod:`rede.distributed`).  ``amp`` turns on mixed precision
(``torch.autocast`` around the network; the DOE and the loss stay in float32): on CUDA bf16,
or fp16 with a ``GradScaler``; on the CPU bf16 only (fp16 autocast there is an error):
faster on CPUs with native bf16 (``avx512_bf16`` / AMX; docs/learning.md, "bf16 on the
CPU"), slower on those without, which a warning says.

This module imports torch lazily: ``add_arguments`` (the ``rede`` CLI) stays cheap.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import functools
import importlib
import logging
import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

from rede.core.config import (
    ConfigError,
    add_config_arguments,
    build_config,
    from_dict,
    override_config,
    to_dict,
)
from rede.core.errors import UserError

logger = logging.getLogger(__name__)

LR_SCHEDULES = ("cosine", "step", "constant")
#: Fields that may differ between a run and its ``--resume``.
RESUMABLE_CHANGES = ("epochs", "num_workers", "device", "log_every", "tensorboard",
                     "dist_backend", "amp", "amp_dtype", "sync_batchnorm", "crop_cache",
                     "crop_cache_dir", "init_from",   # init_from: only read when a run starts
                     "keep_freed_memory")
LOG_FIELDS = ("epoch", "step", "kind", "lr", "loss", "offset", "pose", "trans", "rot",
              "skipped", "val_adds_auc", "val_add_s_auc", "val_adds_below_2cm",
              "val_add_s_below_01d", "val_rot_median_deg", "val_rot_p90_deg", "val_kp_err_mm",
              "val_kp_spread_ratio", "val_floor_add_s_auc", "val_count", "seconds")
VAL_KEYS = ("adds_auc", "add_s_auc", "adds_below_2cm", "add_s_below_01d", "rot_median_deg",
            "rot_p90_deg", "kp_err_mm", "kp_spread_ratio", "floor_add_s_auc")
LOSS_KEYS = ("loss", "offset", "pose", "trans", "rot")
AMP_DTYPES = ("bf16", "fp16")
DIST_BACKENDS = ("auto", "gloo", "nccl")


def check_training_options(cfg) -> None:
    """The checks every training stage's config shares (estimator and refiner): schedule,
    positive counts, validation fraction (None allowed), learning rate, workers and device."""
    if cfg.lr_schedule not in LR_SCHEDULES:
        raise ConfigError(f"lr_schedule must be one of {LR_SCHEDULES}, got {cfg.lr_schedule!r}")
    for name in ("epochs", "batch_size", "log_every", "val_max_samples", "lr_step_epochs"):
        if getattr(cfg, name) < 1:
            raise ConfigError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    if cfg.val_fraction is not None and not 0.0 <= cfg.val_fraction < 1.0:
        raise ConfigError(f"val_fraction must be in [0, 1), got {cfg.val_fraction}")
    if not cfg.lr > 0:
        raise ConfigError("lr must be > 0")
    if cfg.num_workers < 0:
        raise ConfigError("num_workers must be >= 0")
    if cfg.device not in ("auto", "cpu", "cuda") and not cfg.device.startswith("cuda:"):
        raise ConfigError(f"device must be auto, cpu or cuda[:N], got {cfg.device!r}")


def _section(module: str, name: str):
    """The config class ``module.name``, imported on demand.

    The nested sections of :class:`TrainConfig` (loss, network, data) live in modules that
    import torch; their annotations call this, so they are resolved (by
    ``typing.get_type_hints``) only when a configuration is built, never by the CLI parser.
    """
    return getattr(importlib.import_module(module), name)


def _factory(module: str, name: str) -> Callable:
    return lambda: _section(module, name)()


@dataclass
class TrainOptions:
    """The scalar options of the train stage (the ``rede train`` flags)."""
    epochs: int = field(default=30, metadata={"help": "training epochs"})
    batch_size: int = field(default=16, metadata={
        "help": "samples per step, over all processes under torchrun (each takes an equal share)"})
    lr: float = field(default=1e-3, metadata={"help": "Adam learning rate"})
    weight_decay: float = field(default=0.0, metadata={"help": "Adam weight decay"})
    lr_schedule: str = field(default="cosine", metadata={
        "help": "learning-rate schedule over epochs", "choices": LR_SCHEDULES})
    lr_min: float = field(default=1e-5, metadata={"help": "final learning rate (cosine)"})
    lr_step_epochs: int = field(default=10, metadata={"help": "epochs per step (step)"})
    lr_gamma: float = field(default=0.3, metadata={"help": "factor per step (step)"})
    grad_clip: Optional[float] = field(default=10.0, metadata={
        "help": "clip the gradient norm to this (None: no clipping)"})
    num_workers: int = field(default=2, metadata={"help": "data-loader worker processes"})
    seed: int = field(default=0, metadata={"help": "seed of everything random"})
    val_split: Optional[str] = field(default=None, metadata={
        "help": "validation split of the same data set (default: hold out scenes)"})
    val_fraction: float = field(default=0.1, metadata={
        "help": "fraction of the training split's scenes held out for validation "
                "when no --val-split is given (0: no validation); with several data sets, "
                "of the first one's scenes"})
    val_max_samples: int = field(default=200, metadata={
        "help": "validate on at most this many (evenly spread) samples"})
    oversample_objects: Optional[list[int]] = field(default=None, metadata={
        "help": "object ids drawn oversample_factor times as often as the others (each "
                "epoch then draws its samples with replacement; None: a plain shuffle)"})
    oversample_factor: float = field(default=1.0, metadata={
        "help": "relative draw weight of the oversample_objects' samples"})
    max_train_scenes: Optional[int] = field(default=None, metadata={
        "help": "train on the first N scenes of the split only (after the validation "
                "scenes are held out; None: all)"})
    temperature: float = field(default=0.002, metadata={
        "help": "DOE softmax temperature, metres"})
    n_residual_points: Optional[int] = field(default=128, metadata={
        "help": "scene points scoring the DOE candidates (None: all)"})
    n_residual_model_points: Optional[int] = field(default=256, metadata={
        "help": "model points scoring the DOE candidates (None: all)"})
    distance_field: Optional[int] = field(default=None, metadata={
        "help": "read the pose loss's and the validation's DOE residuals from distance "
                "fields of the whole model clouds, this many grid nodes per axis "
                "(rede.distance_field; 64: the inference default), instead of k-d-tree "
                "queries on n_residual_model_points random model points (None, how the "
                "shipped model trained)"})
    pose_loss_start_epoch: int = field(default=5, metadata={
        "help": "first epoch (0-based) with the DOE pose loss; before it offsets only"})
    pose_weight_gradient: bool = field(default=False, metadata={
        "help": "let the pose loss's gradient flow through the DOE candidate weights (the "
                "residuals); off: the residuals are computed without gradient, as in the "
                "published REDE code, and the gradient reaches the keypoints through the "
                "candidate poses only"})
    crop_cache: bool = field(default=True, metadata={
        "help": "decode each training sample's crop once and augment the cached crop "
                "(rede.crop_cache; ground-truth masks only)"})
    keep_freed_memory: bool = field(default=True, metadata={
        "help": "glibc malloc keeps freed memory mapped for reuse instead of returning it "
                "each step (rede.core.memory; spares the page faults of re-allocating the "
                "same tensors every step; nothing computed changes)"})
    crop_cache_dir: Optional[str] = field(default=None, metadata={
        "help": "where the crop cache lives (default: $REDE_CACHE_DIR/crops)"})
    datasets: Optional[list[str]] = field(default=None, metadata={
        "help": "more BOP data sets trained on together with --data: DIR or DIR:SPLIT each "
                "(rede.multi_data; the first data set's models serve all)"})
    init_from: Optional[str] = field(default=None, metadata={
        "help": "start a new run from this checkpoint's network weights (same objects and "
                "network; a fresh optimiser and schedule), e.g. to fine-tune with another loss"})
    device: str = field(default="auto", metadata={"help": "cpu, cuda or auto"})
    max_steps_per_epoch: Optional[int] = field(default=None, metadata={
        "help": "stop each epoch after this many steps (None: whole split)"})
    log_every: int = field(default=10, metadata={"help": "log.csv row every N steps"})
    tensorboard: bool = field(default=False, metadata={
        "help": "also write TensorBoard events (when tensorboard is installed)"})
    amp: bool = field(default=False, metadata={
        "help": "mixed precision: autocast the network (CUDA: amp_dtype; CPU: bf16 only)"})
    amp_dtype: str = field(default="bf16", metadata={
        "help": "autocast dtype: bf16, or fp16 with a GradScaler", "choices": AMP_DTYPES})
    dist_backend: str = field(default="auto", metadata={
        "help": "torch.distributed backend under torchrun (auto: nccl on CUDA, gloo on the CPU)",
        "choices": DIST_BACKENDS})
    sync_batchnorm: bool = field(default=True, metadata={
        "help": "under torchrun on CUDA, BatchNorm statistics over the global batch"})

    def __post_init__(self):
        if self.val_fraction is None:
            raise ConfigError("val_fraction must be a number in [0, 1), got None")
        check_training_options(self)
        if not self.temperature > 0:
            raise ConfigError("temperature must be > 0")
        if self.max_train_scenes is not None and self.max_train_scenes < 1:
            raise ConfigError(f"max_train_scenes must be >= 1, got {self.max_train_scenes}")
        if self.pose_loss_start_epoch < 0:
            raise ConfigError("pose_loss_start_epoch must be >= 0")
        if not self.oversample_factor > 0:
            raise ConfigError(f"oversample_factor must be > 0, got {self.oversample_factor}")
        if self.amp_dtype not in AMP_DTYPES:
            raise ConfigError(f"amp_dtype must be one of {AMP_DTYPES}, got {self.amp_dtype!r}")
        if self.dist_backend not in DIST_BACKENDS:
            raise ConfigError(f"dist_backend must be one of {DIST_BACKENDS}, "
                              f"got {self.dist_backend!r}")


@dataclass
class TrainConfig(TrainOptions):
    """The whole train stage: :class:`TrainOptions` plus the loss, network and data sections
    (YAML mappings ``loss:``, ``network:``, ``data:``).  ``network.n_objects`` and
    ``network.num_keypoints`` are set from the data set's object table."""
    loss: _section("rede.loss", "LossConfig") = field(  # noqa: F821 - resolved lazily
        default_factory=_factory("rede.loss", "LossConfig"))
    network: _section("rede.network", "NetworkConfig") = field(
        default_factory=_factory("rede.network", "NetworkConfig"))
    data: _section("rede.data", "DataConfig") = field(
        default_factory=_factory("rede.data", "DataConfig"))


def learning_rate(cfg: TrainOptions, epoch: int) -> float:
    """The learning rate of 0-based ``epoch``: cosine from ``lr`` to ``lr_min`` over
    ``epochs``, ``lr * lr_gamma ** (epoch // lr_step_epochs)``, or constant."""
    if cfg.lr_schedule == "cosine":
        frac = epoch / max(1, cfg.epochs - 1) if cfg.epochs > 1 else 0.0
        return cfg.lr_min + (cfg.lr - cfg.lr_min) * 0.5 * (1.0 + math.cos(math.pi * frac))
    if cfg.lr_schedule == "step":
        return cfg.lr * cfg.lr_gamma ** (epoch // cfg.lr_step_epochs)
    return cfg.lr


def every_step_trains_every_parameter(cfg: TrainOptions, start_epoch: int) -> bool:
    """Whether every training step from 0-based ``start_epoch`` on gives every network
    parameter a gradient.  The confidence head is the one part that can go without: it
    learns only from the confidence loss (``loss.confidence_weight > 0``) or through the DOE
    pose loss (``loss.use_pose_loss``, from ``pose_loss_start_epoch``).  Under torchrun,
    DistributedDataParallel needs ``find_unused_parameters`` only where this is False; where
    it is True that search is an extra pass over the autograd graph every step, which
    PyTorch warns about in every process."""
    if cfg.loss.confidence_weight > 0:
        return True
    return cfg.loss.use_pose_loss and start_epoch >= cfg.pose_loss_start_epoch


def epoch_seed(seed: int, epoch: int, stream: int = 0, rank: int = 0) -> int:
    """A 63-bit seed for ``(seed, epoch, stream)`` (stream 0: shuffling, 1: DOE, 2: torch);
    processes of rank > 0 of a distributed run get their own streams 1 and 2."""
    import numpy as np

    keys = [seed, epoch, stream] + ([rank] if rank else [])
    return int(np.random.SeedSequence(keys).generate_state(1, np.uint64)[0] >> np.uint64(1))


# --------------------------------------------------------------------------- data
class SceneSubset:
    """The instances of a :class:`rede.data.BOPFrameSource` that belong to some scenes
    (a frame source itself: ``__len__``, ``obj_id(i)``, ``load(i)``, ``refs``)."""

    def __init__(self, source, scene_ids):
        import numpy as np

        self.source = source
        self.root, self.split = getattr(source, "root", None), getattr(source, "split", None)
        keep = np.isin(source.refs[:, 0], np.asarray(sorted(scene_ids), np.int64))
        self.indices = np.flatnonzero(keep)
        self.refs = source.refs[self.indices]

    def __len__(self) -> int:
        return len(self.indices)

    def obj_id(self, i: int) -> int:
        return self.source.obj_id(int(self.indices[i]))

    def load(self, i: int, images=None):
        if images is None:
            return self.source.load(int(self.indices[i]))
        return self.source.load(int(self.indices[i]), images=images)


def split_scenes(scene_ids, fraction: float, seed: int) -> tuple[list[int], list[int]]:
    """Hold out ``round(fraction * n)`` (at least 1) of ``n`` scenes, drawn with ``seed``
    -> (train scene ids, validation scene ids), both sorted."""
    import numpy as np

    ids = sorted(int(s) for s in scene_ids)
    if fraction <= 0:
        return ids, []
    if len(ids) < 2:
        raise ConfigError(f"val_fraction {fraction} needs at least 2 scenes to hold one out, "
                          f"the split has {len(ids)}; give --val-split or --val-fraction 0")
    n_val = min(len(ids) - 1, max(1, int(round(fraction * len(ids)))))
    perm = np.random.default_rng(np.random.SeedSequence([seed, 12345])).permutation(len(ids))
    val = sorted(ids[i] for i in perm[:n_val])
    held = set(val)
    return [s for s in ids if s not in held], val


def _parts(cfg: TrainConfig, data_root, split: str) -> list[tuple[Path, str]]:
    """The (root, split) data sets of a run: ``data_root`` (one folder, or a list of
    ``DIR`` / ``DIR:SPLIT``) and ``cfg.datasets``."""
    from rede.multi_data import parse_data_sets
    roots = list(data_root) if isinstance(data_root, (list, tuple)) else [data_root]
    return parse_data_sets(roots + list(cfg.datasets or []), split)


def build_datasets(cfg: TrainConfig, data_root, split: str):
    """-> (object table, train PoseDataset, validation PoseDataset or None, description).

    ``data_root``: a BOP data set folder, or several (see :func:`_parts`), joined by
    :class:`rede.multi_data.ConcatSource`."""
    from rede.data import BOPFrameSource, PoseDataset
    from rede.keypoints import load_object_table
    from rede.multi_data import ConcatSource, check_models

    d = cfg.data
    parts = _parts(cfg, data_root, split)
    if len(parts) > 1:
        check_models(parts)
    first_root, first_split = parts[0]
    objects = load_object_table(first_root, d.obj_ids, d.n_model_points, d.n_fps_keypoints)
    sources = [BOPFrameSource(r, s, d.min_visib_fract, d.min_valid_points, d.obj_ids)
               for r, s in parts]
    source = sources[0] if len(sources) == 1 else ConcatSource(sources)
    val_source, desc = None, "no validation"
    if cfg.val_split:
        val_source = BOPFrameSource(first_root, cfg.val_split, d.min_visib_fract,
                                    d.min_valid_points, d.obj_ids)
        desc = f"validation split {cfg.val_split!r}"
    elif cfg.val_fraction > 0:
        # held out of the first data set only (its scene ids are unchanged in a ConcatSource,
        # see rede.multi_data): adding data sets leaves the validation scenes as they were,
        # so runs with and without the extra data are validated on the same samples
        from rede.multi_data import SCENE_STRIDE
        all_scenes = sorted(set(int(s) for s in source.refs[:, 0]))
        first_scenes = [s for s in all_scenes if s < SCENE_STRIDE]
        train_ids, val_ids = split_scenes(first_scenes, cfg.val_fraction, cfg.seed)
        train_ids += [s for s in all_scenes if s >= SCENE_STRIDE]
        source, val_source = SceneSubset(source, train_ids), SceneSubset(source, val_ids)
        desc = f"validation scenes {val_ids} of {first_split!r}" + (
            "" if len(parts) == 1 else f" (the first of {len(parts)} data sets)")
    if cfg.max_train_scenes is not None:
        scenes = sorted(set(int(s) for s in source.refs[:, 0]))
        source = SceneSubset(source, scenes[:cfg.max_train_scenes])
    name = " + ".join(str(Path(r) / s) for r, s in parts)
    train_ds = PoseDataset(source, objects, d, train=True, seed=cfg.seed, name=name)
    val_ds = None if val_source is None else PoseDataset(
        val_source, objects, d, train=False, seed=cfg.seed, name=f"{name} (validation)")
    return objects, train_ds, val_ds, desc


def split_crop_cache(cfg: TrainConfig, data_root, split: str, source, dist,
                     progress: bool = False):
    """The :class:`rede.crop_cache.CropCache` of the whole ``split`` (every object, every
    scene), viewed as the samples of ``source``: one cache serves every subset of a split.
    Several data sets (:func:`_parts`): one cache each, joined
    (:class:`rede.multi_data.ConcatCropCache`).  Built by the main process
    (``dist``: :class:`rede.distributed.Dist`), opened by the others."""
    from rede.crop_cache import build_crop_cache, default_cache_root
    from rede.data import BOPFrameSource
    from rede.multi_data import ConcatCropCache

    d = cfg.data
    root = Path(cfg.crop_cache_dir) if cfg.crop_cache_dir else default_cache_root()
    caches = []
    for data, sub in _parts(cfg, data_root, split):
        whole = BOPFrameSource(data, sub, d.min_visib_fract, d.min_valid_points)
        args = (whole, root, d.crop_size, d.crop_scale, d.crop_margin)
        crops = build_crop_cache(*args, workers=cfg.num_workers, progress=progress) \
            if dist.is_main else None
        dist.barrier()               # one process builds it, the others then open it
        caches.append(build_crop_cache(*args) if crops is None else crops)
    whole = caches[0] if len(caches) == 1 else ConcatCropCache(caches)
    return whole.view(source.refs)


def attach_crop_cache(cfg: TrainConfig, data_root, split: str, train_ds, dist,
                      progress: bool = False) -> bool:
    """Let ``train_ds`` draw its samples from the split's crop cache (:func:`split_crop_cache`)
    when ``cfg.crop_cache`` is on and the masks are the ground truth's, the only ones the cache
    holds. -> whether it does."""
    if not (cfg.crop_cache and cfg.data.mask_source == "gt"):
        return False
    train_ds.use_crop_cache(split_crop_cache(cfg, data_root, split, train_ds.source, dist,
                                             progress))
    return True


def _stack_transforms(rows, device):
    """Per-object lists of (4, 4) transforms, the identity first -> ((n_obj, S, 4, 4) float32
    identity-padded, (n_obj, S) bool mask of the real rows); (None, None) when every list
    holds the identity only."""
    import numpy as np
    import torch

    S = max(len(r) for r in rows)
    if S == 1:
        return None, None
    T = torch.eye(4).repeat(len(rows), S, 1, 1)
    mask = torch.zeros(len(rows), S, dtype=torch.bool)
    for k, ts in enumerate(rows):
        T[k, :len(ts)] = torch.tensor(np.stack(ts), dtype=torch.float32)
        mask[k, :len(ts)] = True
    return T.to(device), mask.to(device)


def symmetry_tables(objects, device):
    """Per head index: (n_obj, S, 4, 4) model -> model transforms (identity first, then the
    discrete symmetries, identity-padded) and (n_obj, S) bool mask; (None, None) when no
    object has a discrete symmetry."""
    import numpy as np

    return _stack_transforms([[np.eye(4), *objects[i].sym_discrete] for i in objects.obj_ids],
                             device)


def offset_symmetry_tables(objects, device, continuous_steps: int = 36):
    """Per head index: (n_obj, S, 4, 4) model -> model transforms for the symmetric offset
    loss (:func:`rede.loss.symmetric_offset_loss`): the identity, the discrete symmetries
    and, for a continuous one, rotations about its axis (through its offset point) in
    ``360 / continuous_steps`` degree steps; with the (n_obj, S) bool mask of the real rows.
    (None, None) when no object is symmetric."""
    import numpy as np
    import roma
    import torch

    angles = torch.arange(1, continuous_steps, dtype=torch.float64) * (2 * np.pi / continuous_steps)
    rows = []
    for i in objects.obj_ids:
        o = objects[i]
        ts = [np.eye(4), *o.sym_discrete]
        for axis, offset in o.sym_continuous:
            a = torch.tensor(axis, dtype=torch.float64)
            R = roma.rotvec_to_rotmat(angles[:, None] * (a / a.norm())).numpy()  # (S-1, 3, 3)
            c = np.asarray(offset, np.float64)
            T = np.tile(np.eye(4), (len(R), 1, 1))
            T[:, :3, :3], T[:, :3, 3] = R, c - R @ c
            ts += list(T)
        rows.append(ts)
    return _stack_transforms(rows, device)


# --------------------------------------------------------------------------- logging
class RunLog:
    """``RUN/log.csv`` (append, flushed per row) and optional TensorBoard events.

    ``keep_before_epoch``: on resuming, keep the existing rows of earlier epochs (None: start
    a new file); ``fields``: the CSV columns (the first three ``epoch, step, kind``; default
    this stage's :data:`LOG_FIELDS`).
    """

    def __init__(self, path: Path, keep_before_epoch: int | None, tensorboard: bool,
                 fields: tuple[str, ...] = LOG_FIELDS):
        self.path = Path(path)
        self.fields = tuple(fields)
        rows = []
        if keep_before_epoch is not None and self.path.is_file():
            with open(self.path, newline="") as f:
                rows = [r for r in csv.DictReader(f) if int(r["epoch"]) < keep_before_epoch]
        import io

        from rede.core.bop import atomic_write_bytes

        buf = io.StringIO()
        w = csv.DictWriter(buf, self.fields, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
        atomic_write_bytes(self.path, buf.getvalue().encode())
        self._file = open(self.path, "a", newline="")
        self._csv = csv.DictWriter(self._file, self.fields)
        self.tb = None
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
                self.tb = SummaryWriter(str(self.path.parent / "tb"))
            except ImportError:
                pass

    def write(self, row: dict) -> None:
        self._csv.writerow({k: _fmt(row.get(k)) for k in self.fields})
        self._file.flush()
        if self.tb is not None:
            for k in self.fields[3:]:
                v = row.get(k)
                if isinstance(v, (int, float)) and v is not None and math.isfinite(v):
                    self.tb.add_scalar(f"{row['kind']}/{k}", v, int(row["step"]))

    def close(self) -> None:
        self._file.close()
        if self.tb is not None:
            self.tb.close()


def _fmt(v):
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return v


# --------------------------------------------------------------------------- training
def resolve_device(name: str):
    import torch

    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r} asked for, but CUDA is not available")
    return torch.device(name)


def check_resume_config(cfg: TrainConfig, stored: dict, path: Path,
                        options_cls: type = TrainOptions,
                        resumable: tuple[str, ...] = RESUMABLE_CHANGES) -> None:
    """ConfigError naming the fields where ``cfg`` differs from a checkpoint's config.

    ``options_cls``: the stage's scalar options, whose defaults fill options added since the
    checkpoint was written; ``resumable``: the fields that may differ. An option added to a
    nested section (``loss``, ``network``, ``data``) since then takes its value in ``cfg``
    when that value is the option's default, so that a new option that is off leaves old
    runs resumable.
    """
    now = to_dict(cfg)
    # options added since the checkpoint was written take their defaults
    stored = {**{k: v for k, v in to_dict(options_cls()).items() if k not in stored}, **stored}
    stored = {k: _fill_new_defaults(v, now.get(k), getattr(cfg, k, None)) for k, v in stored.items()}
    diff = sorted(k for k in set(now) | set(stored)
                  if k not in resumable and now.get(k) != stored.get(k))
    if diff:
        raise ConfigError(f"--resume: the configuration differs from {path} in {diff}; "
                          f"resume with the stored one (only {list(resumable)} "
                          f"may change) or train into another folder")


def _fill_new_defaults(stored, now, section):
    """``stored`` (a section dict of a checkpoint's config) with the fields it lacks taken
    from ``now`` where they equal the default of ``section``'s dataclass field."""
    if not (isinstance(stored, dict) and isinstance(now, dict) and dataclasses.is_dataclass(section)):
        return stored
    try:
        defaults = to_dict(type(section)())
    except Exception:  # noqa: BLE001 - a section without defaults for every field
        return stored
    extra = {k: v for k, v in now.items() if k not in stored and k in defaults and defaults[k] == v}
    return {**stored, **extra}


def validate(estimator, val_ds, max_samples: int, batch_size: int, num_workers: int,
             progress: bool, dist=None) -> dict:
    """Mean-over-objects validation metrics {adds_auc, add_s_auc, adds_below_2cm,
    add_s_below_01d, count}, the learning diagnostics over all samples {rot_median_deg,
    rot_p90_deg (non-symmetric objects), kp_err_mm, kp_spread_ratio} and the floor's
    ADD(-S) AUC (true centroid + random rotation, ``floor_add_s_auc``) on at most
    ``max_samples`` evenly spread samples.

    ``dist``: a :class:`rede.distributed.Dist`; each process estimates every N-th sample and
    the per-sample results are gathered, so that every process returns the same metrics.
    """
    import numpy as np

    from rede.evaluate import evenly_spaced, run_estimator, summarize

    indices = evenly_spaced(len(val_ds), max_samples)
    if dist is None or not dist.enabled:
        samples = run_estimator(estimator, val_ds, indices, batch_size, num_workers, progress,
                                desc="validate")
    else:
        mine = run_estimator(estimator, val_ds, indices[dist.rank::dist.world_size],
                             batch_size, num_workers, progress, desc="validate")
        parts = dist.all_gather_object(mine)
        samples = {k: np.concatenate([part[k] for part in parts]) for k in mine}
    summary = summarize(samples)
    mean, rot = summary["mean"], summary["rotation"]["all"]
    values = {**mean, **rot, "floor_add_s_auc": summary["floor"]["mean"]["add_s_auc"]}
    return {**{k: float(values[k]) for k in VAL_KEYS}, "count": int(mean["count"])}


def train(cfg: TrainConfig, data_root: str | Path, split: str, out_dir: str | Path,
          progress: bool = True, resume: bool = False,
          on_epoch_end: Callable[[int, dict], None] | None = None) -> dict:
    """Train REDE on ``split`` of the BOP data set ``data_root`` into run folder ``out_dir``
    (``data_root`` may be a list of data sets, ``DIR`` or ``DIR:SPLIT`` each, trained on
    together with ``cfg.datasets``: :mod:`rede.multi_data`).

    ``resume``: continue from ``out_dir/last.pt`` (from scratch when there is none); without
    it an existing ``last.pt`` is an error.  ``on_epoch_end(epoch, row)`` is called after each
    epoch's checkpoint is written (in every process).  Returns {"history": [per-epoch rows],
    "last": Path, "best": Path or None, "best_metric": float or None, "step": int,
    "epochs_run": int, "rank": this process's rank (0 without torchrun)}.

    Under torchrun (``RANK`` / ``WORLD_SIZE`` / ``LOCAL_RANK`` set) the process group is
    initialised here (:func:`rede.distributed.process_group`) and the model is trained with
    ``DistributedDataParallel`` (see the module docstring).
    """
    from rede.core.memory import keep_freed_memory
    from rede.distributed import process_group

    if cfg.keep_freed_memory:       # process-wide, like the thread count; workers inherit it
        keep_freed_memory()
    with process_group(cfg.dist_backend, cfg.device) as dist:
        roots = [Path(r) for r in data_root] if isinstance(data_root, (list, tuple)) \
            else Path(data_root)
        return _train(cfg, roots, split, Path(out_dir), progress, resume, on_epoch_end, dist)


def make_adam(params, lr: float, weight_decay: float = 0.0):
    """``torch.optim.Adam`` with PyTorch's fused kernel where the parameters' device has one
    (the CPU and CUDA): one kernel over every parameter instead of a loop of small tensor
    ops per parameter, the same update up to float rounding; the plain implementation
    elsewhere.  Its state dict is the plain one's, so checkpoints move between the two."""
    import torch

    params = list(params)
    try:
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay, fused=True)
    except (RuntimeError, ValueError):      # a device without the fused kernel
        return torch.optim.Adam(params, lr=lr, weight_decay=weight_decay)


def local_batch_size(batch_size: int, world_size: int) -> int:
    """Each process's share of the global ``batch_size`` (ConfigError unless it divides)."""
    if batch_size % world_size:
        raise ConfigError(f"batch_size {batch_size} is the global batch: it must be a "
                          f"multiple of the number of processes, {world_size}")
    return batch_size // world_size


def cpu_has_native_bf16() -> bool:
    """Whether this CPU computes bf16 natively (``avx512_bf16`` or AMX in /proc/cpuinfo);
    False where that cannot be read."""
    try:
        flags = Path("/proc/cpuinfo").read_text().split()
    except OSError:
        return False
    return "avx512_bf16" in flags or "amx_bf16" in flags


def _amp(cfg: TrainConfig, device):
    """-> (autocast dtype or None, GradScaler or None) for ``cfg.amp`` on ``device``."""
    import torch

    if not cfg.amp:
        return None, None
    if device.type == "cpu":
        if cfg.amp_dtype != "bf16":
            raise ConfigError(f"amp_dtype {cfg.amp_dtype!r} is not supported on the CPU "
                              f"(autocast there takes bf16): use --amp-dtype bf16 or --no-amp")
        if not cpu_has_native_bf16():
            logger.warning("amp on the CPU: this CPU has no native bf16 (avx512_bf16 / AMX); "
                           "bf16 steps will be slower than float32 ones")
        return torch.bfloat16, None
    if device.type != "cuda":
        return None, None
    if cfg.amp_dtype == "bf16":
        if not torch.cuda.is_bf16_supported():
            raise ConfigError("amp_dtype bf16 is not supported by this GPU; use --amp-dtype fp16")
        return torch.bfloat16, None
    return torch.float16, torch.amp.GradScaler("cuda")


@dataclass
class _Run:
    """What a training run carries from step to step and epoch to epoch (built by
    :func:`_open_run`)."""
    cfg: TrainConfig
    dist: object
    net: object                 # the model, wrapped for DDP when distributed
    model: object
    optimizer: object
    scaler: object | None
    amp_dtype: object | None
    settings: object            # rede.api.EstimatorSettings of the DOE in the loss
    estimator: object           # rede.api.PoseEstimator for validation
    symmetry: tuple             # (sym_T, sym_mask, off_T, off_mask): see symmetry_tables
    loader: object
    sampler: object
    train_ds: object
    val_ds: object | None
    objects: object
    local_batch: int
    drop_last: bool
    last_path: Path
    best_path: Path
    log: RunLog | None
    start_epoch: int = 0
    step: int = 0
    history: list = field(default_factory=list)
    best_metric: float | None = None


def _open_run(cfg: TrainConfig, data_root, split: str, out_dir: Path, progress: bool,
              resume: bool, dist) -> _Run:
    """Data sets, model, optimiser and loader of a run; with ``resume``, their state from
    ``out_dir/last.pt``. Writes ``out_dir/config.yaml`` (the main process)."""
    import torch
    import yaml
    from torch.utils.data import DataLoader

    from rede.api import EstimatorSettings, PoseEstimator
    from rede.checkpoint import load_checkpoint
    from rede.core.atomic import atomic_write_bytes
    from rede.data import worker_init_fn
    from rede.distributed import ShardSampler, unwrap
    from rede.doe import MINIMAL_BANK
    from rede.network import REDENet

    last_path, best_path = out_dir / "last.pt", out_dir / "best.pt"
    state = None
    if resume and last_path.is_file():
        state = load_checkpoint(last_path)
    elif last_path.exists() and not resume:
        raise UserError(f"{last_path} exists: pass --resume to continue that run, or choose "
                        f"another --out")
    local_batch = local_batch_size(cfg.batch_size, dist.world_size)
    device = dist.device

    objects, train_ds, val_ds, val_desc = build_datasets(cfg, data_root, split)
    attach_crop_cache(cfg, data_root, split, train_ds, dist, progress)
    K = cfg.data.n_fps_keypoints + 1
    cfg = dataclasses.replace(cfg, network=dataclasses.replace(
        cfg.network, n_objects=len(objects), num_keypoints=K))
    if state is not None:
        check_resume_config(cfg, state["config"], last_path)
    amp_dtype, scaler = _amp(cfg, device)
    if dist.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_bytes(out_dir / "config.yaml",
                           yaml.safe_dump(to_dict(cfg), sort_keys=False).encode())

    torch.manual_seed(cfg.seed)
    model = REDENet(cfg.network).to(device)
    if state is not None:
        model.load_state_dict(state["model"])
    elif cfg.init_from is not None:
        _init_weights(model, cfg.init_from, objects)
    start_epoch = int(state["epoch"]) if state is not None else 0
    net = dist.wrap(model, cfg.sync_batchnorm,     # model itself in one process
                    find_unused_parameters=not every_step_trains_every_parameter(
                        cfg, start_epoch))
    model = unwrap(net)
    optimizer = make_adam(model.parameters(), cfg.lr, cfg.weight_decay)
    step, history = 0, []
    if state is not None:
        optimizer.load_state_dict(state["optimizer"])
        step, history = int(state["step"]), state["history"]
        if scaler is not None and "grad_scaler" in (state.get("extra") or {}):
            scaler.load_state_dict(state["extra"]["grad_scaler"])
    val_hist = [h["val_add_s_auc"] for h in history if h.get("val_add_s_auc") is not None]

    # the pose loss and the validation keep the paper's minimal bank (the inference default,
    # rede.doe.inference_bank, is larger): every run's loss and log stay comparable
    settings = EstimatorSettings(method="doe", temperature=cfg.temperature,
                                 bank_sizes=MINIMAL_BANK,
                                 n_residual_points=cfg.n_residual_points,
                                 n_model_points=(cfg.n_residual_model_points
                                                 if cfg.distance_field is None else None),
                                 distance_field=cfg.distance_field, seed=cfg.seed,
                                 residual_grad=cfg.pose_weight_gradient)
    estimator = PoseEstimator(model, objects, cfg.data, settings, device)
    log = RunLog(out_dir / "log.csv", start_epoch if state is not None else 0,
                 cfg.tensorboard) if dist.is_main else None
    # one sampler for every run (a one-process run is rank 0 of 1): each epoch's order is
    # the shuffle a DataLoader would draw from epoch_seed(seed, epoch, 0), and the loader
    # (with persistent workers) is made once
    drop_last = len(train_ds) > cfg.batch_size
    sampler = ShardSampler(train_ds, dist.world_size, dist.rank,
                           lambda e: epoch_seed(cfg.seed, e, 0),
                           weights=oversample_weights(cfg, train_ds.source))
    loader = DataLoader(
        train_ds, batch_size=local_batch, sampler=sampler, num_workers=cfg.num_workers,
        worker_init_fn=worker_init_fn, drop_last=drop_last,
        persistent_workers=cfg.num_workers > 0)
    if progress:
        procs = f", {dist.world_size} processes ({dist.backend})" if dist.enabled else ""
        logger.info(f"training on {len(train_ds)} samples of {train_ds.name}, {val_desc} "
                    f"({0 if val_ds is None else len(val_ds)} samples), {len(objects)} objects, "
                    f"device {device}{procs}, epochs {start_epoch + 1}..{cfg.epochs}")
    return _Run(cfg=cfg, dist=dist, net=net, model=model, optimizer=optimizer, scaler=scaler,
                amp_dtype=amp_dtype, settings=settings, estimator=estimator,
                symmetry=symmetry_tables(objects, device) + offset_symmetry_tables(objects, device),
                loader=loader, sampler=sampler, train_ds=train_ds, val_ds=val_ds,
                objects=objects, local_batch=local_batch, drop_last=drop_last,
                last_path=last_path, best_path=best_path, log=log, start_epoch=start_epoch,
                step=step, history=history, best_metric=max(val_hist) if val_hist else None)


def oversample_weights(cfg: TrainConfig, source) -> list[float] | None:
    """The per-sample draw weights of ``cfg.oversample_objects`` (``cfg.oversample_factor``
    for their samples, 1 for the rest) over the frame source ``source``, or None for a plain
    shuffle; ConfigError naming the ids the training split does not hold."""
    if not cfg.oversample_objects or cfg.oversample_factor == 1.0:
        return None
    ids = [int(source.obj_id(i)) for i in range(len(source))]
    chosen = set(int(o) for o in cfg.oversample_objects)
    missing = sorted(chosen - set(ids))
    if missing:
        raise ConfigError(f"oversample_objects {missing}: no training sample of these objects "
                          f"(the split holds {sorted(set(ids))})")
    return [cfg.oversample_factor if i in chosen else 1.0 for i in ids]


def _init_weights(model, path, objects) -> None:
    """Load the network weights of the checkpoint ``path`` into ``model``; UserError naming
    the file when its objects or network shape differ from this run's."""
    from rede.checkpoint import load_checkpoint

    state = load_checkpoint(path)
    theirs = sorted(int(i) for i in state["objects"])
    if theirs != sorted(int(i) for i in objects.obj_ids):
        raise UserError(f"--init-from {path}: its objects {theirs} differ from this run's "
                        f"{[int(i) for i in objects.obj_ids]}")
    if state.get("ensemble"):
        logger.warning("--init-from %s is an ensemble of %d networks: starting from its first "
                       "member", path, 1 + len(state["ensemble"]))
    try:
        model.load_state_dict(state["model"])
    except RuntimeError as e:
        raise UserError(f"--init-from {path}: its network does not fit this run's "
                        f"configuration ({str(e).splitlines()[0]})") from None


def _train_step(run: _Run, batch: dict, use_pose: bool, loss_cfg, doe_gen) -> dict | None:
    """One optimiser step on ``batch``: network, DOE (when ``use_pose``), loss, backward
    (through the grad scaler under AMP), clipping. -> the step's loss values, or None when
    the loss was not finite and the step was skipped (in every process alike)."""
    import torch

    from rede.api import predict_pose
    from rede.loss import keypoint_offsets, rede_loss

    cfg, dist, device = run.cfg, run.dist, run.dist.device
    sym_T, sym_mask, off_T, off_mask = run.symmetry

    # the confidences are read by the DOE (the pose loss) and the confidence loss only: a
    # step with neither skips the confidence head (its parameters get no gradient either way)
    with_conf = use_pose or loss_cfg.confidence_weight > 0

    def forward(*args):
        """The network under autocast; outputs back in float32 for the DOE and the loss."""
        with torch.autocast(device.type, dtype=run.amp_dtype):
            out = run.net(*args, with_conf=with_conf)
        return {k: v.float() if v is not None and v.is_floating_point() else v
                for k, v in out.items()}

    b = {k: v.to(device) for k, v in batch.items()}
    field = run.estimator.residual_field(b["obj_index"]) if use_pose else None
    out, est = predict_pose(forward if run.amp_dtype is not None
                            else functools.partial(run.net, with_conf=with_conf),
                            b["rgb"], b["points"], b["choose"],
                            b["obj_index"], b["keypoints"] if use_pose else None,
                            b["model_points"], run.settings, doe_gen, field)
    T = None if sym_T is None else sym_T[b["obj_index"]]
    M = None if sym_mask is None else sym_mask[b["obj_index"]]
    off_sym = None if off_T is None else {
        "points": b["points"], "keypoints": b["keypoints"],
        "transforms": off_T[b["obj_index"]], "mask": off_mask[b["obj_index"]]}
    # with the symmetry tables the loss computes the plain targets only if a term reads them
    kp_targets = None if off_sym is not None else \
        keypoint_offsets(b["keypoints"], b["R"], b["t"], b["points"])
    losses = rede_loss(out["offsets"], kp_targets,
                       None if est is None else est.R,
                       None if est is None else est.t, b["R"], b["t"],
                       b["symmetric"], b["model_points"], loss_cfg, T, M,
                       off_sym, points=b["points"], conf=out["conf"])
    run.optimizer.zero_grad(set_to_none=True)
    finite = torch.isfinite(losses["total"].detach())
    if dist.enabled:        # skip a step in every process, or in none
        finite = dist.all_true(bool(finite))
    if not finite:          # (DDP accepts a forward without a backward)
        return None
    if run.scaler is not None:
        run.scaler.scale(losses["total"]).backward()
        run.scaler.unscale_(run.optimizer)
    else:
        losses["total"].backward()
    if cfg.grad_clip is not None:
        norm = torch.nn.utils.clip_grad_norm_(run.model.parameters(), cfg.grad_clip)
        finite = bool(torch.isfinite(norm))
        if dist.enabled:
            finite = dist.all_true(finite)
        if not finite:      # a finite loss with a non-finite gradient: skip, keep the weights
            run.optimizer.zero_grad(set_to_none=True)
            if run.scaler is not None:
                run.scaler.update()
            return None
    if run.scaler is not None:
        run.scaler.step(run.optimizer)
        run.scaler.update()
    else:
        run.optimizer.step()
    return {"loss": losses["total"].item(),
            **{k: losses[k].item() for k in ("offset", "pose", "trans", "rot")}}


def _mean_over_processes(dist, sums: dict, count: int) -> dict:
    total = dist.all_reduce_sum([sums[k] for k in LOSS_KEYS])
    n = count * dist.world_size
    return {k: (v / n if n else float("nan")) for k, v in zip(LOSS_KEYS, total)}


def _run_epoch(run: _Run, epoch: int, progress: bool) -> dict:
    """The training steps of one epoch (a log row every ``log_every`` steps) -> the epoch's
    row: mean losses, learning rate, skipped steps."""
    import torch

    from rede.core.logs import progress_bar

    cfg, dist = run.cfg, run.dist
    torch.manual_seed(epoch_seed(cfg.seed, epoch, 2, dist.rank))
    run.train_ds.set_epoch(epoch)
    lr = learning_rate(cfg, epoch)
    for group in run.optimizer.param_groups:
        group["lr"] = lr
    use_pose = cfg.loss.use_pose_loss and epoch >= cfg.pose_loss_start_epoch
    loss_cfg = dataclasses.replace(cfg.loss, use_pose_loss=use_pose)
    run.sampler.set_epoch(epoch)
    doe_gen = torch.Generator(dist.device).manual_seed(epoch_seed(cfg.seed, epoch, 1, dist.rank))
    n_steps = len(run.loader) if cfg.max_steps_per_epoch is None else \
        min(len(run.loader), cfg.max_steps_per_epoch)
    if dist.enabled and run.drop_last:   # padding must not add a step the 1-process run lacks
        n_steps = min(n_steps, len(run.train_ds) // cfg.batch_size)
    sums = {k: 0.0 for k in LOSS_KEYS}
    window = {k: 0.0 for k in sums}
    done = skipped = in_window = 0
    run.net.train()
    bar = progress_bar(total=n_steps, desc=f"epoch {epoch + 1}/{cfg.epochs}",
                       enabled=progress, leave=False)
    for i, batch in enumerate(run.loader):
        if i >= n_steps:
            break
        vals = _train_step(run, batch, use_pose, loss_cfg, doe_gen)
        bar.update(1)
        if vals is None:
            skipped += 1
            continue
        run.step += 1
        done += 1
        in_window += 1
        for k, v in vals.items():
            sums[k] += v
            window[k] += v
        # refresh=False: shown at the bar's own pace (tqdm's mininterval), not redrawn each step
        bar.set_postfix(loss=f"{sums['loss'] / done:.4f}", refresh=False)
        if in_window == cfg.log_every:
            means = _mean_over_processes(dist, window, in_window)
            if run.log is not None:
                run.log.write({"epoch": epoch, "step": run.step, "kind": "step", "lr": lr,
                               "skipped": skipped, **means})
            window = {k: 0.0 for k in sums}
            in_window = 0
    bar.close()
    return {"epoch": epoch, "step": run.step, "kind": "epoch", "lr": lr, "skipped": skipped,
            **_mean_over_processes(dist, sums, done)}


def _end_epoch(run: _Run, epoch: int, row: dict, t0: float) -> bool:
    """Validation (into ``row``, with the epoch's seconds since ``t0``), the log row,
    ``last.pt`` and, when validation improved, ``best.pt``. -> whether it improved."""
    from rede.checkpoint import save_checkpoint

    cfg, dist = run.cfg, run.dist
    if run.val_ds is not None:
        dist.broadcast_buffers(run.model)   # BatchNorm statistics of rank 0 everywhere
        val = validate(run.estimator, run.val_ds, cfg.val_max_samples, run.local_batch,
                       cfg.num_workers, False, dist)
        row.update({f"val_{k}": val[k] for k in VAL_KEYS}, val_count=val["count"])
    row["seconds"] = time.perf_counter() - t0
    run.history.append(row)
    metric = row.get("val_add_s_auc")
    improved = metric is not None and (run.best_metric is None or metric > run.best_metric)
    if improved:
        run.best_metric = metric
    if dist.is_main:
        run.log.write(row)
        config_dict = to_dict(cfg)
        extra = {"grad_scaler": run.scaler.state_dict()} if run.scaler is not None else None
        save_checkpoint(run.last_path, run.model, run.optimizer, epoch + 1, config_dict,
                        run.objects, extra, step=run.step, history=run.history)
        if improved:
            save_checkpoint(run.best_path, run.model, None, epoch + 1, config_dict, run.objects,
                            {"best_metric": "val_add_s_auc"}, step=run.step, history=run.history)
        write_curves(run.log.path)
    dist.barrier()                      # the checkpoints are on disk for everyone
    return improved


#: ``log.csv`` columns drawn into ``RUN/curves.png`` after each epoch (those with values).
CURVE_COLUMNS = ("loss", "val_add_s_auc", "val_rot_median_deg", "val_kp_spread_ratio")


def write_curves(log_csv: Path, columns: tuple[str, ...] = CURVE_COLUMNS) -> Path | None:
    """``curves.png`` beside ``log_csv``: its epoch rows' loss and validation figures against
    the epoch (:func:`rede.plots.plot_training_curves`), so that a run's progress can be looked
    at instead of read. A plotting failure only warns: it must not stop a training run.
    -> the PNG's path, or None when nothing was drawn."""
    from rede.curves import epoch_rows, training_curve
    from rede.plots import plot_training_curves

    try:
        rows = epoch_rows(log_csv)
        cols = [c for c in columns if training_curve(rows, c)[0].size]
        if not cols:
            return None
        return plot_training_curves({Path(log_csv).parent.name: rows}, cols,
                                    Path(log_csv).parent / "curves.png")
    except Exception as e:             # noqa: BLE001 - a plot is never worth a lost run
        logger.warning("could not draw the training curves of %s: %s", log_csv, e)
        return None


def _epoch_summary(row: dict, epoch: int, epochs: int) -> str:
    """One line per epoch for the log: loss, learning rate and the validation figures."""
    msg = f"epoch {epoch + 1}/{epochs}: loss {row['loss']:.4f} lr {row['lr']:.2e}"
    if row.get("val_add_s_auc") is not None:
        msg += (f", val ADD-S AUC {row['val_adds_auc']:.1f} ADD(-S) AUC "
                f"{row['val_add_s_auc']:.1f} (floor {row['val_floor_add_s_auc']:.1f}) ADD-S<2cm "
                f"{row['val_adds_below_2cm']:.1f}, rotation median "
                f"{row['val_rot_median_deg']:.1f} deg, keypoint error "
                f"{row['val_kp_err_mm']:.1f} mm, spread "
                f"{row['val_kp_spread_ratio']:.2f}")
    return msg + (f", {row['skipped']} non-finite steps skipped" if row["skipped"] else "")


def _train(cfg: TrainConfig, data_root, split: str, out_dir: Path, progress: bool,
           resume: bool, on_epoch_end, dist) -> dict:
    progress = progress and dist.is_main
    run = _open_run(cfg, data_root, split, out_dir, progress, resume, dist)
    try:
        for epoch in range(run.start_epoch, run.cfg.epochs):
            t0 = time.perf_counter()
            row = _run_epoch(run, epoch, progress)
            _end_epoch(run, epoch, row, t0)
            if progress:
                logger.info(_epoch_summary(row, epoch, run.cfg.epochs))
            if on_epoch_end is not None:
                on_epoch_end(epoch, row)
    finally:
        if run.log is not None:
            run.log.close()
    return {"history": run.history, "last": run.last_path,
            "best": run.best_path if run.best_path.is_file() else None,
            "best_metric": run.best_metric, "step": run.step,
            "epochs_run": run.cfg.epochs - run.start_epoch, "rank": dist.rank}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", dest="data_root", type=Path, required=True, action="append",
                   help="BOP data set folder (with models/ and the split); again for more "
                        "data sets trained on together, DIR or DIR:SPLIT (e.g. a BlenderProc "
                        "train_pbr beside ours); the first one's models serve all")
    p.add_argument("--split", default="train", help="training split (default: train)")
    p.add_argument("--out", type=Path, required=True, help="run folder (checkpoints, log)")
    p.add_argument("--config", type=Path, help="YAML file: TrainConfig keys, with nested "
                                               "sections loss/network/data")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/last.pt (with its stored configuration)")
    p.add_argument("--preset", choices=("light", "resnet18"), help="network.preset")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    add_config_arguments(p, TrainOptions)


def config_from_args(args) -> TrainConfig:
    """Defaults < stored config (``--resume`` without ``--config``) < YAML < command line."""
    from rede.checkpoint import load_checkpoint

    last = Path(args.out) / "last.pt"
    if args.resume and args.config is None and last.is_file():
        base = from_dict(TrainConfig, load_checkpoint(last)["config"], str(last))
        cfg = override_config(base, args, TrainOptions, str(last))
    else:
        cfg = build_config(TrainConfig, args, args.config)
    if args.preset is not None:
        cfg = dataclasses.replace(cfg, network=dataclasses.replace(cfg.network,
                                                                   preset=args.preset))
    return cfg


def run(args) -> int:
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = config_from_args(args)
    result = train(cfg, args.data_root, args.split, args.out, progress=not args.quiet,
                   resume=args.resume)
    if result["rank"] != 0:
        return 0
    print(f"wrote {result['last']}" + (f" and {result['best']} (val ADD(-S) AUC "
                                       f"{result['best_metric']:.2f})" if result["best"] else ""))
    return 0
