"""``rede train-refiner``: train the iterative pose refiner on a trained, frozen estimator.

DenseFusion's second stage (Wang et al., CVPR 2019, section 3.4; :mod:`rede.refiner`): the
estimator of ``--ckpt`` (``RUN/best.pt``, loaded in eval mode, no gradients) estimates each
training sample through the inference path of the API (:meth:`rede.api.PoseEstimator.infer`,
network + DOE, refiner and ICP off); its pose and the network's colour embedding (detached)
are the refiner's input, and :func:`rede.refiner.train_refiner_step` scores every refinement
iteration with ADD (ADD-S for symmetric objects) against the ground truth.  A fraction
``perturb_fraction`` of each batch starts instead from the ground truth perturbed by up to
``perturb_rot_deg`` / ``perturb_trans_m`` (:func:`rede.refiner.perturb_poses`), so the refiner
also learns to leave good poses alone and sees errors of all sizes (samples whose DOE pose is
not finite always do).  Training samples come from the split's crop cache
(:func:`rede.train.attach_crop_cache`, ``crop_cache``: the one the estimator's run built, so
each frame is decoded once, not once per object and epoch).

DenseFusion starts the refiner once the estimator's validation ADD(-S) falls below
``refiner.refine_margin`` (0.013 m on YCB-Video).  Here the refiner is trained when asked
for, whatever the estimator's accuracy: the estimator's mean validation ADD(-S) and whether
it met the margin are printed and logged (the ``kind=estimator`` row of ``log.csv``, epoch -1).

Validation (each epoch, at most ``val_max_samples`` samples, no augmentation): the same
scenes as the estimator's run held out by default (its ``val_split`` / ``val_fraction`` and
seed), or ``--val-split`` / ``--val-fraction``.  Metrics (:mod:`rede.metrics`, mean over
objects) before refinement (the DOE pose; the estimator is frozen, so computed once) and
after it: ADD-S AUC, ADD(-S) AUC, ADD-S < 2 cm and the mean ADD(-S) in metres.

Run folder ``RUN2``: ``config.yaml``, ``log.csv`` (:class:`rede.train.RunLog`: ``step`` rows
every ``log_every`` steps, an ``epoch`` row per epoch), ``curves.png`` (loss and validation
ADD(-S) AUC before and after refinement per epoch), ``last.pt`` after every epoch (the
estimator, the refiner and its optimiser, for ``--resume``) and ``refined.pt``: ONE
inference checkpoint holding estimator and refiner (state dicts, both configurations, the
object table; :mod:`rede.checkpoint`, written atomically, readable with
``torch.load(weights_only=True)``) at the best refined validation ADD(-S) AUC (every epoch
without validation).  :meth:`rede.api.PoseEstimator.from_checkpoint` refines with it by
default, and ``rede eval --ckpt RUN2/refined.pt`` evaluates it.

Determinism and resuming as in :mod:`rede.train`: every random choice follows from
``(seed, epoch)``; ``--resume`` continues from ``RUN2/last.pt`` with its stored
configuration (only ``epochs``, ``num_workers``, ``device``, ``log_every``, ``tensorboard``
may change) and the same estimator (``--ckpt`` must hold the same weights).

    rede train-refiner --data DATA --split train --ckpt runs/ycb_sim/best.pt --out runs/ycb_ref

This module imports torch lazily: ``add_arguments`` (the ``rede`` CLI) stays cheap.
"""
from __future__ import annotations

import argparse
import dataclasses
import logging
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
from rede.train import (
    LR_SCHEDULES,
    RunLog,
    _factory,
    _section,
    check_resume_config,
    check_training_options,
    epoch_seed,
    learning_rate,
    resolve_device,
    write_curves,
)

logger = logging.getLogger(__name__)

#: Fields that may differ between a run and its ``--resume``.
RESUMABLE_CHANGES = ("epochs", "num_workers", "device", "log_every", "tensorboard", "crop_cache",
                     "crop_cache_dir")
#: ``log.csv`` columns drawn into ``RUN2/curves.png`` after each epoch (:func:`rede.train.write_curves`).
CURVE_COLUMNS = ("loss", "val_doe_add_s_auc", "val_ref_add_s_auc")

