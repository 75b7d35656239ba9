"""``rede eval --ablation``: REDE's ablation table (Hua et al., RA-L 2021) for one checkpoint.

Rows, each one :func:`rede.evaluate.evaluate` of the checkpoint on the same samples (the
inference path of the API, nothing re-implemented here):

- "SVD over all keypoints": no DOE - the plain mean of each keypoint's votes, then one
  Kabsch fit over all keypoints (``--estimator svd --no-doe-keypoints``);
- "DOE for keypoints": confidence-weighted keypoints, one Kabsch fit (``--estimator svd``);
- "DOE for keypoints and pose": plus the solver bank and residual-weighted aggregation
  (``--estimator doe``, the estimator alone: ``--no-refine``);
- "+ refiner": plus the iterative refiner of a ``rede train-refiner`` checkpoint (not
  available, ``null`` in the JSON, for a checkpoint without one);
- "+ ICP": plus point-to-point ICP on the object's depth points (after the refiner when the
  checkpoint has one);
- "+ multi-start ICP": instead of that ICP, ICP from 216 start rotations around the pose and
  the hypothesis that best explains the crop's depth and colour (:mod:`rede.multistart`).

Columns: ADD-S AUC, ADD(-S) AUC (0-10 cm) and ADD-S < 2 cm (percent), per object and mean
over objects, and for the mean rows the median and 90th percentile rotation error of the
non-symmetric objects (degrees), the network's keypoint error (mm) and keypoint spread ratio
(:func:`rede.metrics.rotation_summary`); one table for ground-truth masks and one for noisy
masks (a degraded copy, deterministic for ``--seed``: every row sees the same masks).  Each
table ends with the floor row, the true centroid with a uniformly random rotation scored on
the same samples: a network that has not learned orientation lands near it.

    rede eval --ablation --data DIR --split test --ckpt RUN2/refined.pt --json ablation.json \
        --plots DIR --max-samples 500
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

from rede.core.errors import UserError


@dataclass(frozen=True)
class Variant:
    """One row of the ablation table: the :func:`rede.evaluate.evaluate` switches."""
    key: str
    label: str
    short: str            # column header of the per-object table
    estimator: str
    doe_keypoints: bool
    refine: bool
    icp: bool
    multi_start: bool = False


VARIANTS = (
    Variant("svd", "SVD over all keypoints", "SVD all kps", "svd", False, False, False),
    Variant("doe_keypoints", "DOE for keypoints", "DOE kps", "svd", True, False, False),
    Variant("doe", "DOE for keypoints and pose", "DOE kps+pose", "doe", True, False, False),
    Variant("refiner", "+ refiner", "+ refiner", "doe", True, True, False),
    Variant("icp", "+ ICP", "+ ICP", "doe", True, True, True),
    Variant("multi_start", "+ multi-start ICP", "+ multi ICP", "doe", True, True, True, True),
)
#: (summary key, column title)
METRICS = (("adds_auc", "ADD-S AUC"), ("add_s_auc", "ADD(-S) AUC"),
           ("adds_below_2cm", "ADD-S < 2 cm"))
#: (rotation-row key, column title) of the mean table (:class:`rede.metrics.RotationRow`)
ROTATION_COLUMNS = (("rot_median_deg", "rot med"), ("rot_p90_deg", "rot p90"),
                    ("kp_err_mm", "kp err mm"), ("kp_spread_ratio", "kp spread"))
MASKS = ("gt", "noisy")
MASK_TITLES = {"gt": "ground-truth masks", "noisy": "noisy masks"}


def ablation(ckpt: str | Path, data_root: str | Path, split: str | None = None,
             masks: tuple[str, ...] = MASKS, *, data_format: str = "bop", targets=None,
             frames=None, models=None, temperature: float | None = None,
             bank_sizes: tuple[int, ...] | None = None, residual_points=None,
             refine_iterations: int | None = None, icp_iterations: int | None = None,
             multi_start_options: dict | None = None,
             max_samples: int | None = None, batch_size: int = 16, num_workers: int = 0,
             device: str = "cpu", seed: int = 0, json_path: str | Path | None = None,
             plots_dir: str | Path | None = None, progress: bool = False) -> dict:
    """Evaluate every :data:`VARIANTS` row for every mask source in ``masks``.

    Arguments as :func:`rede.evaluate.evaluate`.  Returns {"settings", "variants" [{key,
    label, ...}], "tables" {mask: {variant key: {"mean", "objects", "all", "failed",
    "n_samples", "stages", "settings", "rotation" (the rotation / keypoint row over all
    samples), "samples" {obj_id, adds, add_or_adds}} or None when unavailable}}, "floors"
    {mask: the floor's summary on the same samples}, "text"}; writes it as JSON to ``json_path`` (atomically; NaN as null) and
    ``ablation.png`` (bar plot of the mean rows) into ``plots_dir`` when given.
    """
    from rede.checkpoint import has_refiner, load_checkpoint
    from rede.core.jsonio import write_json
    from rede.evaluate import evaluate

    bad = [m for m in masks if m not in MASKS]
    if bad or not masks:
        raise UserError(f"ablation masks must be among {MASKS}, got {list(masks)}")
    with_refiner = has_refiner(load_checkpoint(ckpt))
    tables: dict[str, dict] = {}
    floors: dict[str, dict] = {}
    first = None
    for mask in masks:
        rows = {}
        for v in VARIANTS:
            if v.key == "refiner" and not with_refiner:
                rows[v.key] = None
                continue
            refine = v.refine and with_refiner
            rep = evaluate(ckpt, data_root, split, v.estimator, mask, data_format=data_format,
                           targets=targets, frames=frames, models=models,
                           doe_keypoints=v.doe_keypoints, temperature=temperature,
                           bank_sizes=bank_sizes, residual_points=residual_points,
                           refine=refine, refine_iterations=refine_iterations, icp=v.icp,
                           icp_iterations=icp_iterations, multi_start=v.multi_start,
                           multi_start_options=multi_start_options,
                           max_samples=max_samples,
                           batch_size=batch_size, num_workers=num_workers, device=device,
                           seed=seed, progress=progress)
            first = first or rep
            s = rep["samples"]
            rows[v.key] = {
                "mean": rep["mean"], "objects": rep["objects"], "all": rep["all"],
                "failed": rep["failed"], "n_samples": rep["settings"]["n_samples"],
                "stages": [v.estimator] + (["refiner"] if refine else [])
                + (["multi_start_icp"] if v.multi_start else ["icp"] if v.icp else []),
                "settings": rep["settings"], "rotation": rep["rotation"]["all"],
                "samples": {k: s[k] for k in ("obj_id", "adds", "add_or_adds")}}
            floors.setdefault(mask, rep["floor"])
        tables[mask] = rows
    fs = first["settings"]
    settings = {"checkpoint": str(ckpt), "data": str(data_root), "format": fs["format"],
                "split": fs["split"], "masks": list(masks), "has_refiner": with_refiner,
                "max_samples": max_samples, "n_samples": fs["n_samples"],
                "n_instances": fs["n_instances"], "seed": seed}
    report = {"settings": settings, "variants": [asdict(v) for v in VARIANTS],
              "metrics": [k for k, _ in METRICS], "tables": tables, "floors": floors}
    report["text"] = format_ablation(report)
    if json_path is not None:
        write_json(json_path, report)
    if plots_dir is not None:
        report["plots"] = [str(write_plot(report, Path(plots_dir) / "ablation.png"))]
    return report


# --------------------------------------------------------------------------- text
def _label(v: Variant, with_refiner: bool) -> str:
    if v.key in ("icp", "multi_start") and not with_refiner:
        return f"{v.label} (no refiner)"
    return v.label


def format_ablation(report: dict) -> str:
    """The text of an :func:`ablation` report: per mask source, the mean-over-objects table
    (one row per variant) and the per-object table (ADD-S AUC / ADD(-S) AUC / ADD-S < 2 cm
    per variant)."""
    s = report["settings"]
    out = []
    for mask, rows in report["tables"].items():
        out.append(f"Ablation, {MASK_TITLES[mask]}: {s['n_samples']} samples of {s['data']} "
                   f"({s['format']} {s['split']}), checkpoint {s['checkpoint']}")
        width = max(len(_label(v, s["has_refiner"])) for v in VARIANTS) + 2
        head = (f"{'mean over objects':<{width}}" + "".join(f"{t:>14}" for _, t in METRICS)
                + "".join(f"{t:>11}" for _, t in ROTATION_COLUMNS))
        out += [head, "-" * len(head)]
        for v in VARIANTS:
            row = rows.get(v.key)
            label = f"{_label(v, s['has_refiner']):<{width}}"
            if row is None:
                out.append(label + "".join(f"{'-':>14}" for _ in METRICS)
                           + "   (checkpoint has no refiner)")
            else:
                rot = row.get("rotation") or {}
                out.append(label + "".join(f"{row['mean'][k]:>14.2f}" for k, _ in METRICS)
                           + "".join(f"{rot.get(k, float('nan')):>11.{d}f}"
                                     for (k, _), d in zip(ROTATION_COLUMNS, (1, 1, 1, 2))))
        floor = report.get("floors", {}).get(mask)
        if floor is not None:
            out.append(f"{'floor: true centroid + random rotation':<{width}}"
                       + "".join(f"{floor['mean'][k]:>14.2f}" for k, _ in METRICS)
                       + f"{floor['rot_median_deg']:>11.1f}{floor['rot_p90_deg']:>11.1f}")
        # per object: one cell of three numbers per variant
        present = [v for v in VARIANTS if rows.get(v.key) is not None]
        cell = 6 * len(METRICS) - 1          # "xx.x" numbers, 5 wide, one space apart
        out.append("")
        out.append("per object: " + " / ".join(t for _, t in METRICS))
        head = f"{'object':<8}{'n':>6} " + "".join(f"| {v.short:<{cell}} " for v in present)
        head = head.rstrip()
        out += [head, "-" * len(head)]
        ref = rows[present[0].key]
        per = {v.key: {r["obj_id"]: r for r in rows[v.key]["objects"]} for v in present}
        for r in ref["objects"]:
            line = f"{r['obj_id']:<8}{r['count']:>6} "
            for v in present:
                o = per[v.key][r["obj_id"]]
                line += "| " + " ".join(f"{o[k]:5.1f}" for k, _ in METRICS) + " "
            out.append(line.rstrip())
        line = f"{'mean':<8}{ref['mean']['count']:>6} "
        for v in present:
            m = rows[v.key]["mean"]
            line += "| " + " ".join(f"{m[k]:5.1f}" for k, _ in METRICS) + " "
        out += [line.rstrip(), ""]
    return "\n".join(out).rstrip() + "\n"


def write_plot(report: dict, path: Path) -> Path:
    """Bar plot of the mean rows (:func:`rede.plots.plot_ablation`)."""
    from rede import plots

    has_ref = report["settings"]["has_refiner"]
    means = {}
    for mask, rows in report["tables"].items():
        means[MASK_TITLES[mask]] = {
            _label(v, has_ref): {t: rows[v.key]["mean"][k] for k, t in METRICS}
            for v in VARIANTS if rows.get(v.key) is not None}
    return plots.plot_ablation(means, path)


# --------------------------------------------------------------------------- CLI
def run(args, device: str) -> int:
    """``rede eval --ablation`` (arguments of :func:`rede.evaluate.add_arguments`)."""
    from rede.evaluate import multi_start_options

    clash = [flag for flag, on in (("--estimator", args.estimator != "doe"),
                                   ("--no-doe-keypoints", not args.doe_keypoints),
                                   ("--refine/--no-refine", args.refine is not None),
                                   ("--icp", args.icp),
                                   ("--multi-start", args.multi_start)) if on]
    if clash:
        raise UserError(f"--ablation evaluates every variant itself; drop {', '.join(clash)}")
    masks = (args.mask,) if args.mask else MASKS
    report = ablation(args.ckpt, args.data_root, args.split, masks,
                      data_format=args.data_format, targets=args.targets, frames=args.frames,
                      models=args.models, temperature=args.temperature,
                      bank_sizes=args.bank_sizes, residual_points=args.residual_points,
                      refine_iterations=args.refine_iterations,
                      icp_iterations=args.icp_iterations, max_samples=args.max_samples,
                      multi_start_options=multi_start_options(args),
                      batch_size=args.batch_size, num_workers=args.workers, device=device,
                      seed=args.seed, json_path=args.json_path, plots_dir=args.plots_dir,
                      progress=not args.quiet)
    print(report["text"], end="")
    for p in [args.json_path, *report.get("plots", [])]:
        if p is not None:
            print(f"wrote {p}")
    return 0
