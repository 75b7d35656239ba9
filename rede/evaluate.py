"""``rede eval``: evaluate a REDE checkpoint on a BOP split (per-object tables and plots).

Every annotated instance of the split (with ``visib_fract`` and valid-depth pixels above the
checkpoint's data thresholds, as in training) is one sample, preprocessed without
augmentation (``--mask gt`` the ground-truth visible mask, ``--mask noisy`` a degraded copy,
deterministic for ``--seed``).  Poses come from :meth:`rede.api.PoseEstimator.estimate_batch`
(the inference code of the API, batched).  A sample whose crop is unusable (too few masked
pixels with valid depth) is not replaced: it counts as a failure (distance infinite, ``null``
in the JSON report).

Per sample: ADD, ADD-S, ADD(-S) (ADD-S for the objects the checkpoint's object table marks
symmetric), rotation error (degrees) and translation error (metres), score, and
``visib_fract`` from ``scene_gt_info.json``.  Per object and averaged over objects: ADD-S AUC,
ADD(-S) AUC (0-10 cm), ADD-S < 2 cm, ADD(-S) < 0.1 diameter, count (:mod:`rede.metrics`).

    rede eval --data DIR --split test --ckpt RUN/best.pt --json report.json --plots plots/

Ablations: ``--estimator doe|svd|ransac`` (the pose solver), ``--no-doe-keypoints`` (plain
mean of the keypoint votes instead of the confidence-weighted one), ``--temperature``.
"""
from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

from sim.errors import UserError

#: Per-sample arrays of a run, in this order in the JSON report.
SAMPLE_KEYS = ("index", "scene_id", "im_id", "gt_id", "obj_id", "valid", "add", "adds",
               "add_or_adds", "rot_err_deg", "trans_err_m", "score", "diameter", "symmetric")


# --------------------------------------------------------------------------- samples
class EvalItems:
    """The samples of a :class:`rede.data.PoseDataset` for evaluation: one per index, never
    replaced by another one; ``item`` is None when the crop is unusable.

    Item ``i`` is drawn with ``SeedSequence([dataset.seed, dataset.epoch, i, 0, 0])`` (the
    data set's first draw for that index), so it is deterministic and the same in every
    worker process.  ``indices``: the data set's indices to visit (default: all).
    """

    def __init__(self, dataset, indices=None):
        self.dataset = dataset
        self.indices = np.arange(len(dataset)) if indices is None else np.asarray(indices, int)

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, j: int) -> dict:
        ds, i = self.dataset, int(self.indices[j])
        frame = ds.source.load(i)
        rng = np.random.default_rng(np.random.SeedSequence([ds.seed, ds.epoch, i, 0, 0]))
        return {"index": i, "obj_id": int(frame.obj_id), "frame": tuple(frame.frame),
                "item": ds.make_item(frame, rng)}


def collate_eval(samples: list[dict]) -> dict:
    """DataLoader ``collate_fn`` for :class:`EvalItems`: {"index", "obj_id", "frame" lists,
    "ok" (B,) bool list, "batch": the default-collated usable items or None}."""
    from torch.utils.data import default_collate

    items = [s["item"] for s in samples if s["item"] is not None]
    return {"index": [s["index"] for s in samples], "obj_id": [s["obj_id"] for s in samples],
            "frame": [s["frame"] for s in samples],
            "ok": [s["item"] is not None for s in samples],
            "batch": default_collate(items) if items else None}


def sample_errors(estimator, batch: dict, est) -> dict[str, np.ndarray]:
    """Per-sample errors of a batch: {"add", "adds", "add_or_adds" metres, "rot_err_deg",
    "trans_err_m", "score"} (B,) float64 arrays; symmetry from the estimator's table."""
    import torch

    from rede import metrics

    R, t = est.R.double(), est.t.double()
    dev = R.device
    R_gt, t_gt = batch["R"].to(dev).double(), batch["t"].to(dev).double()
    pts = estimator.model_points(batch["obj_id"]).double()
    sym = torch.tensor([estimator.objects[int(i)].symmetric for i in batch["obj_id"]],
                       device=dev)
    with torch.no_grad():
        a = metrics.add(R, t, R_gt, t_gt, pts)
        s = metrics.adds(R, t, R_gt, t_gt, pts)
        out = {"add": a, "adds": s, "add_or_adds": torch.where(sym, s, a),
               "rot_err_deg": metrics.rotation_error_deg(R, R_gt),
               "trans_err_m": metrics.translation_error(t, t_gt),
               "score": estimator.score(batch, est)}
    return {k: v.detach().cpu().double().numpy() for k, v in out.items()}


