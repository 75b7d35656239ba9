"""Rebuild the shipped YCB model in one command (the recipe of ``checkpoints/ycb_light``).

    python demos/build_ycb_model.py --objects ../shared/ycb [--data data/ycb_sim] [--runs runs]

Stages (each resumes where an interrupted run stopped; all settings in configs/ycb_sim/):
1. ``rede datagen`` the training split (seed 1000), a held-out test split of heavy clutter
   (6-10 objects per scene, seed 3000) and the further training splits that the fine-tunes
   use (:data:`FINETUNES`; ``train2`` ... ``train7``, seeds 4000, 5000, ..., 9000);
2. ``rede train`` the light estimator (:data:`RUN`: configs/ycb_sim/train_confidence.yaml,
   one torch thread), resuming the run committed in ``checkpoints/ycb_light/confstart_run/``
   when there is one, then the fine-tunes of :data:`FINETUNES` (each ``--init-from`` the
   last.pt of the stage before);
3. ``rede train-refiner`` the iterative refiner on the estimator's poses (``--skip-refiner``:
   the estimator alone, as shipped);
4. ``rede eval`` and ``rede eval --ablation`` on the test split; the checkpoint (with
   ``--skip-refiner``, as shipped: the final epochs of the :data:`ENSEMBLE` stages packed
   into one ensemble checkpoint; else the last stage's final epoch with its refiner; without
   optimiser state), its configs and the report (JSON and plots) are copied to
   ``checkpoints/ycb_light/``.

Training runs in this process on one thread; on a multi-core machine the same stages run
faster under ``torchrun --standalone --nproc_per_node=2 -m rede.cli train ...`` with the
options this script prints (the sample order and global batch are the same).
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "configs" / "ycb_sim"
#: The recipe's training run: (run folder under --runs, config, the run folder committed
#: under --ship that a fresh clone resumes).
RUN = ("ycb_sim_confstart", "train_confidence.yaml", "confstart_run")
#: The fine-tunes after the recipe's run, in order: (run folder under --runs, config, further
#: splits of --data trained on beside ``train``, each made by configs/ycb_sim/datagen_SPLIT.yaml).
FINETUNES: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("ycb_sim_longer", "train_longer.yaml", ()),     # a second cosine schedule of 14 epochs
    ("ycb_sim_longer_2", "train_longer.yaml", ()),   # and a third, from the second's last epoch
    ("ycb_sim_longer_3", "train_longer.yaml", ()),   # and a fourth, from the third's
    ("ycb_sim_longer_4", "train_longer.yaml", ()),   # and a fifth (not shipped alone)
    ("ycb_sim_train2", "train_longer.yaml", ("train2",)),  # a sixth, on train + train2
    ("ycb_sim_train3", "train_longer.yaml", ("train2", "train3")),  # a seventh, + train3
    ("ycb_sim_train4", "train_longer.yaml", ("train2", "train3", "train4")),  # an eighth
    ("ycb_sim_train5", "train_longer.yaml", ("train2", "train3", "train4", "train5")),  # a ninth
    ("ycb_sim_train6", "train_longer.yaml",
     ("train2", "train3", "train4", "train5", "train6")),  # a tenth, + train6
    ("ycb_sim_train7", "train_restart.yaml",
     ("train2", "train3", "train4", "train5", "train6", "train7")),  # an eleventh, + train7
)
#: The fine-tunes whose final epochs ship together as one ensemble (their DOE banks pooled,
#: :func:`rede.checkpoint.ensemble_copy`; docs/learning.md, "Two networks' banks pooled").
ENSEMBLE: tuple[str, ...] = ("ycb_sim_train6", "ycb_sim_train7")


def rede(*args) -> None:
    from rede.cli import main
    print("$ rede " + " ".join(map(str, args)), flush=True)
    rc = main([str(a) for a in args])
    if rc:
        raise SystemExit(f"rede {args[0]} failed with exit code {rc}")


def seed_run(run: Path, committed: Path, config: Path) -> None:
    """Start ``run`` from the training run committed beside the shipped model (``committed``:
    last.pt, log.csv, config.yaml), when ``run`` has no checkpoint of its own and the
    committed one was trained with ``config``: a fresh clone, on any machine, then resumes
    the training where it was committed."""
    import yaml

    if (run / "last.pt").is_file() or not (committed / "last.pt").is_file():
        return
    want = yaml.safe_load(config.read_text())
    have = yaml.safe_load((committed / "config.yaml").read_text())
    differ = [k for k, v in want.items() if k not in ("epochs", "num_workers") and
              (have.get(k) != v if not isinstance(v, dict)
               else any(have.get(k, {}).get(kk) != vv for kk, vv in v.items()))]
    if differ:
        print(f"not resuming from {committed}: its config differs from the recipe in {differ}")
        return
    run.mkdir(parents=True, exist_ok=True)
    for name in ("last.pt", "log.csv", "config.yaml"):
        if (committed / name).is_file():
            shutil.copyfile(committed / name, run / name)
    print(f"resuming the committed training run {committed} in {run}")


def main(argv=None) -> int:
    from rede.checkpoint import ensemble_copy, inference_copy
    from rede.core.logs import configure_logging
    configure_logging()
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", default=os.environ.get("REDE_YCB_DIR"),
                   required="REDE_YCB_DIR" not in os.environ,
                   help="YCB objects folder (default: $REDE_YCB_DIR)")
    p.add_argument("--data", type=Path, default=REPO / "data" / "ycb_sim", help="data set folder")
    p.add_argument("--runs", type=Path, default=REPO / "runs", help="training runs folder")
    p.add_argument("--ship", type=Path, default=REPO / "checkpoints" / "ycb_light",
                   help="where the checkpoint and its report are copied")
    p.add_argument("--skip-refiner", action="store_true", help="ship the estimator alone")
    a = p.parse_args(argv)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    os.environ.setdefault("OMP_NUM_THREADS", "1")

    extra = dict.fromkeys(s for _, _, splits in FINETUNES for s in splits)
    for split in ("train", "test", *extra):
        rede("datagen", "--config", CONFIGS / f"datagen_{split}.yaml", "--objects", a.objects,
             "--out", a.data, "--resume")
    name, config, committed = RUN
    est_run, ref_run = a.runs / name, a.runs / "ycb_sim_refiner"
    seed_run(est_run, a.ship / committed, CONFIGS / config)
    train_args = ["--data", a.data, "--split", "train", "--out", est_run, "--config",
                  CONFIGS / config, "--threads", "1"]
    rede("train", *train_args, *(["--resume"] if (est_run / "last.pt").is_file() else []))
    # the fine-tunes, each from the weights before (docs/learning.md)
    prev = est_run
    for name, config, splits in FINETUNES:
        ft_run = a.runs / name
        also = [x for s in splits for x in ("--data", f"{a.data}:{s}")]
        ft_args = ["--data", a.data, *also, "--split", "train", "--out", ft_run, "--config",
                   CONFIGS / config, "--threads", "1"]
        rede("train", *ft_args, *(["--resume"] if (ft_run / "last.pt").is_file()
                                  else ["--init-from", prev / "last.pt"]))
        prev = ft_run
    # the final epoch: the end of the cosine schedule, reproducible from the committed run
    # (best.pt picks among epochs whose validation figures differ by less than their noise)
    ckpt = prev / "last.pt"
    if not a.skip_refiner:
        ref_args = ["--data", a.data, "--split", "train", "--ckpt", ckpt, "--out", ref_run,
                    "--config", CONFIGS / "refiner.yaml", "--threads", "1"]
        rede("train-refiner", *ref_args, *(["--resume"] if (ref_run / "last.pt").is_file() else []))
        ckpt = ref_run / "refined.pt"
    a.ship.mkdir(parents=True, exist_ok=True)
    if ENSEMBLE and a.skip_refiner:       # the estimator alone, as shipped: the ensemble
        shipped = ensemble_copy([a.runs / name / "last.pt" for name in ENSEMBLE],
                                a.ship / "model.pt")
    else:
        shipped = inference_copy(ckpt, a.ship / "model.pt")
    for cfg in CONFIGS.glob("*.yaml"):
        shutil.copyfile(cfg, a.ship / cfg.name)
    report = a.ship / "report"
    rede("eval", "--data", a.data, "--split", "test", "--ckpt", shipped, "--json",
         report / "eval.json", "--plots", report, "--threads", "1")
    rede("eval", "--ablation", "--data", a.data, "--split", "test", "--ckpt", shipped, "--json",
         report / "ablation.json", "--threads", "1")
    print(f"shipped {shipped} ({shipped.stat().st_size / 1e6:.1f} MB) with its report in {report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
