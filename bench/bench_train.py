"""Training throughput: samples per second of ``rede train``'s loop, today's code against the
code of an earlier revision.

    python bench/bench_train.py --data data/ycb_sim --baseline-rev bdd0e00 [--steps 200]
        [--rounds 3] [--pose-loss] [--arms NAME ...] [--json FILE]

    # a change against the revision before it, both in one arm's configuration:
    python bench/bench_train.py --data data/ycb_sim --baseline-rev HEAD~1 \
        --baseline-args "--num-workers 0 --threads 2 --amp" --arms "crop cache + bf16"

Each arm is one ``rede train`` run of ``--steps`` steps (one epoch, no validation, the
recipe ``configs/ycb_sim/train.yaml``) in its own process, and its rate is the steps times
the run's batch (its ``config.yaml``) over the epoch's ``seconds`` in ``log.csv``: the
training loop alone, the same clock for every arm, without the imports, the data set's
index and the crop cache's check that a run pays once.  The arms, each in its best
configuration on 2 cores (measured: docs/learning.md, "Training throughput against the code
the target was set on"):

- ``baseline``: with ``--baseline-rev REV``, the code at git revision ``REV`` (checked out
  in a temporary worktree) with *its own* recipe: how training ran before;
- ``decoding frames``: today's code without the crop cache (``crop_cache: false``), one
  data-loader worker and one torch thread;
- ``crop cache``: the recipe as it is (the crop cache, no worker, two torch threads);
- ``crop cache + bf16``: the same with the network under bf16 autocast (``--amp``);
- ``2 processes`` (and ``+ bf16``): the crop cache data-parallel, ``torchrun
  --nproc_per_node=2`` with one torch thread each (the same batch of 16, 8 per process).

The arms run interleaved, ``--rounds`` times, so that a slow minute of the machine does not
fall on one arm only; the median of each arm's rounds is reported, with its ratio to the
baseline and the median of its per-round ratios (each round's rate over the baseline's in
the same round; target: at least 3x).  ``--pose-loss`` times the DOE pose loss from the first step,
and adds each crop-cache arm again with the pose loss's residuals read from distance fields
(``distance_field: 64``) instead of k-d-tree queries.
"""
from __future__ import annotations

import argparse
import csv
import json
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RECIPE = Path("configs/ycb_sim/train.yaml")

#: (name, processes, extra ``rede train`` arguments) of today's arms.
ARMS = (
    ("decoding frames", 1, ["--set", "crop_cache=false", "--num-workers", "1", "--threads", "1"]),
    ("crop cache", 1, ["--num-workers", "0", "--threads", "2"]),
    ("crop cache + bf16", 1, ["--num-workers", "0", "--threads", "2", "--amp"]),
    ("2 processes", 2, ["--num-workers", "0", "--threads", "1"]),
    ("2 processes + bf16", 2, ["--num-workers", "0", "--threads", "1", "--amp"]),
)


def epoch_rate(run: Path) -> float:
    """Samples per second of the first epoch of a ``rede train`` run folder: its log.csv's
    steps and seconds, and the batch size of its own config.yaml (a revision's recipe may
    have another)."""
    import yaml

    with open(run / "log.csv", newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["kind"] == "epoch"]
    if not rows:
        raise RuntimeError(f"{run / 'log.csv'}: no epoch row (did the run finish?)")
    batch_size = int(yaml.safe_load((run / "config.yaml").read_text())["batch_size"])
    return int(rows[0]["step"]) * batch_size / float(rows[0]["seconds"])


def per_round_ratios(rates: list[float], ref: list[float]) -> list[float]:
    """Each round's rate over the reference arm's rate in the same round: the arms of one
    round run minutes apart, so this pairs away the machine's slow and fast spells."""
    return [x / r for x, r in zip(rates, ref)]


