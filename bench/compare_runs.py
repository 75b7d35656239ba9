"""Print the per-epoch validation rows of two or more training runs side by side (markdown).

Reads each run's ``log.csv`` (:class:`rede.train.RunLog`: one ``epoch`` row per epoch with the
``val_*`` columns, :func:`rede.plots.epoch_rows`) and prints one table row per epoch with the
chosen metric of every run, and the difference of each run from the first; ``--plot PNG`` draws
the same columns as curves. Used for paired runs, such as the loss ablation's
twin (the same recipe with and without the pose loss)::

    python bench/compare_runs.py checkpoints/ycb_light/confstart_run runs/ycb_sim_twin_nopose \\
        --names "pose loss from 13" "no pose loss" --metrics val_add_s_auc val_rot_median_deg \\
        --plot out/twin.png --mark-epoch 13
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from rede.plots import epoch_rows, plot_training_curves


def table(runs: list[dict[int, dict[str, str]]], names: list[str], metrics: list[str]) -> str:
    """Markdown table: one row per epoch any run reached; '-' where a run has no such epoch."""
    head = ["epoch"]
    for m in metrics:
        head += [f"{n}: {m}" for n in names] + [f"{n} - {names[0]}" for n in names[1:]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for epoch in sorted(set().union(*runs)):
        cells = [str(epoch)]
        for m in metrics:
            vals = [float(r[epoch][m]) if epoch in r and r[epoch].get(m) else None for r in runs]
            cells += ["-" if v is None else f"{v:.2f}" for v in vals]
            cells += ["-" if v is None or vals[0] is None else f"{v - vals[0]:+.2f}" for v in vals[1:]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path,
                   help="run folders (or log.csv files); the first is the reference")
    p.add_argument("--names", nargs="+", help="one label per run (default: the folder names)")
    p.add_argument("--metrics", nargs="+", default=["val_add_s_auc", "val_rot_median_deg"],
                   help="log.csv columns to show (default: ADD(-S) AUC and rotation median)")
    p.add_argument("--plot", type=Path, help="also draw the columns as curves into this PNG")
    p.add_argument("--mark-epoch", type=int, help="dashed line at this epoch on the plot")
    a = p.parse_args(argv)
    names = a.names or [r.name for r in a.runs]
    if len(names) != len(a.runs):
        p.error(f"--names has {len(names)} labels for {len(a.runs)} runs")
    try:
        runs = [epoch_rows(r) for r in a.runs]
    except (FileNotFoundError, ValueError) as e:
        p.error(str(e))
    missing = [m for m in a.metrics if not any(m in row for r in runs for row in r.values())]
    if missing:
        p.error(f"no such log.csv column(s): {', '.join(missing)}")
    print(table(runs, names, a.metrics))
    if a.plot:
        print(f"wrote {plot_training_curves(dict(zip(names, runs)), a.metrics, a.plot, a.mark_epoch)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