def run_estimator(estimator, dataset, indices=None, batch_size: int = 16, num_workers: int = 0,
                  progress: bool = False, desc: str = "eval") -> dict[str, np.ndarray]:
    """Estimate every sample of ``dataset`` (a :class:`rede.data.PoseDataset`, or the given
    ``indices`` of it) -> per-sample arrays (:data:`SAMPLE_KEYS`, data set order).

    Failed samples have ``valid`` False and NaN errors.  Batched DataLoader, no augmentation
    (the data set's own ``train`` flag and mask source apply).
    """
    import torch
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from rede.data import worker_init_fn

    items = EvalItems(dataset, indices)
    loader = DataLoader(items, batch_size=batch_size, shuffle=False, num_workers=num_workers,
                        collate_fn=collate_eval, worker_init_fn=worker_init_fn)
    n = len(items)
    out = {k: np.full(n, np.nan) for k in ("add", "adds", "add_or_adds", "rot_err_deg",
                                           "trans_err_m", "score")}
    meta = {k: np.zeros(n, np.int64) for k in ("index", "scene_id", "im_id", "gt_id", "obj_id")}
    valid = np.zeros(n, bool)
    pos = 0
    generator = torch.Generator(estimator.device).manual_seed(estimator.settings.seed)
    with tqdm(total=n, desc=desc, disable=not progress, leave=False) as bar:
        for chunk in loader:
            B = len(chunk["index"])
            sl = slice(pos, pos + B)
            meta["index"][sl] = chunk["index"]
            meta["obj_id"][sl] = chunk["obj_id"]
            frames = np.asarray(chunk["frame"], np.int64).reshape(B, 3)
            meta["scene_id"][sl], meta["im_id"][sl], meta["gt_id"][sl] = frames.T
            ok = np.asarray(chunk["ok"], bool)
            valid[sl] = ok
            if chunk["batch"] is not None:
                est = estimator.estimate_batch(chunk["batch"], generator)
                errs = sample_errors(estimator, chunk["batch"], est)
                rows = np.flatnonzero(ok) + pos
                for k, v in errs.items():
                    out[k][rows] = v
            pos += B
            bar.update(B)
    valid &= np.isfinite(out["add"]) & np.isfinite(out["adds"])
    for k in out:
        out[k][~valid] = np.nan
    objs = estimator.objects
    return {**meta, "valid": valid, **out,
            "diameter": np.array([objs[int(i)].diameter for i in meta["obj_id"]], np.float64),
            "symmetric": np.array([objs[int(i)].symmetric for i in meta["obj_id"]], bool)}


def summarize(samples: dict[str, np.ndarray]) -> dict:
    """Per-object table of per-sample arrays -> {"objects": [row], "mean": row, "all": row};
    a row is {obj_id, count, adds_auc, add_s_auc, adds_below_2cm, add_s_below_01d} (percent)."""
    from dataclasses import asdict

    from rede.metrics import per_object_table

    records = [{"obj_id": int(o), "adds": s, "add": a, "add_or_adds": x, "diameter": d,
                "symmetric": bool(sym)}
               for o, s, a, x, d, sym in zip(samples["obj_id"], samples["adds"], samples["add"],
                                             samples["add_or_adds"], samples["diameter"],
                                             samples["symmetric"])]
    table = per_object_table(records)
    return {"objects": [asdict(r) for r in table.rows], "mean": asdict(table.mean),
            "all": asdict(table.pooled), "table": table}