def run_arm(code: Path, config: Path, data: Path, split: str, steps: int, processes: int,
            extra: list[str], out: Path, pose_loss: bool) -> float:
    """One timed ``rede train`` run of the package at ``code`` (``processes > 1``: under
    torchrun) -> samples/s."""
    launch = [sys.executable, "-m", "torch.distributed.run", "--standalone",
              f"--nproc_per_node={processes}", "-m"] if processes > 1 else [sys.executable, "-m"]
    cmd = [*launch, "rede.cli", "train", "--data", str(data), "--split", split,
           "--out", str(out), "--config", str(config), "--epochs", "1",
           "--max-steps-per-epoch", str(steps), "--val-fraction", "0", "--quiet", *extra]
    if pose_loss:                 # (a flag older revisions have too)
        cmd += ["--pose-loss-start-epoch", "0"]
    env = {**os.environ, "PYTHONPATH": str(code)}
    res = subprocess.run(cmd, cwd=code, env=env, capture_output=True, text=True)
    if res.returncode:
        raise RuntimeError(f"{' '.join(cmd)} failed ({res.returncode}):\n{res.stderr[-2000:]}")
    return epoch_rate(out)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, help="BOP data set (rede datagen)")
    p.add_argument("--split", default="train")
    p.add_argument("--steps", type=int, default=200, help="steps per arm (of the recipe's batch, 16)")
    p.add_argument("--rounds", type=int, default=3, help="interleaved repetitions of the arms")
    p.add_argument("--baseline-rev", help="git revision whose training loop is the baseline "
                                          "(bdd0e00: the code when the throughput target was set)")
    p.add_argument("--baseline-args", default="--threads 1", metavar="ARGS",
                   help="the baseline's extra rede train arguments, one string (default "
                        "'--threads 1', bdd0e00's recipe); an A/B of a change against the "
                        "revision before it passes the arm's own, e.g. '--num-workers 0 "
                        "--threads 2 --amp' with --arms 'crop cache + bf16'")
    p.add_argument("--pose-loss", action="store_true", help="time the pose loss too")
    p.add_argument("--json", type=Path, help="write the rates of every round here")
    p.add_argument("--arms", nargs="+", metavar="NAME",
                   help="time only today's arms named exactly so (the baseline always runs)")
    a = p.parse_args(argv)
    if a.steps < 1 or a.rounds < 1:
        p.error("--steps and --rounds must be >= 1")
    data = a.data.resolve()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        arms = [(name, REPO, n, extra) for name, n, extra in ARMS]
        if a.pose_loss:               # the pose loss's DOE residuals from distance fields
            fields = ["--set", "distance_field=64"]
            arms += [(f"{name} + fields", REPO, n, extra + fields) for name, n, extra in ARMS
                     if name != "decoding frames"]
        if a.arms:
            unknown = set(a.arms) - {name for name, _, _, _ in arms}
            if unknown:
                p.error(f"--arms: no arm named {sorted(unknown)}; the arms: "
                        f"{[name for name, _, _, _ in arms]}")
            arms = [arm for arm in arms if arm[0] in a.arms]
        if a.baseline_rev:
            tree = tmp / "baseline"       # (prune: the worktrees of killed benches)
            subprocess.run(["git", "-C", str(REPO), "worktree", "prune"], check=True)
            subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", "-q",
                            str(tree), a.baseline_rev], check=True)
            arms.insert(0, (f"baseline ({a.baseline_rev})", tree, 1,
                            shlex.split(a.baseline_args)))
        try:
            rates: dict[str, list[float]] = {name: [] for name, _, _, _ in arms}
            for r in range(a.rounds):
                for k, (name, code, n, extra) in enumerate(arms):
                    rate = run_arm(code, code / RECIPE, data, a.split, a.steps, n, extra,
                                   tmp / f"run_{r}_{k}", a.pose_loss)
                    rates[name].append(rate)
                    print(f"round {r + 1}/{a.rounds} {name:30s}: {rate:6.1f} samples/s",
                          flush=True)
        finally:
            if a.baseline_rev:
                subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force",
                                str(tmp / "baseline")], check=False)
    names = [name for name, _, _, _ in arms]
    ref_name = "decoding frames" if "decoding frames" in names and not a.baseline_rev \
        else names[0]
    ref = statistics.median(rates[ref_name])
    print(f"\nmedian of {a.rounds} rounds, {a.steps} steps, the loop alone; the ratio of "
          f"medians, and the median of the per-round ratios (an arm against {ref_name} of "
          f"the same round, a minute apart):")
    for name, _, n, extra in arms:
        med = statistics.median(rates[name])
        paired = statistics.median(per_round_ratios(rates[name], rates[ref_name]))
        print(f"{name:30s}: {med:6.1f} samples/s  {med / ref:4.2f}x {ref_name}, per round "
              f"{paired:4.2f}x  (rounds: {', '.join(f'{x:.1f}' for x in rates[name])}; "
              f"{n} process(es), {' '.join(extra)})")
    if a.json:
        from rede.core.atomic import atomic_write_text

        atomic_write_text(a.json, json.dumps({
            "steps": a.steps, "rounds": a.rounds, "baseline_rev": a.baseline_rev,
            "pose_loss": a.pose_loss, "reference": ref_name, "rates": rates}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