LOG_FIELDS = ("epoch", "step", "kind", "lr", "loss", "loss_first", "loss_last", "init_add_s",
              "from_gt", "val_doe_adds_auc", "val_ref_adds_auc", "val_doe_add_s_auc",
              "val_ref_add_s_auc", "val_doe_adds_below_2cm", "val_ref_adds_below_2cm",
              "val_doe_add_s_mean", "val_ref_add_s_mean", "val_count", "refine_margin",
              "margin_met", "seconds")
VAL_KEYS = ("adds_auc", "add_s_auc", "adds_below_2cm", "add_s_mean")
STEP_KEYS = ("loss", "loss_first", "loss_last", "init_add_s", "from_gt")
REFINED_NAME, LAST_NAME = "refined.pt", "last.pt"


@dataclass
class RefinerTrainOptions:
    """The scalar options of the refiner stage (the ``rede train-refiner`` flags)."""
    epochs: int = field(default=10, metadata={"help": "training epochs"})
    batch_size: int = field(default=16, metadata={"help": "samples per step"})
    lr: float = field(default=1e-3, metadata={"help": "Adam learning rate"})
    weight_decay: float = field(default=0.0, metadata={"help": "Adam weight decay"})
    lr_schedule: str = field(default="cosine", metadata={
        "help": "learning-rate schedule over epochs", "choices": LR_SCHEDULES})
    lr_min: float = field(default=1e-5, metadata={"help": "final learning rate (cosine)"})
    lr_step_epochs: int = field(default=10, metadata={"help": "epochs per step (step)"})
    lr_gamma: float = field(default=0.3, metadata={"help": "factor per step (step)"})
    num_workers: int = field(default=2, metadata={"help": "data-loader worker processes"})
    seed: int = field(default=0, metadata={"help": "seed of everything random"})
    val_split: Optional[str] = field(default=None, metadata={
        "help": "validation split of the same data set (default: the estimator run's)"})
    val_fraction: Optional[float] = field(default=None, metadata={
        "help": "fraction of the training split's scenes held out for validation when no "
                "--val-split is given (default: the estimator run's, with its seed, so that "
                "the same scenes are held out; 0: no validation)"})
    val_max_samples: int = field(default=200, metadata={
        "help": "validate on at most this many (evenly spread) samples"})
    perturb_fraction: float = field(default=0.5, metadata={
        "help": "fraction of each batch starting from perturbed ground truth instead of "
                "the estimator's pose"})
    perturb_rot_deg: float = field(default=10.0, metadata={
        "help": "perturbed ground truth: rotation error uniform in [0, this] degrees"})
    perturb_trans_m: float = field(default=0.02, metadata={
        "help": "perturbed ground truth: translation error uniform in [0, this] metres"})
    max_init_error: Optional[float] = field(default=None, metadata={
        "help": "estimator poses farther than this from the truth (ADD(-S), metres) start "
                "from perturbed ground truth instead: a local refiner cannot undo a flipped "
                "rotation, and those samples' large errors would swamp the loss (DenseFusion "
                "trains its refiner only once the estimator is within refine_margin); None: "
                "keep every estimator pose"})
    device: str = field(default="auto", metadata={"help": "cpu, cuda or auto"})
    max_steps_per_epoch: Optional[int] = field(default=None, metadata={
        "help": "stop each epoch after this many steps (None: whole split)"})
    crop_cache: bool = field(default=True, metadata={
        "help": "draw the training samples from the split's crop cache (rede.crop_cache, the "
                "one rede train builds; ground-truth masks only) instead of decoding frames"})
    crop_cache_dir: Optional[str] = field(default=None, metadata={
        "help": "where the crop cache lives (default: $REDE_CACHE_DIR/crops)"})
    log_every: int = field(default=10, metadata={"help": "log.csv row every N steps"})
    tensorboard: bool = field(default=False, metadata={
        "help": "also write TensorBoard events (when tensorboard is installed)"})

    def __post_init__(self):
        check_training_options(self)
        if not 0.0 <= self.perturb_fraction <= 1.0:
            raise ConfigError(f"perturb_fraction must be in [0, 1], got {self.perturb_fraction}")
        if self.perturb_rot_deg < 0 or self.perturb_trans_m < 0:
            raise ConfigError("perturb_rot_deg and perturb_trans_m must be >= 0")
        if self.max_init_error is not None and not self.max_init_error > 0:
            raise ConfigError(f"max_init_error must be > 0 (metres) or None, got "
                              f"{self.max_init_error}")