def evenly_spaced(n: int, k: int | None) -> np.ndarray:
    """Up to ``k`` indices in ``[0, n)``, evenly spread (all when k is None or >= n)."""
    if k is None or k >= n:
        return np.arange(n)
    if k < 1:
        raise UserError(f"--max-samples must be >= 1, got {k}")
    return np.unique(np.round(np.linspace(0, n - 1, k)).astype(int))


def visib_fractions(root: Path, split: str, scene_id, im_id, gt_id) -> np.ndarray:
    """``visib_fract`` of each (scene_id, im_id, gt_id) from scene_gt_info.json -> (S,) float64
    (NaN where the scene has no scene_gt_info.json)."""
    from datagen import bop

    out = np.full(len(scene_id), np.nan)
    cache: dict[int, dict] = {}
    for j, (s, i, g) in enumerate(zip(scene_id, im_id, gt_id)):
        s = int(s)
        if s not in cache:
            info = bop.scene_dir(root, split, s) / "scene_gt_info.json"
            cache[s] = bop.load_scene(root, split, s)["gt"] if info.is_file() else {}
        anns = cache[s].get(int(i))
        if anns is not None and int(g) < len(anns):
            out[j] = anns[int(g)].visib_fract
    return out


# --------------------------------------------------------------------------- evaluation
def evaluate(ckpt: str | Path, data_root: str | Path, split: str, estimator: str = "doe",
             mask: str = "gt", *, doe_keypoints: bool = True, temperature: float | None = None,
             max_samples: int | None = None, batch_size: int = 16, num_workers: int = 0,
             device: str = "cpu", seed: int = 0, json_path: str | Path | None = None,
             plots_dir: str | Path | None = None, progress: bool = False) -> dict:
    """Evaluate checkpoint ``ckpt`` on ``split`` of the BOP data set ``data_root``.

    Returns the report: {"settings", "objects" [row], "mean" row, "all" row, "failed",
    "occlusion" {criterion: curve}, "samples" {key: list}, "table" (text)}; writes it as JSON
    to ``json_path`` (atomically; NaN as null) and the plots into ``plots_dir`` when given.
    """
    import dataclasses

    from rede.api import PoseEstimator
    from rede.data import BOPFrameSource, DataError, PoseDataset
    from rede.metrics import format_table
    from rede import plots
    from datagen import bop

    data_root = Path(data_root)
    settings = {"doe_keypoints": bool(doe_keypoints), "seed": int(seed)}
    if temperature is not None:
        settings["temperature"] = float(temperature)
    pe = PoseEstimator.from_checkpoint(ckpt, device=device, method=estimator, **settings)
    known = set(bop.load_models_info(data_root))
    obj_ids = tuple(i for i in pe.obj_ids if i in known)
    if not obj_ids:
        raise DataError(f"none of the checkpoint's objects {pe.obj_ids} is in "
                        f"{data_root / 'models' / 'models_info.json'}")
    cfg = dataclasses.replace(pe.data_cfg, mask_source=mask, augment=False, obj_ids=obj_ids)
    source = BOPFrameSource(data_root, split, cfg.min_visib_fract, cfg.min_valid_points, obj_ids)
    dataset = PoseDataset(source, pe.objects, cfg, train=False, seed=seed,
                          name=str(data_root / split))
    indices = evenly_spaced(len(dataset), max_samples)
    samples = run_estimator(pe, dataset, indices, batch_size, num_workers, progress,
                            desc=f"eval {split}")
    samples["visib_fract"] = visib_fractions(data_root, split, samples["scene_id"],
                                             samples["im_id"], samples["gt_id"])
    summary = summarize(samples)
    table = summary.pop("table")
    occlusion = 1.0 - np.nan_to_num(samples["visib_fract"], nan=1.0)
    correct = {
        "ADD(-S) < 0.1 d": np.nan_to_num(samples["add_or_adds"], nan=np.inf)
        < 0.1 * samples["diameter"],
        "ADD-S < 2 cm": np.nan_to_num(samples["adds"], nan=np.inf) < 0.02,
    }
    occ_curves = {k: plots.occlusion_accuracy(occlusion, v) for k, v in correct.items()}
    report = {
        "settings": {"checkpoint": str(ckpt), "data": str(data_root), "split": split,
                     "estimator": estimator, "mask": mask,
                     **dataclasses.asdict(pe.settings),
                     "max_samples": max_samples, "n_samples": int(len(indices)),
                     "n_instances": int(len(dataset)),
                     "min_visib_fract": cfg.min_visib_fract,
                     "min_valid_points": cfg.min_valid_points,
                     "num_points": cfg.num_points, "crop_size": cfg.crop_size},
        **summary,
        "failed": int((~samples["valid"]).sum()),
        "occlusion": occ_curves,
        "samples": {k: samples[k].tolist() for k in (*SAMPLE_KEYS, "visib_fract")},
        "table": format_table(table),
    }
    if json_path is not None:
        write_json(json_path, report)
    if plots_dir is not None:
        report["plots"] = [str(p) for p in write_plots(samples, occ_curves, plots_dir)]
    return report


