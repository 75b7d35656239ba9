"""``rede ensemble``: pack trained checkpoints into one ensemble checkpoint.

The first checkpoint's file (without its optimiser state) carries the others' weights too
(:func:`rede.checkpoint.ensemble_copy`); :meth:`rede.api.PoseEstimator.from_checkpoint` runs
them as one :class:`rede.network.REDEEnsemble`, whose DOE bank pools every member's fits.

    rede ensemble --ckpt runs/a/last.pt --ckpt runs/b/last.pt --out checkpoints/x/model.pt
"""
from __future__ import annotations

import argparse
import logging
from pathlib import Path

log = logging.getLogger(__name__)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ckpt", action="append", required=True, type=Path,
                   help="a member checkpoint (give two or more; the first's configs, "
                        "object table and history are kept)")
    p.add_argument("--out", required=True, type=Path, help="the ensemble checkpoint to write")


def run(args: argparse.Namespace) -> int:
    from rede.checkpoint import ensemble_copy

    out = ensemble_copy(args.ckpt, args.out)
    log.info("wrote %s: an ensemble of %d networks (%.1f MB)", out, len(args.ckpt),
             out.stat().st_size / 1e6)
    return 0