@dataclass
class RefinerTrainConfig(RefinerTrainOptions):
    """The refiner stage: :class:`RefinerTrainOptions` plus the ``refiner:`` section
    (:class:`rede.refiner.RefinerConfig`; ``n_objects`` and ``emb_dim`` are set from the
    estimator's network)."""
    refiner: _section("rede.refiner", "RefinerConfig") = field(  # noqa: F821 - lazy
        default_factory=_factory("rede.refiner", "RefinerConfig"))


# --------------------------------------------------------------------------- validation
def validation_metrics(estimator, val_ds, max_samples: int, batch_size: int,
                       num_workers: int) -> dict:
    """Mean-over-objects {adds_auc, add_s_auc, adds_below_2cm} (percent), ``add_s_mean``
    (metres, mean ADD(-S) of the estimated samples: DenseFusion's refine-margin test) and
    ``count``, ``failed`` of ``estimator`` on at most ``max_samples`` samples of ``val_ds``."""

    from rede.evaluate import evenly_spaced, run_estimator, summarize

    samples = run_estimator(estimator, val_ds, evenly_spaced(len(val_ds), max_samples),
                            batch_size, num_workers, desc="validate")
    mean = summarize(samples)["mean"]
    d = samples["add_or_adds"][samples["valid"]]
    return {**{k: float(mean[k]) for k in VAL_KEYS[:3]},
            "add_s_mean": float(d.mean()) if d.size else float("nan"),
            "count": int(mean["count"]), "failed": int((~samples["valid"]).sum())}


def _val_row(doe: dict | None, ref: dict | None) -> dict:
    row = {}
    for prefix, val in (("val_doe_", doe), ("val_ref_", ref)):
        if val is not None:
            row.update({prefix + k: val[k] for k in VAL_KEYS})
    if doe is not None:
        row["val_count"] = doe["count"]
    return row


