"""``rede eval``: evaluate a REDE checkpoint on a BOP split or on YCB-Video frames
(per-object tables and plots).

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
Refinement: a checkpoint with a refiner (``rede train-refiner``'s ``refined.pt``) is refined
by default, ``--no-refine`` turns it off (``--refine-iterations N``); ``--icp`` finishes with
ICP on the object's depth points (``--icp-iterations N``).  ``--ablation`` prints the paper's
ablation table, every variant for ground-truth and noisy masks (:mod:`rede.ablation`):

    rede eval --ablation --data DIR --split test --ckpt RUN2/refined.pt --json ablation.json

Data (``--format``):

- ``bop`` (default): every annotated instance of ``--split``, or with ``--targets
  test_targets_bop19.json`` only the BOP targets (:mod:`rede.bop_targets`; ground-truth
  masks, where BOP's own protocol uses detections);
- ``ycbv``: YCB-Video's native layout (:mod:`rede.ycbv`), the frames of ``--frames`` (a list
  file, a name under ``image_sets/``, or a glob; default ``image_sets/keyframe.txt``), masks
  from the label images, models from ``--models`` (default ``DIR/models``: YCB-Video's
  points.xyz folders, a YCB objects folder with objects.json, or a BOP models folder).  The
  checkpoint's models must be in the YCB-Video frame (train on ``rede datagen --model-frame
  ycbv`` data): a checkpoint whose models sit elsewhere (bounding-box centres more than 1 cm
  from the data's) is refused.  ADD / ADD-S are computed on the data's models with
  YCB-Video's symmetric objects; there is no ``visib_fract`` (NaN in the report).

    rede eval --format ycbv --data YCB_Video_Dataset --models ycb --ckpt RUN/best.pt
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from rede.core.errors import UserError
from rede.core.jsonio import write_json

#: Per-sample arrays of a run, in this order in the JSON report.
SAMPLE_KEYS = ("index", "scene_id", "im_id", "gt_id", "obj_id", "valid", "add", "adds",
               "add_or_adds", "rot_err_deg", "trans_err_m", "score", "kp_err_m",
               "kp_spread_ratio", "floor_add", "floor_adds", "floor_add_or_adds",
               "floor_rot_err_deg", "diameter", "symmetric")
#: The per-sample errors :func:`sample_errors` computes (NaN for a failed sample).
ERROR_KEYS = ("add", "adds", "add_or_adds", "rot_err_deg", "trans_err_m", "score", "kp_err_m",
              "kp_spread_ratio", "floor_add", "floor_adds", "floor_add_or_adds",
              "floor_rot_err_deg")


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


def sample_errors(estimator, batch: dict, est, objects=None, floor_seed: int = 0
                  ) -> dict[str, np.ndarray]:
    """Per-sample errors of a batch: {"add", "adds", "add_or_adds" metres, "rot_err_deg",
    "trans_err_m", "score", "kp_err_m" (mean distance of the solver's keypoints from the
    true ones), "kp_spread_ratio" (:func:`rede.metrics.keypoint_spread_ratio`), and the same
    distances of the floor pose, true centroid + uniformly random rotation
    (:func:`rede.metrics.centroid_random_rotation`, drawn with ``floor_seed``): "floor_add",
    "floor_adds", "floor_add_or_adds", "floor_rot_err_deg"} (B,) float64 arrays.  Model
    points and symmetry from ``objects`` (an :class:`rede.keypoints.ObjectTable` of the
    data's models), default the estimator's table."""
    import torch

    from rede import metrics

    R, t = est.R.double(), est.t.double()
    dev = R.device
    R_gt, t_gt = batch["R"].to(dev).double(), batch["t"].to(dev).double()
    ids = [int(i) for i in torch.as_tensor(batch["obj_id"]).reshape(-1).tolist()]
    if objects is None:
        objects = estimator.objects
        pts = estimator.model_points(batch["obj_id"]).double()
    else:
        M = min(len(objects[i].model_points) for i in objects)
        pts = torch.stack([torch.as_tensor(np.asarray(objects[i].model_points[:M]))
                           for i in ids]).to(dev).double()
    sym = torch.tensor([objects[i].symmetric for i in ids], device=dev)
    with torch.no_grad():
        a = metrics.add(R, t, R_gt, t_gt, pts)
        s = metrics.adds(R, t, R_gt, t_gt, pts)
        gt_kps = metrics.posed_keypoints(R_gt, t_gt, estimator.keypoints(batch["obj_id"]))
        kps = est.keypoints.to(dev).double()
        Rf, tf = metrics.centroid_random_rotation(R_gt, t_gt, pts, floor_seed)
        fa, fs = metrics.add(Rf, tf, R_gt, t_gt, pts), metrics.adds(Rf, tf, R_gt, t_gt, pts)
        out = {"add": a, "adds": s, "add_or_adds": torch.where(sym, s, a),
               "rot_err_deg": metrics.rotation_error_deg(R, R_gt),
               "trans_err_m": metrics.translation_error(t, t_gt),
               "score": estimator.score(batch, est),
               "kp_err_m": metrics.keypoint_error(kps, gt_kps),
               "kp_spread_ratio": metrics.keypoint_spread_ratio(kps, gt_kps),
               "floor_add": fa, "floor_adds": fs, "floor_add_or_adds": torch.where(sym, fs, fa),
               "floor_rot_err_deg": metrics.rotation_error_deg(Rf, R_gt)}
    return {k: v.detach().cpu().double().numpy() for k, v in out.items()}


def run_estimator(estimator, dataset, indices=None, batch_size: int = 16, num_workers: int = 0,
                  progress: bool = False, desc: str = "eval",
                  objects=None) -> dict[str, np.ndarray]:
    """Estimate every sample of ``dataset`` (a :class:`rede.data.PoseDataset`, or the given
    ``indices`` of it) -> per-sample arrays (:data:`SAMPLE_KEYS`, data set order).

    Failed samples have ``valid`` False and NaN errors.  Batched DataLoader, no augmentation
    (the data set's own ``train`` flag and mask source apply).  ``objects``: the table whose
    models, diameters and symmetries the errors use (default: the estimator's).
    """
    import torch
    from torch.utils.data import DataLoader

    from rede.core.logs import progress_bar
    from rede.data import worker_init_fn

    items = EvalItems(dataset, indices)
    loader = DataLoader(items, batch_size=batch_size, shuffle=False, num_workers=num_workers,
                        collate_fn=collate_eval, worker_init_fn=worker_init_fn)
    n = len(items)
    out = {k: np.full(n, np.nan) for k in ERROR_KEYS}
    meta = {k: np.zeros(n, np.int64) for k in ("index", "scene_id", "im_id", "gt_id", "obj_id")}
    valid = np.zeros(n, bool)
    poses_R, poses_t = np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan)
    seconds = np.zeros(n)
    pos = 0
    generator = torch.Generator(estimator.device).manual_seed(estimator.settings.seed)
    with progress_bar(total=n, desc=desc, enabled=progress, leave=False) as bar:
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
                t0 = time.perf_counter()
                est = estimator.estimate_batch(chunk["batch"], generator)
                rows = np.flatnonzero(ok) + pos
                poses_R[rows] = est.R.detach().cpu().double().numpy()
                poses_t[rows] = est.t.detach().cpu().double().numpy()
                seconds[rows] = (time.perf_counter() - t0) / max(1, len(rows))
                errs = sample_errors(estimator, chunk["batch"], est, objects,
                                     floor_seed=estimator.settings.seed * 1_000_003 + pos)
                for k, v in errs.items():
                    out[k][rows] = v
            pos += B
            bar.update(B)
    valid &= np.isfinite(out["add"]) & np.isfinite(out["adds"])
    for k in out:
        out[k][~valid] = np.nan
    objs = estimator.objects if objects is None else objects
    return {**meta, "valid": valid, **out, "R": poses_R, "t": poses_t, "seconds": seconds,
            "diameter": np.array([objs[int(i)].diameter for i in meta["obj_id"]], np.float64),
            "symmetric": np.array([objs[int(i)].symmetric for i in meta["obj_id"]], bool)}


def _table(samples: dict[str, np.ndarray], prefix: str = ""):
    from rede.metrics import per_object_table

    records = [{"obj_id": int(o), "adds": s, "add": a, "add_or_adds": x, "diameter": d,
                "symmetric": bool(sym)}
               for o, s, a, x, d, sym in zip(samples["obj_id"], samples[prefix + "adds"],
                                             samples[prefix + "add"],
                                             samples[prefix + "add_or_adds"],
                                             samples["diameter"], samples["symmetric"])]
    return per_object_table(records)


def summarize(samples: dict[str, np.ndarray]) -> dict:
    """Per-object tables of per-sample arrays -> {"objects": [row], "mean": row, "all": row,
    "rotation": {"objects": [rot row], "all": rot row}, "floor": {"objects", "mean", "all"},
    "table", "rotation_table", "floor_table"}.

    A row is {obj_id, count, adds_auc, add_s_auc, adds_below_2cm, add_s_below_01d}
    (percent); a rotation row {obj_id, count, rot_median_deg, rot_p90_deg, kp_err_mm,
    kp_spread_ratio} (:func:`rede.metrics.rotation_summary`: rotation percentiles of the
    non-symmetric objects); "floor" scores the true centroid with a uniformly random rotation
    on the same samples (present when the samples carry the ``floor_*`` arrays)."""
    from dataclasses import asdict

    from rede.metrics import rotation_summary

    table = _table(samples)
    out = {"objects": [asdict(r) for r in table.rows], "mean": asdict(table.mean),
           "all": asdict(table.pooled), "table": table}
    rows, overall = rotation_summary(samples["obj_id"], samples["rot_err_deg"],
                                     samples["symmetric"], samples.get("kp_err_m"),
                                     samples.get("kp_spread_ratio"))
    out["rotation"] = {"objects": [asdict(r) for r in rows], "all": asdict(overall)}
    out["rotation_table"] = (rows, overall)
    if "floor_adds" in samples:
        floor = _table(samples, "floor_")
        _, floor_rot = rotation_summary(samples["obj_id"], samples["floor_rot_err_deg"],
                                        samples["symmetric"])
        out["floor"] = {"objects": [asdict(r) for r in floor.rows], "mean": asdict(floor.mean),
                        "all": asdict(floor.pooled),
                        "rot_median_deg": floor_rot.rot_median_deg,
                        "rot_p90_deg": floor_rot.rot_p90_deg}
        out["floor_table"] = floor
    return out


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
    from rede.core import bop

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
DATA_FORMATS = ("bop", "ycbv")


def eval_source(pe, data_root: Path, split: str | None, data_format: str = "bop",
                targets: str | Path | None = None, frames=None,
                models: str | Path | None = None):
    """The frame source to evaluate ``pe`` (a :class:`rede.api.PoseEstimator`) on -> (source,
    metric object table or None for the checkpoint's, {setting: value} for the report).

    The source holds the checkpoint's objects only; see the module docstring for the formats.
    """
    from rede.core import bop
    from rede.data import BOPFrameSource, DataError

    cfg = pe.data_cfg
    if data_format == "bop":
        split = split or "test"
        known = set(bop.load_models_info(data_root))
        obj_ids = tuple(i for i in pe.obj_ids if i in known)
        if not obj_ids:
            raise DataError(f"none of the checkpoint's objects {pe.obj_ids} is in "
                            f"{data_root / 'models' / 'models_info.json'}")
        if targets is not None:
            from rede.bop_targets import BOPTargetSource

            source = BOPTargetSource(data_root, split, targets, obj_ids)
        else:
            source = BOPFrameSource(data_root, split, cfg.min_visib_fract, cfg.min_valid_points,
                                    obj_ids)
        return source, None, {"split": split, "targets": None if targets is None
                              else str(targets)}
    if data_format == "ycbv":
        from rede import ycbv

        models = Path(models) if models is not None else data_root / "models"
        classes = data_root / "image_sets" / "classes.txt"
        table = ycbv.load_ycbv_models(models, pe.obj_ids, cfg.n_model_points,
                                      cfg.n_fps_keypoints, strict=False,
                                      classes=classes if classes.is_file() else None)
        obj_ids = tuple(i for i in pe.obj_ids if i in table)
        if not obj_ids:
            raise DataError(f"none of the checkpoint's objects {pe.obj_ids} has a model in "
                            f"{models} (YCB-Video ids {table.obj_ids})")
        far = {i: d for i, d in ycbv.frame_offsets(pe.objects, table, obj_ids).items()
               if d > ycbv.FRAME_TOLERANCE}
        if far:
            worst = max(far, key=far.get)
            raise DataError(f"the checkpoint's models of objects {sorted(far)} are not in the "
                            f"YCB-Video frame of {models} (object {worst}: bounding-box "
                            f"centres {100 * far[worst]:.1f} cm apart); train on data written "
                            f"with --model-frame ycbv")
        frames = frames if frames is not None else (split or ycbv.DEFAULT_FRAMES)
        source = ycbv.YCBVFrameSource(data_root, frames, 0, obj_ids)
        return source, table, {"split": str(frames) if isinstance(frames, (str, Path))
                               else "frames", "models": str(models)}
    raise UserError(f"unknown data format {data_format!r}; choose one of {DATA_FORMATS}")


def residual_point_settings(value: str | int) -> dict:
    """``--residual-points``: ``"all"`` or N -> the EstimatorSettings fields
    ``n_residual_points`` (N scene points) and ``n_model_points`` (2N model points, the
    defaults' ratio); raises UserError naming the value otherwise."""
    if str(value).lower() == "all":
        return {"n_residual_points": None, "n_model_points": None}
    try:
        n = int(value)
    except ValueError:
        n = 0
    if n < 1:
        raise UserError(f"--residual-points wants 'all' or a positive number, got {value!r}")
    return {"n_residual_points": n, "n_model_points": 2 * n}


def distance_field_settings(value: int | None) -> dict:
    """``--distance-field``: None (the default) or N -> the EstimatorSettings override:
    ``{}``, ``{"distance_field": N}``, or for 0 ``{"distance_field": None}`` (exact
    k-d-tree queries)."""
    return {} if value is None else {"distance_field": int(value) or None}


def evaluate(ckpt: str | Path, data_root: str | Path, split: str | None = None,
             estimator: str = "doe", mask: str = "gt", *, data_format: str = "bop",
             targets: str | Path | None = None, frames=None, models: str | Path | None = None,
             doe_keypoints: bool = True, temperature: float | None = None,
             bank_sizes: tuple[int, ...] | None = None, residual_points: str | int | None = None,
             distance_field: int | None = None, refine: bool | None = None,
             refine_iterations: int | None = None,
             icp: bool = False, icp_iterations: int | None = None, multi_start: bool = False,
             multi_start_options: dict | None = None,
             max_samples: int | None = None, batch_size: int = 16, num_workers: int = 0,
             device: str = "cpu", seed: int = 0, json_path: str | Path | None = None,
             plots_dir: str | Path | None = None, progress: bool = False,
             bop_results: str | Path | None = None, bop_method: str = "rede") -> dict:
    """Evaluate checkpoint ``ckpt`` on ``split`` of the BOP data set ``data_root`` (default
    split ``test``; ``targets``: only the instances of a ``test_targets_bop19.json``), or with
    ``data_format="ycbv"`` on the YCB-Video frames ``frames`` (default ``split``, else
    ``keyframe``) with the models of ``models`` (see the module docstring).  ``refine``,
    ``refine_iterations``, ``icp``, ``icp_iterations``: as
    :meth:`rede.api.PoseEstimator.from_checkpoint` (default: refine when the checkpoint has
    a refiner, no ICP); ``bank_sizes``, ``residual_points``: the DOE bank's subset sizes and
    how many scene / model points score its candidates (an int, or ``"all"``), over the
    :class:`rede.api.EstimatorSettings` defaults; ``distance_field``: the residuals' grid
    resolution (0: exact k-d-tree queries; None: the default; :func:`distance_field_settings`);
    ``multi_start``: finish with multi-start
    ICP and pose verification instead (:mod:`rede.multistart`), with
    ``multi_start_options`` (MultiStartConfig fields) over its defaults.

    Returns the report: {"settings", "objects" [row], "mean" row, "all" row, "failed",
    "occlusion" {criterion: curve}, "samples" {key: list}, "table" (text)}; writes it as JSON
    to ``json_path`` (atomically; NaN as null) and the plots into ``plots_dir`` when given.
    ``bop_results``: also write the estimates as a BOP19 results CSV (:mod:`rede.bop_results`)
    there, a ``METHOD_DATASET-SPLIT.csv`` file or a folder to name one in (``bop_method``,
    the data folder's name, the split); "time" is each image's share of the batched
    estimation time (network, solvers and any refinement; data loading excluded).
    """
    import dataclasses

    from rede import plots
    from rede.api import PoseEstimator
    from rede.data import PoseDataset
    from rede.metrics import format_rotation_table, format_table

    data_root = Path(data_root)
    settings = {"doe_keypoints": bool(doe_keypoints), "seed": int(seed),
                "multi_start": bool(multi_start)}
    if temperature is not None:
        settings["temperature"] = float(temperature)
    if bank_sizes is not None:
        settings["bank_sizes"] = tuple(bank_sizes)
    if residual_points is not None:
        settings.update(residual_point_settings(residual_points))
    settings.update(distance_field_settings(distance_field))
    pe = PoseEstimator.from_checkpoint(ckpt, device=device, method=estimator, refine=refine,
                                       refine_iterations=refine_iterations, icp=icp,
                                       icp_iterations=icp_iterations,
                                       multi_start_options=multi_start_options, **settings)
    source, metric_objects, data_settings = eval_source(pe, data_root, split, data_format,
                                                        targets, frames, models)
    split = data_settings["split"]
    bop_path = None if bop_results is None else bop_results_path(bop_results, bop_method,
                                                                 data_root.name, split)
    obj_ids = tuple(sorted({source.obj_id(i) for i in range(len(source))}))
    cfg = dataclasses.replace(pe.data_cfg, mask_source=mask, augment=False, obj_ids=obj_ids)
    dataset = PoseDataset(source, pe.objects, cfg, train=False, seed=seed,
                          name=str(data_root / split) if data_format == "bop"
                          else f"{data_root} ({split})")
    indices = evenly_spaced(len(dataset), max_samples)
    samples = run_estimator(pe, dataset, indices, batch_size, num_workers, progress,
                            desc=f"eval {split}", objects=metric_objects)
    if data_format == "bop":
        samples["visib_fract"] = visib_fractions(data_root, split, samples["scene_id"],
                                                 samples["im_id"], samples["gt_id"])
    else:                                       # YCB-Video has no amodal masks
        samples["visib_fract"] = np.full(len(samples["obj_id"]), np.nan)
    summary = summarize(samples)
    table = summary.pop("table")
    rot_rows, rot_all = summary.pop("rotation_table")
    floor_table = summary.pop("floor_table")
    occlusion = 1.0 - np.nan_to_num(samples["visib_fract"], nan=1.0)
    correct = {
        "ADD(-S) < 0.1 d": np.nan_to_num(samples["add_or_adds"], nan=np.inf)
        < 0.1 * samples["diameter"],
        "ADD-S < 2 cm": np.nan_to_num(samples["adds"], nan=np.inf) < 0.02,
    }
    occ_curves = {k: plots.occlusion_accuracy(occlusion, v) for k, v in correct.items()}
    report = {
        "settings": {"checkpoint": str(ckpt), "data": str(data_root), "format": data_format,
                     **data_settings,
                     "estimator": estimator, "mask": mask,
                     "has_refiner": pe.refiner is not None,
                     **dataclasses.asdict(pe.settings),
                     "bank_sizes": pe.bank_sizes,
                     **({"multi_start_config": dataclasses.asdict(pe.multi_start_cfg)}
                        if pe.settings.multi_start else {}),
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
        "rotation_text": format_rotation_table(rot_rows, rot_all),
        "floor_text": floor_line(floor_table, summary["floor"]),
    }
    if bop_results is not None:
        report["bop_results"] = str(write_bop_results(bop_path, samples, bop_method,
                                                      data_root.name, split))
    if json_path is not None:
        write_json(json_path, report)
    if plots_dir is not None:
        report["plots"] = [str(p) for p in write_plots(samples, occ_curves, plots_dir)]
    return report


def bop_results_path(path: str | Path, method: str, dataset: str, split: str) -> Path:
    """``path`` itself when it names a ``.csv`` file (checked to follow BOP's
    ``METHOD_DATASET-SPLIT.csv``), else ``path/METHOD_DATASET-SPLIT.csv``."""
    from rede.bop_results import check_results_path, results_filename
    path = Path(path)
    if path.suffix.lower() == ".csv":
        check_results_path(path)
        return path
    return path / results_filename(method, dataset, Path(str(split)).name)


def write_bop_results(path: str | Path, samples: dict, method: str, dataset: str,
                      split: str) -> Path:
    """The valid estimates of ``samples`` (:func:`run_estimator`) as a BOP19 results file
    (:func:`bop_results_path`); returns its path."""
    from rede.bop_results import write_results
    out = bop_results_path(path, method, dataset, split)
    ok = np.asarray(samples["valid"], bool)
    return write_results(out, samples["scene_id"][ok], samples["im_id"][ok],
                         samples["obj_id"][ok], samples["score"][ok], samples["R"][ok],
                         samples["t"][ok], samples["seconds"][ok])


def floor_line(table, floor: dict) -> str:
    """One line: the floor (true centroid + uniformly random rotation) on the same samples,
    mean over objects, for comparison with the estimator's row."""
    m = table.mean
    return (f"floor (true centroid + random rotation), mean over objects: ADD-S AUC "
            f"{m.adds_auc:.2f}, ADD(-S) AUC {m.add_s_auc:.2f}, ADD-S<2cm {m.adds_below_2cm:.2f}, "
            f"ADD(-S)<0.1d {m.add_s_below_01d:.2f}, rotation median "
            f"{floor['rot_median_deg']:.1f} deg (non-symmetric objects)")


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


# --------------------------------------------------------------------------- CLI
def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", dest="data_root", type=Path, required=True,
                   help="data set folder: BOP (with models/ and the split) or YCB-Video")
    p.add_argument("--format", dest="data_format", choices=DATA_FORMATS, default="bop",
                   help="layout of --data: a BOP data set or YCB-Video's own (default: bop)")
    p.add_argument("--split", help="BOP split to evaluate (default: test); ycbv: the frame "
                                   "list image_sets/SPLIT.txt (default: keyframe)")
    p.add_argument("--targets", type=Path,
                   help="bop: evaluate only the instances of this test_targets_bop19.json")
    p.add_argument("--frames", help="ycbv: frame list file, or a glob under --data "
                                    "(e.g. 'data/0048/*-color.png')")
    p.add_argument("--models", type=Path, help="ycbv: models folder - YCB-Video's "
                   "<name>/points.xyz, a YCB objects folder with objects.json, or BOP models "
                   "(default: DATA/models)")
    p.add_argument("--ckpt", type=Path, required=True, help="checkpoint (RUN/best.pt)")
    p.add_argument("--json", dest="json_path", type=Path, help="write the report here")
    p.add_argument("--estimator", choices=("doe", "svd", "ransac"), default="doe",
                   help="pose solver (ablation; default: doe)")
    p.add_argument("--doe-keypoints", action=argparse.BooleanOptionalAction, default=True,
                   help="confidence-weighted keypoints (--no-doe-keypoints: plain mean)")
    p.add_argument("--temperature", type=float, help="DOE softmax temperature, metres")
    p.add_argument("--bank-sizes", type=int, nargs="+", metavar="SIZE",
                   help="keypoint subset sizes of the DOE solver bank, e.g. '3' (the paper's "
                        "minimal bank) or '3 7 8 9' (default: rede.api.EstimatorSettings)")
    p.add_argument("--residual-points", metavar="N|all",
                   help="scene points (and twice as many model points) that score the DOE "
                        "candidates, or 'all' (default: rede.api.EstimatorSettings)")
    p.add_argument("--distance-field", type=int, metavar="N",
                   help="DOE residuals on all model points from a distance field of N grid "
                        "nodes per axis; 0: exact k-d-tree queries (default: "
                        "rede.api.EstimatorSettings)")
    p.add_argument("--refine", action=argparse.BooleanOptionalAction, default=None,
                   help="apply the checkpoint's iterative refiner (default: when it has one)")
    p.add_argument("--refine-iterations", type=int,
                   help="refiner iterations (default: the refiner's configured number)")
    p.add_argument("--icp", action="store_true",
                   help="finish with point-to-point ICP on the object's depth points")
    p.add_argument("--icp-iterations", type=int, help="ICP iterations (default: 20)")
    p.add_argument("--multi-start", action="store_true",
                   help="finish with ICP from many start rotations and keep the pose that best "
                        "explains the crop's depth and colour (instead of --icp)")
    p.add_argument("--multi-start-config", type=Path, default=None, metavar="YAML",
                   help="MultiStartConfig fields for --multi-start (section 'multi_start' if "
                        "present); 'axial_steps: 0', 'top: 8', 'coarse_points: 128' give the "
                        "earlier, twice as fast search")
    p.add_argument("--ablation", action="store_true",
                   help="print the ablation table (SVD / DOE keypoints / DOE pose / + refiner "
                        "/ + ICP) for ground-truth and noisy masks, instead of one evaluation")
    p.add_argument("--mask", choices=("gt", "noisy"), default=None,
                   help="object masks: ground truth or degraded (default: gt; with "
                        "--ablation: both)")
    p.add_argument("--plots", dest="plots_dir", type=Path, help="write PNG plots here")
    p.add_argument("--bop-results", type=Path, default=None, metavar="CSV",
                   help="also write the estimates as a BOP19 results file for bop_toolkit's "
                        "eval_bop19_pose.py: METHOD_DATASET-SPLIT.csv, or a folder to write "
                        "one in")
    p.add_argument("--bop-method", default="rede",
                   help="METHOD in the results file's name (default: rede)")
    p.add_argument("--max-samples", type=int, help="evaluate at most N evenly spread samples")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--workers", type=int, default=2, help="data-loader worker processes")
    p.add_argument("--device", default="auto", help="cpu, cuda or auto (default)")
    p.add_argument("--seed", type=int, default=0, help="seed of point sampling / mask noise")
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def multi_start_options(args) -> dict | None:
    """The ``--multi-start-config`` YAML as MultiStartConfig fields (checked), or None."""
    path = getattr(args, "multi_start_config", None)
    if path is None:
        return None
    from rede.core.config import from_dict, load_yaml
    from rede.multistart import MultiStartConfig

    if not (args.multi_start or args.ablation):
        raise UserError("--multi-start-config needs --multi-start (or --ablation)")
    data = load_yaml(path, "multi_start", section_optional=True)
    from_dict(MultiStartConfig, data, str(path))          # unknown or bad fields: clear error
    return data


def run(args) -> int:
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    device = args.device
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if args.data_format == "bop" and (args.frames or args.models):
        raise UserError("--frames and --models are for --format ycbv")
    if args.data_format == "ycbv" and args.targets:
        raise UserError("--targets is for --format bop")
    if args.ablation:
        from rede.ablation import run as run_ablation

        return run_ablation(args, device)
    report = evaluate(args.ckpt, args.data_root, args.split, args.estimator,
                      args.mask or "gt", data_format=args.data_format, targets=args.targets,
                      frames=args.frames, models=args.models, doe_keypoints=args.doe_keypoints,
                      temperature=args.temperature, bank_sizes=args.bank_sizes,
                      residual_points=args.residual_points,
                      distance_field=args.distance_field, refine=args.refine,
                      refine_iterations=args.refine_iterations, icp=args.icp,
                      icp_iterations=args.icp_iterations, multi_start=args.multi_start,
                      multi_start_options=multi_start_options(args),
                      max_samples=args.max_samples, batch_size=args.batch_size,
                      num_workers=args.workers, device=device, seed=args.seed,
                      json_path=args.json_path, plots_dir=args.plots_dir,
                      progress=not args.quiet, bop_results=args.bop_results,
                      bop_method=args.bop_method)
    s = report["settings"]
    stages = "".join([" + refiner" if s["refine"] else "",
                      " + multi-start ICP" if s["multi_start"] else " + ICP" if s["icp"] else ""])
    print(f"{s['estimator']}{stages} estimator, {s['mask']} masks, {s['n_samples']} samples "
          f"({report['failed']} failed) of {s['data']} ({s['format']} {s['split']}"
          + (f", targets {s['targets']}" if s.get("targets") else "") + ")")
    print(report["table"])
    print(report["floor_text"])
    print(report["rotation_text"])
    for p in [args.json_path, report.get("bop_results"), *report.get("plots", [])]:
        if p is not None:
            print(f"wrote {p}")
    return 0