def write_plots(samples: dict, occ_curves: dict, out_dir: str | Path) -> list[Path]:
    """accuracy_threshold.png (ADD-S and ADD(-S), per object and all) and occlusion.png."""
    from rede import plots

    out_dir = Path(out_dir)
    obj = samples["obj_id"]
    curves = {}
    for metric, key in (("ADD-S", "adds"), ("ADD(-S)", "add_or_adds")):
        per = {f"obj {int(o)}": samples[key][obj == o] for o in np.unique(obj)}
        per["all"] = samples[key]
        curves[metric] = per
    return [plots.plot_accuracy_curves(curves, out_dir / "accuracy_threshold.png"),
            plots.plot_occlusion(occ_curves, out_dir / "occlusion.png")]


def write_json(path: str | Path, report: dict) -> Path:
    """Strict JSON (NaN / inf as null), written atomically."""
    from datagen.bop import atomic_write_bytes

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(path, (json.dumps(_json_safe(report), indent=1) + "\n").encode())
    return path


def _json_safe(obj):
    if isinstance(obj, dict):
        return {str(k): _json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_json_safe(v) for v in obj]
    if isinstance(obj, (np.generic,)):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, Path):
        return str(obj)
    return obj


# --------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", dest="data_root", type=Path, required=True,
                   help="BOP data set folder (with models/ and the split)")
    p.add_argument("--split", default="test", help="split to evaluate (default: test)")
    p.add_argument("--ckpt", type=Path, required=True, help="checkpoint (RUN/best.pt)")
    p.add_argument("--json", dest="json_path", type=Path, help="write the report here")
    p.add_argument("--estimator", choices=("doe", "svd", "ransac"), default="doe",
                   help="pose solver (ablation; default: doe)")
    p.add_argument("--doe-keypoints", action=argparse.BooleanOptionalAction, default=True,
                   help="confidence-weighted keypoints (--no-doe-keypoints: plain mean)")
    p.add_argument("--temperature", type=float, help="DOE softmax temperature, metres")
    p.add_argument("--mask", choices=("gt", "noisy"), default="gt",
                   help="object masks: ground truth or degraded (default: gt)")
    p.add_argument("--plots", dest="plots_dir", type=Path, help="write PNG plots here")
    p.add_argument("--max-samples", type=int, help="evaluate at most N evenly spread samples")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--workers", type=int, default=2, help="data-loader worker processes")
    p.add_argument("--device", default="auto", help="cpu, cuda or auto (default)")
    p.add_argument("--seed", type=int, default=0, help="seed of point sampling / mask noise")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    report = evaluate(args.ckpt, args.data_root, args.split, args.estimator, args.mask,
                      doe_keypoints=args.doe_keypoints, temperature=args.temperature,
                      max_samples=args.max_samples, batch_size=args.batch_size,
                      num_workers=args.workers, device=device, seed=args.seed,
                      json_path=args.json_path, plots_dir=args.plots_dir,
                      progress=not args.quiet)
    s = report["settings"]
    print(f"{s['estimator']} estimator, {s['mask']} masks, {s['n_samples']} samples "
          f"({report['failed']} failed) of {s['data']}/{s['split']}")
    print(report["table"])
    for p in [args.json_path, *report.get("plots", [])]:
        if p is not None:
            print(f"wrote {p}")
    return 0