# --------------------------------------------------------------------------- training
def train_refiner(cfg: RefinerTrainConfig, ckpt: str | Path, data_root: str | Path, split: str,
                  out_dir: str | Path, progress: bool = True, resume: bool = False,
                  on_epoch_end: Callable[[int, dict], None] | None = None) -> dict:
    """Train a :class:`rede.refiner.PoseRefiner` on the frozen estimator of ``ckpt`` with
    ``split`` of the BOP data set ``data_root``, into run folder ``out_dir`` (see the module
    docstring).

    ``resume``: continue from ``out_dir/last.pt`` (from scratch when there is none); without
    it an existing ``last.pt`` is an error.  ``on_epoch_end(epoch, row)`` is called after each
    epoch's checkpoints are written.  Returns {"history": [per-epoch rows], "refined": Path,
    "last": Path, "best_metric": refined validation ADD(-S) AUC or None, "estimator": the
    estimator's validation metrics or None, "margin_met": bool or None (no validation),
    "step": int, "epochs_run": int}.
    """
    import torch
    import yaml
    from torch.utils.data import DataLoader

    from rede.api import EstimatorSettings, PoseEstimator
    from rede.checkpoint import load_checkpoint, save_checkpoint
    from rede.core.bop import atomic_write_bytes
    from rede.core.logs import progress_bar
    from rede.data import worker_init_fn
    from rede.distributed import Dist
    from rede.refiner import (
        PoseRefiner,
        perturb_poses,
        refiner_distances,
        train_refiner_step,
    )
    from rede.train import TrainConfig, attach_crop_cache, build_datasets, make_adam

    ckpt, data_root, out_dir = Path(ckpt), Path(data_root), Path(out_dir)
    last_path, refined_path = out_dir / LAST_NAME, out_dir / REFINED_NAME
    state = None
    if resume and last_path.is_file():
        state = load_checkpoint(last_path)
    elif last_path.exists() and not resume:
        raise UserError(f"{last_path} exists: pass --resume to continue that run, or choose "
                        f"another --out")
    device = resolve_device(cfg.device)

    # the frozen estimator, as inference loads it
    est_state = load_checkpoint(ckpt)
    base = PoseEstimator.from_checkpoint(ckpt, device=device, refine=False)
    model, objects, data_cfg = base.model.eval(), base.objects, base.data_cfg
    model.requires_grad_(False)
    if state is not None:
        stored = state["model"]
        same = set(stored) == set(model.state_dict()) and all(
            torch.equal(stored[k].cpu(), v.cpu()) for k, v in model.state_dict().items())
        if not same:
            raise UserError(f"--resume: {ckpt} is not the estimator that {last_path} was "
                            f"trained on ({state['extra'].get('estimator_checkpoint')})")
    cfg = dataclasses.replace(cfg, refiner=dataclasses.replace(
        cfg.refiner, n_objects=len(objects), emb_dim=model.cfg.emb_dim))
    if state is not None:
        check_resume_config(cfg, (state.get("extra") or {}).get("refiner_train") or {},
                            last_path, RefinerTrainOptions, RESUMABLE_CHANGES)

    # data: the estimator's preprocessing; by default its run's validation scenes
    est_cfg = est_state.get("config") or {}
    split_cfg = TrainConfig(
        seed=int(est_cfg.get("seed", cfg.seed)) if cfg.val_split is None else cfg.seed,
        val_split=cfg.val_split if cfg.val_split is not None else est_cfg.get("val_split"),
        val_fraction=cfg.val_fraction if cfg.val_fraction is not None
        else float(est_cfg.get("val_fraction", 0.1)),
        data=data_cfg, num_workers=cfg.num_workers, crop_cache=cfg.crop_cache,
        crop_cache_dir=cfg.crop_cache_dir)
    data_objects, train_ds, val_ds, val_desc = build_datasets(split_cfg, data_root, split)
    if data_objects.obj_ids != objects.obj_ids:
        raise UserError(f"the objects of {data_root} {data_objects.obj_ids} are not those of "
                        f"the estimator {ckpt} {objects.obj_ids}")
    attach_crop_cache(split_cfg, data_root, split, train_ds, Dist(), progress)  # the estimator run's

    torch.manual_seed(cfg.seed)
    refiner = PoseRefiner(cfg.refiner).to(device)
    optimizer = make_adam(refiner.parameters(), cfg.lr, cfg.weight_decay)
    start_epoch, step, history = 0, 0, []
    if state is not None:
        refiner.load_state_dict(state["refiner"]["model"])
        optimizer.load_state_dict(state["optimizer"])
        start_epoch, step, history = int(state["epoch"]), int(state["step"]), state["history"]
    val_hist = [h["val_ref_add_s_auc"] for h in history
                if h.get("val_ref_add_s_auc") is not None]
    best_metric = max(val_hist) if val_hist else None

    settings = EstimatorSettings(seed=cfg.seed, refine=False)
    est_doe = PoseEstimator(model, objects, data_cfg, settings, device, refiner=refiner)
    est_ref = PoseEstimator(model, objects, data_cfg, dataclasses.replace(settings, refine=True),
                            device, refiner=refiner)
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out_dir / "config.yaml",
                       yaml.safe_dump(to_dict(cfg), sort_keys=False).encode())
    log = RunLog(out_dir / "log.csv", start_epoch if state is not None else None,
                 cfg.tensorboard, LOG_FIELDS)
    margin = cfg.refiner.refine_margin
    doe_val, margin_met = None, None
    try:
        if progress:
            logger.info(f"training the refiner ({cfg.refiner.preset}, {cfg.refiner.iterations} "
                  f"iterations) of {ckpt} on {len(train_ds)} samples of {data_root / split}, "
                  f"{val_desc} ({0 if val_ds is None else len(val_ds)} samples), "
                  f"{len(objects)} objects, device {device}, epochs "
                  f"{start_epoch + 1}..{cfg.epochs}")
        if val_ds is not None:          # the frozen estimator's accuracy: computed once
            doe_val = validation_metrics(est_doe, val_ds, cfg.val_max_samples, cfg.batch_size,
                                         cfg.num_workers)
            margin_met = bool(doe_val["add_s_mean"] < margin)
            if state is None:
                log.write({"epoch": -1, "step": 0, "kind": "estimator",
                           "refine_margin": margin, "margin_met": int(margin_met),
                           **_val_row(doe_val, None)})
        if progress:
            if doe_val is None:
                logger.info(f"no validation set: cannot tell whether the estimator meets "
                      f"refine_margin {margin} m; training the refiner as asked")
            else:
                verdict = ("meets" if margin_met else "does not meet") + \
                    f" DenseFusion's refine_margin ({margin} m)"
                logger.info(f"estimator validation: mean ADD(-S) {doe_val['add_s_mean']:.4f} m "
                      f"{verdict}; " + ("" if margin_met else "training the refiner anyway "
                                        "(run explicitly); ") +
                      f"ADD(-S) AUC {doe_val['add_s_auc']:.1f}, ADD-S<2cm "
                      f"{doe_val['adds_below_2cm']:.1f}")
        extra = {"refiner_train": to_dict(cfg), "estimator_checkpoint": str(ckpt),
                 "estimator_epoch": int(est_state["epoch"]),
                 "estimator_validation": doe_val, "refine_margin_met": margin_met}
        for epoch in range(start_epoch, cfg.epochs):
            t0 = time.perf_counter()
            torch.manual_seed(epoch_seed(cfg.seed, epoch, 2))
            train_ds.set_epoch(epoch)
            lr = learning_rate(cfg, epoch)
            for group in optimizer.param_groups:
                group["lr"] = lr
            loader = DataLoader(
                train_ds, batch_size=cfg.batch_size, shuffle=True,
                generator=torch.Generator().manual_seed(epoch_seed(cfg.seed, epoch, 0)),
                num_workers=cfg.num_workers, worker_init_fn=worker_init_fn,
                drop_last=len(train_ds) > cfg.batch_size, persistent_workers=False)
            doe_gen = torch.Generator(device).manual_seed(epoch_seed(cfg.seed, epoch, 1))
            pert_gen = torch.Generator().manual_seed(epoch_seed(cfg.seed, epoch, 3))
            n_steps = len(loader) if cfg.max_steps_per_epoch is None else \
                min(len(loader), cfg.max_steps_per_epoch)
            sums = {k: 0.0 for k in STEP_KEYS}
            window = dict(sums)
            done = in_window = 0
            bar = progress_bar(total=n_steps, desc=f"refiner epoch {epoch + 1}/{cfg.epochs}",
                               enabled=progress, leave=False)
            for i, batch in enumerate(loader):
                if i >= n_steps:
                    break
                b = {k: v.to(device) for k, v in batch.items()}
                inf = est_doe.infer(b, doe_gen, refine=False, icp=False)
                R0, t0_ = inf.solver.R.float(), inf.solver.t.float()
                B = R0.shape[0]
                Rp, tp = perturb_poses(b["R"], b["t"], cfg.perturb_rot_deg, cfg.perturb_trans_m,
                                       pert_gen)
                use_gt = (torch.rand(B, generator=pert_gen) < cfg.perturb_fraction).to(device)
                use_gt |= ~(torch.isfinite(R0).flatten(1).all(1) & torch.isfinite(t0_).all(1))
                if cfg.max_init_error is not None:
                    with torch.no_grad():
                        far = refiner_distances(R0, t0_, b["R"], b["t"], b["model_points"],
                                                b["symmetric"])
                    use_gt |= ~(far <= cfg.max_init_error)      # NaN counts as far
                R0 = torch.where(use_gt.view(B, 1, 1), Rp, R0)
                t0_ = torch.where(use_gt.view(B, 1), tp, t0_)
                init = refiner_distances(R0, t0_, b["R"], b["t"], b["model_points"],
                                         b["symmetric"]).mean()
                out = train_refiner_step(refiner, optimizer, b, R0, t0_,
                                         inf.outputs["embedding"], cfg.refiner)
                step += 1
                done += 1
                in_window += 1
                vals = {"loss": out["loss"], "loss_first": out["losses"][0],
                        "loss_last": out["losses"][-1], "init_add_s": float(init),
                        "from_gt": float(use_gt.float().mean())}
                for k, v in vals.items():
                    sums[k] += v
                    window[k] += v
                bar.update(1)
                bar.set_postfix(add_s=f"{sums['init_add_s'] / done:.4f}->"
                                      f"{sums['loss_last'] / done:.4f}", refresh=False)
                if in_window == cfg.log_every:
                    log.write({"epoch": epoch, "step": step, "kind": "step", "lr": lr,
                               **{k: v / in_window for k, v in window.items()}})
                    window = {k: 0.0 for k in sums}
                    in_window = 0
            bar.close()
            row = {"epoch": epoch, "step": step, "kind": "epoch", "lr": lr,
                   **{k: (v / done if done else float("nan")) for k, v in sums.items()}}
            ref_val = None
            if val_ds is not None:
                ref_val = validation_metrics(est_ref, val_ds, cfg.val_max_samples,
                                             cfg.batch_size, cfg.num_workers)
                row.update(_val_row(doe_val, ref_val), refine_margin=margin,
                           margin_met=int(margin_met))
            row["seconds"] = time.perf_counter() - t0
            history.append(row)
            metric = row.get("val_ref_add_s_auc")
            improved = metric is None or best_metric is None or metric > best_metric
            if improved and metric is not None:
                best_metric = metric
            log.write(row)
            save_checkpoint(last_path, model, optimizer, epoch + 1, est_state["config"],
                            objects, extra, step=step, history=history, refiner=refiner)
            if improved:
                save_checkpoint(refined_path, model, None, epoch + 1, est_state["config"],
                                objects, {**extra, "best_metric": "val_ref_add_s_auc"},
                                step=step, history=history, refiner=refiner)
            write_curves(log.path, CURVE_COLUMNS)
            if progress:
                msg = (f"refiner epoch {epoch + 1}/{cfg.epochs}: train ADD(-S) "
                       f"{row['init_add_s']:.4f} -> {row['loss_last']:.4f} m, lr {lr:.2e}")
                if ref_val is not None:
                    msg += (f"; val ADD(-S) AUC {doe_val['add_s_auc']:.1f} -> "
                            f"{ref_val['add_s_auc']:.1f}, ADD-S<2cm "
                            f"{doe_val['adds_below_2cm']:.1f} -> "
                            f"{ref_val['adds_below_2cm']:.1f}, mean ADD(-S) "
                            f"{doe_val['add_s_mean']:.4f} -> {ref_val['add_s_mean']:.4f} m")
                logger.info(msg)
            if on_epoch_end is not None:
                on_epoch_end(epoch, row)
    finally:
        log.close()
    if doe_val is None and state is not None:
        doe_val = (state.get("extra") or {}).get("estimator_validation")
    return {"history": history, "refined": refined_path, "last": last_path,
            "best_metric": best_metric, "estimator": doe_val, "margin_met": margin_met,
            "step": step, "epochs_run": cfg.epochs - start_epoch}


