"""``rede curves``: training runs' per-epoch figures, side by side and as curves.

A run folder's ``log.csv`` (:class:`rede.train.RunLog`) has one ``epoch`` row per epoch with the
loss and the validation figures (``val_*`` columns). :func:`epoch_rows` reads them,
:func:`training_curve` takes one column out, :func:`compare_table` sets several runs side by
side (markdown, with each run's difference from the first) and
:func:`rede.plots.plot_training_curves` draws them. ``rede train`` and ``rede train-refiner``
redraw their own ``RUN/curves.png`` after each epoch; this command compares runs, e.g. the loss
ablation's twins (the same recipe with and without the pose loss)::

    rede curves checkpoints/ycb_light/confstart_run runs/ycb_sim_twin_nopose \\
        --names "pose loss from 13" "no pose loss" --plot out/twin.png --mark-epoch 13

Epochs are 1-based here (the log's ``epoch`` column, and ``pose_loss_start_epoch``, count from 0).
"""
from __future__ import annotations

import argparse
import csv
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

from rede.core.errors import UserError

#: The columns shown by default: validation ADD(-S) AUC and rotation median.
DEFAULT_COLUMNS = ("val_add_s_auc", "val_rot_median_deg")


class RunLogError(UserError):
    """A training log that is missing or is not one."""


def epoch_rows(log_csv: str | Path) -> dict[int, dict[str, str]]:
    """The ``epoch`` rows of a run's ``log.csv`` (the file, or its run folder).

    -> {1-based epoch: row (column -> text, "" where empty)}; the last row of an epoch wins
    (a resumed run may repeat one). RunLogError naming the file if it is missing or has no
    ``epoch`` / ``kind`` columns.
    """
    path = Path(log_csv)
    if path.is_dir():
        path = path / "log.csv"
    if not path.is_file():
        raise RunLogError(f"{path}: no training log (log.csv)")
    rows: dict[int, dict[str, str]] = {}
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        if not {"epoch", "kind"} <= set(reader.fieldnames or ()):
            raise RunLogError(f"{path}: not a training log (no 'epoch' and 'kind' columns)")
        for row in reader:
            if row["kind"] == "epoch":
                rows[int(row["epoch"]) + 1] = row
    return rows


def training_curve(rows: Mapping[int, Mapping[str, str]], column: str
                   ) -> tuple[np.ndarray, np.ndarray]:
    """(epochs (E,), values (E,)) of one column over :func:`epoch_rows`' rows, in epoch order,
    leaving out epochs where the column is empty or missing."""
    pts = [(e, float(r[column])) for e, r in sorted(rows.items()) if r.get(column, "") != ""]
    if not pts:
        return np.zeros(0, np.int64), np.zeros(0, np.float64)
    e, v = zip(*pts)
    return np.asarray(e, np.int64), np.asarray(v, np.float64)


def compare_table(runs: Mapping[str, Mapping[int, Mapping[str, str]]],
                  columns: Sequence[str]) -> str:
    """Markdown table, one row per epoch any run reached: per column, every run's value and
    each later run's difference from the first; '-' where a run has no value."""
    names = list(runs)
    head = ["epoch"]
    for c in columns:
        head += [f"{n}: {c}" for n in names] + [f"{n} - {names[0]}" for n in names[1:]]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    curves = {c: [dict(zip(*(a.tolist() for a in training_curve(runs[n], c)))) for n in names]
              for c in columns}
    for epoch in sorted(set().union(*(r.keys() for r in runs.values()))):
        cells = [str(epoch)]
        for c in columns:
            vals = [per_run.get(epoch) for per_run in curves[c]]
            cells += ["-" if v is None else f"{v:.2f}" for v in vals]
            cells += ["-" if v is None or vals[0] is None else f"{v - vals[0]:+.2f}"
                      for v in vals[1:]]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("runs", nargs="+", type=Path,
                   help="run folders (or their log.csv); the first is the reference")
    p.add_argument("--names", nargs="+", help="one label per run (default: the folder names)")
    p.add_argument("--columns", nargs="+", default=list(DEFAULT_COLUMNS),
                   help="log.csv columns to show (default: %(default)s)")
    p.add_argument("--plot", type=Path, help="also draw the columns as curves into this PNG")
    p.add_argument("--mark-epoch", type=int, help="dashed line at this (1-based) epoch")


def run(args) -> int:
    from rede.plots import plot_training_curves

    names = args.names or [r.name if r.is_dir() else r.parent.name for r in args.runs]
    if len(names) != len(args.runs) or len(set(names)) != len(names):
        raise UserError(f"--names: want {len(args.runs)} distinct labels, got {names}")
    runs = {n: epoch_rows(r) for n, r in zip(names, args.runs)}
    missing = [c for c in args.columns if not any(c in row for r in runs.values()
                                                  for row in r.values())]
    if missing:
        raise UserError(f"no such log.csv column(s): {', '.join(missing)}")
    print(compare_table(runs, args.columns))
    if args.plot:
        print(f"wrote {plot_training_curves(runs, list(args.columns), args.plot, args.mark_epoch)}")
    return 0
