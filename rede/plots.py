"""Evaluation plots: accuracy-threshold curves, accuracy against occlusion and ablation bars
(matplotlib, Agg).

The curve data are pure functions (:func:`accuracy_curve`, :func:`occlusion_accuracy`), also
stored in the JSON report; the ``plot_*`` functions draw them with matplotlib's object API
(``Figure`` + ``FigureCanvasAgg``: no pyplot state, no GUI backend) and write PNGs atomically.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from rede.core.atomic import save_figure

#: Occlusion bins (1 - visib_fract) of the occlusion curve.
OCCLUSION_BINS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0)


def _finite(distances) -> np.ndarray:
    d = np.asarray(distances, np.float64).ravel().copy()
    d[~np.isfinite(d)] = np.inf       # failed estimates (NaN) count as wrong
    return d


def accuracy_curve(distances, thresholds) -> np.ndarray:
    """Percent of ``distances`` (S,) at most each threshold (T,) -> (T,); NaN if S = 0."""
    d = _finite(distances)
    th = np.asarray(thresholds, np.float64)
    if d.size == 0:
        return np.full(th.shape, np.nan)
    return (d[None, :] <= th[:, None]).mean(1) * 100.0


def occlusion_accuracy(occlusion, correct, bins=OCCLUSION_BINS) -> dict:
    """Accuracy per occlusion bin.

    occlusion (S,) in [0, 1] (``1 - visib_fract``), correct (S,) bool, bins (E,) edges ->
    {"edges" (E,), "centers" (E-1,), "accuracy" (E-1,) percent (NaN for an empty bin),
    "count" (E-1,)} as lists.  The last bin includes its upper edge.
    """
    occ = np.asarray(occlusion, np.float64).ravel()
    ok = np.asarray(correct, bool).ravel()
    edges = np.asarray(bins, np.float64)
    which = np.clip(np.digitize(occ, edges[1:-1], right=False), 0, len(edges) - 2)
    count = np.bincount(which, minlength=len(edges) - 1)
    hits = np.bincount(which, weights=ok.astype(np.float64), minlength=len(edges) - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        acc = np.where(count > 0, hits / np.maximum(count, 1) * 100.0, np.nan)
    return {"edges": edges.tolist(), "centers": ((edges[1:] + edges[:-1]) / 2).tolist(),
            "accuracy": acc.tolist(), "count": count.astype(int).tolist()}


def _save(fig, path: Path) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    return save_figure(fig, path, dpi=110, bbox_inches="tight")


def plot_accuracy_curves(curves: Mapping[str, Mapping[str, np.ndarray]], path: Path,
                         max_threshold: float = 0.1) -> Path:
    """One panel per metric (e.g. "ADD-S", "ADD(-S)"), one line per label (object, "all").

    curves: {metric: {label: distances (S,) metres}}; the label "all" is drawn bold.
    Accuracy (percent) against the threshold, 0 to ``max_threshold`` metres (axis in cm).
    """
    from matplotlib.figure import Figure

    th = np.linspace(0.0, max_threshold, 201)
    fig = Figure(figsize=(5.0 * len(curves), 4.0))
    for k, (metric, per_label) in enumerate(curves.items()):
        ax = fig.add_subplot(1, len(curves), k + 1)
        for label, d in per_label.items():
            bold = label == "all"
            ax.plot(th * 100.0, accuracy_curve(d, th), lw=2.5 if bold else 1.0,
                    color="k" if bold else None, label=label, alpha=1.0 if bold else 0.8)
        ax.set_xlabel(f"{metric} threshold (cm)")
        ax.set_ylabel("accuracy (%)")
        ax.set_xlim(0, max_threshold * 100.0)
        ax.set_ylim(0, 100)
        ax.grid(alpha=0.3)
        ax.set_title(f"{metric} accuracy-threshold curve")
        if len(per_label) <= 12:
            ax.legend(fontsize=7, loc="lower right")
    return _save(fig, path)


def plot_occlusion(curves: Mapping[str, dict], path: Path) -> Path:
    """Accuracy against occlusion, one line per criterion.

    curves: {criterion label: :func:`occlusion_accuracy` dict}; bins without samples are gaps,
    and each bin's sample count is printed under the first line.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.0, 4.0))
    ax = fig.add_subplot(1, 1, 1)
    for k, (label, c) in enumerate(curves.items()):
        x = np.asarray(c["centers"]) * 100.0
        y = np.asarray(c["accuracy"], np.float64)
        ax.plot(x, y, marker="o", label=label)
        if k == 0:
            for xi, n in zip(x, c["count"]):
                ax.annotate(str(n), (xi, 2), ha="center", fontsize=7, color="0.4")
    ax.set_xlabel("occlusion, 1 - visib_fract (%)")
    ax.set_ylabel("accuracy (%)")
    ax.set_xlim(0, 100)
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("accuracy against occlusion (samples per bin at the bottom)")
    return _save(fig, path)


def plot_ablation(means: Mapping[str, Mapping[str, Mapping[str, float]]], path: Path) -> Path:
    """Grouped bars of ablation results, one panel per condition (e.g. the mask source).

    means: {panel title: {variant label: {metric label: percent}}}; within a panel, one
    group of bars per metric, one bar per variant (in the given order), values on top.
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.5 * len(means), 4.2))
    for k, (title, variants) in enumerate(means.items()):
        ax = fig.add_subplot(1, len(means), k + 1)
        labels = list(variants)
        metrics = list(next(iter(variants.values()))) if variants else []
        width = 0.8 / max(1, len(labels))
        x = np.arange(len(metrics), dtype=np.float64)
        for j, label in enumerate(labels):
            vals = np.array([variants[label].get(m, np.nan) for m in metrics], np.float64)
            bars = ax.bar(x + (j - (len(labels) - 1) / 2) * width, np.nan_to_num(vals),
                          width, label=label)
            for b, v in zip(bars, vals):
                if np.isfinite(v):
                    ax.annotate(f"{v:.0f}", (b.get_x() + b.get_width() / 2, v), ha="center",
                                va="bottom", fontsize=6)
        ax.set_xticks(x)
        ax.set_xticklabels(metrics)
        ax.set_ylim(0, 105)
        ax.set_ylabel("mean over objects (%)")
        ax.grid(axis="y", alpha=0.3)
        ax.set_title(title)
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=3,
                  frameon=False)
    return _save(fig, path)


def plot_training_curves(runs: Mapping[str, Mapping[int, Mapping[str, str]]], columns: list[str],
                         path: Path, mark_epoch: int | None = None) -> Path:
    """One panel per ``log.csv`` column, one line per run, against the epoch.

    runs: {label: :func:`rede.curves.epoch_rows`}; ``mark_epoch``: a dashed vertical line
    (e.g. the epoch a loss term starts in one of the runs).
    """
    from matplotlib.figure import Figure

    from rede.curves import training_curve

    fig = Figure(figsize=(5.0 * len(columns), 3.8))
    for k, column in enumerate(columns):
        ax = fig.add_subplot(1, len(columns), k + 1)
        for label, rows in runs.items():
            e, v = training_curve(rows, column)
            ax.plot(e, v, marker="o", ms=3, label=label)
        if mark_epoch is not None:
            ax.axvline(mark_epoch, color="0.5", ls="--", lw=1)
        ax.set_xlabel("epoch")
        ax.set_title(column)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return _save(fig, path)