# --------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", dest="data_root", type=Path, required=True,
                   help="BOP data set folder (with models/ and the split)")
    p.add_argument("--split", default="train", help="training split (default: train)")
    p.add_argument("--ckpt", type=Path, required=True,
                   help="the trained estimator (RUN/best.pt), kept frozen")
    p.add_argument("--out", type=Path, required=True,
                   help="run folder (refined.pt, last.pt, log.csv)")
    p.add_argument("--config", type=Path, help="YAML file: RefinerTrainConfig keys, with a "
                                               "nested 'refiner' section (RefinerConfig)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/last.pt (with its stored configuration)")
    p.add_argument("--preset", choices=("light", "densefusion"), help="refiner.preset")
    p.add_argument("--iterations", type=int, help="refiner.iterations (DenseFusion: 2)")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--quiet", action="store_true", help="no progress output")
    add_config_arguments(p, RefinerTrainOptions)


def config_from_args(args) -> RefinerTrainConfig:
    """Defaults < stored config (``--resume`` without ``--config``) < YAML < command line."""
    from rede.checkpoint import load_checkpoint

    last = Path(args.out) / LAST_NAME
    if args.resume and args.config is None and last.is_file():
        stored = (load_checkpoint(last).get("extra") or {}).get("refiner_train") or {}
        base = from_dict(RefinerTrainConfig, stored, f"{last}: extra.refiner_train")
        cfg = override_config(base, args, RefinerTrainOptions, str(last))
    else:
        cfg = build_config(RefinerTrainConfig, args, args.config)
    changes = {k: v for k, v in (("preset", args.preset), ("iterations", args.iterations))
               if v is not None}
    if changes:
        cfg = dataclasses.replace(cfg, refiner=dataclasses.replace(cfg.refiner, **changes))
    return cfg


def run(args) -> int:
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = config_from_args(args)
    result = train_refiner(cfg, args.ckpt, args.data_root, args.split, args.out,
                           progress=not args.quiet, resume=args.resume)
    best = result["best_metric"]
    print(f"wrote {result['refined']}" + (f" (val ADD(-S) AUC {best:.2f} refined)"
                                          if best is not None else "")
          + f" and {result['last']}")
    return 0
