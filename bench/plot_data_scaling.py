"""Plot what each further training split bought the shipped recipe, from the committed logs.

Reads ``doe_validation.txt`` (the output of ``bench/bench_doe_selection.py --max-samples 1000
--drop`` on the 1000 validation samples) of the runs in ``checkpoints/ycb_light/`` that ended
a schedule on 1, 2, ... 7 training splits, and plots their validation ADD(-S) AUC (one SVD,
the paper's minimal DOE bank, the oracle pick of the bank) and rotation median against the
number of splits (52-59k object samples each; docs/learning.md, "Six times the training
scenes" and "Seven times the training scenes").  Each point is also one more schedule, from
the point before it (the first: the fourth schedule on the first split; 14 epochs from 3e-4
each, the seventh 10 epochs from 2e-4, not shipped), so data and training length grow
together.

    python bench/plot_data_scaling.py [--out docs/figures/data_scaling.png]
"""
from __future__ import annotations

import argparse
import io
import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
# the run that ended the last schedule on N training splits (the fourth schedule: 1 split)
RUNS = {1: "longer_3_run", 2: "train2_run", 3: "train3_run", 4: "train4_run",
        5: "train5_run", 6: "train6_run", 7: "train7_run"}
ROWS = {"one SVD": "one SVD", "DOE, minimal bank": "DOE, minimal bank",
        "oracle pick": "oracle pick"}


def read_validation(path: Path) -> dict[str, tuple[float, float]]:
    """{row label: (ADD(-S) AUC, rotation median deg)} of one ``doe_validation.txt``."""
    out = {}
    for line in path.read_text().splitlines():
        for label, prefix in ROWS.items():
            if line.startswith(prefix):
                nums = re.findall(r"-?\d+\.\d+", line[len(prefix):])
                if len(nums) < 5:
                    raise ValueError(f"{path}: cannot read the row {line!r}")
                # ADD-S AUC, ADD(-S) AUC, <0.1d, rot med, ms/obj: the last five numbers
                _, adds, _, rot, _ = (float(v) for v in nums[-5:])
                out[label] = (adds, rot)
    missing = set(ROWS) - set(out)
    if missing:
        raise ValueError(f"{path}: no row for {sorted(missing)}")
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs-dir", type=Path, default=REPO / "checkpoints/ycb_light",
                   help="folder holding the run folders")
    p.add_argument("--out", type=Path, default=REPO / "docs/figures/data_scaling.png")
    args = p.parse_args(argv)

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from rede.core.atomic import atomic_write_bytes

    splits = sorted(RUNS)
    vals = [read_validation(args.runs_dir / RUNS[n] / "doe_validation.txt") for n in splits]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(9, 3.6))
    for label, style in (("oracle pick", ":"), ("DOE, minimal bank", "-o"), ("one SVD", "--s")):
        ax.plot(splits, [v[label][0] for v in vals], style, label=label)
        bx.plot(splits, [v[label][1] for v in vals], style, label=label)
    ax.set_ylabel("validation ADD(-S) AUC")
    bx.set_ylabel("validation rotation median, deg")
    for a in (ax, bx):
        a.set_xlabel("training splits (52-59k samples each)")
        a.set_xticks(splits)
        a.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.suptitle("network + DOE alone, 1000 validation samples, GT masks", fontsize=9)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(args.out, buf.getvalue())
    for n, v in zip(splits, vals):
        print(f"{n} splits: " + ", ".join(f"{k} {a:.2f} / {r:.1f} deg" for k, (a, r) in v.items()))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
