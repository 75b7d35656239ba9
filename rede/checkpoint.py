"""REDE checkpoints: one ``torch.save`` file of plain tensors, lists and dicts.

A checkpoint holds everything inference needs and everything training needs to resume:

- ``model``: the network's ``state_dict``; ``network``: its resolved :class:`NetworkConfig`
  as a plain dict (so the architecture can be rebuilt without the training config);
- ``optimizer``: the optimiser's ``state_dict`` (None for an inference-only file);
- ``config``: the full stage configuration (``rede.core.config.to_dict`` of the training config);
- ``epoch`` (completed epochs), ``step`` (optimiser steps), ``history`` (per-epoch metrics);
- ``objects``: the object table, per obj_id ``model_points (M, 3)``, ``keypoints (K, 3)``,
  ``sym_discrete (S, 4, 4)`` float32 tensors in metres (model frame), ``diameter`` float
  (metres), ``symmetric`` bool and ``sym_continuous`` ``[[axis (3), offset (3) m], ...]``;
- ``extra``: any further plain values;
- ``refiner`` (optional, None when absent): an iterative pose refiner trained on top of the
  network (``rede train-refiner``), ``{"model": its state_dict, "config": its resolved
  :class:`rede.refiner.RefinerConfig` as a plain dict}``; rebuild it with
  :func:`refiner_from_state`.  A checkpoint with a refiner is still a plain estimator
  checkpoint for code that ignores the key.

No pickled class is stored, so :func:`load_checkpoint` reads it with
``torch.load(weights_only=True)``: loading a file cannot run code.  Files are written to a
temporary sibling and renamed, so a crash never leaves a half-written checkpoint behind.
"""
from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import torch

from rede.core.atomic import atomic_path
from rede.core.errors import UserError
from rede.keypoints import ObjectInfo, ObjectTable

FORMAT = "rede-checkpoint"
VERSION = 1
REQUIRED_KEYS = ("format", "version", "model", "network", "config", "objects", "epoch")


class CheckpointError(UserError):
    """A checkpoint file is missing, unreadable or not a REDE checkpoint; names the file."""


# --------------------------------------------------------------------------- object table
def object_table_to_dict(objects: Mapping[int, ObjectInfo]) -> dict[int, dict]:
    """An :class:`ObjectTable` as plain tensors / lists (see the module docstring)."""
    out = {}
    for obj_id in sorted(objects):
        o = objects[obj_id]
        out[int(obj_id)] = {
            "model_points": torch.tensor(np.asarray(o.model_points, np.float32)),
            "keypoints": torch.tensor(np.asarray(o.keypoints, np.float32)),
            "diameter": float(o.diameter),
            "symmetric": bool(o.symmetric),
            "sym_discrete": torch.tensor(np.asarray(o.sym_discrete, np.float32).reshape(-1, 4, 4)),
            "sym_continuous": [[[float(a) for a in axis], [float(v) for v in offset]]
                               for axis, offset in o.sym_continuous],
        }
        if o.surface_points is not None:
            out[int(obj_id)]["surface_points"] = torch.tensor(
                np.asarray(o.surface_points, np.float32))
        if o.surface_colours is not None:
            out[int(obj_id)]["surface_colours"] = torch.tensor(
                np.asarray(o.surface_colours, np.uint8))
    return out


def object_table_from_dict(data: Mapping) -> ObjectTable:
    """Inverse of :func:`object_table_to_dict` (arrays become read-only float32 numpy)."""
    infos = {}
    for obj_id, d in data.items():
        arrays = {k: np.asarray(torch.as_tensor(d[k]).numpy(), np.float32)
                  for k in ("model_points", "keypoints", "sym_discrete")}
        if "surface_colors" in d and "surface_colours" not in d:      # checkpoints before 12-17
            d = {**d, "surface_colours": d["surface_colors"]}
        for k, dtype in (("surface_points", np.float32), ("surface_colours", np.uint8)):
            arrays[k] = (np.asarray(torch.as_tensor(d[k]).numpy(), dtype) if k in d else None)
        for a in arrays.values():
            if a is not None:
                a.flags.writeable = False
        infos[int(obj_id)] = ObjectInfo(
            obj_id=int(obj_id), model_points=arrays["model_points"], keypoints=arrays["keypoints"],
            diameter=float(d["diameter"]), symmetric=bool(d["symmetric"]),
            sym_discrete=arrays["sym_discrete"].reshape(-1, 4, 4),
            sym_continuous=tuple((tuple(axis), tuple(offset))
                                 for axis, offset in d["sym_continuous"]),
            surface_points=arrays["surface_points"], surface_colours=arrays["surface_colours"])
    return ObjectTable(infos)


# --------------------------------------------------------------------------- save / load
def save_checkpoint(path: str | Path, model: torch.nn.Module,
                    optimizer: torch.optim.Optimizer | None, epoch: int, config: dict,
                    objects: Mapping[int, ObjectInfo], extra: dict | None = None, *,
                    step: int = 0, history: list[dict] | None = None,
                    refiner: torch.nn.Module | None = None) -> Path:
    """Write a checkpoint atomically (temporary sibling, then rename); returns ``path``.

    ``model`` must carry its resolved ``NetworkConfig`` as ``model.cfg`` (as ``REDENet``
    does), ``refiner`` (optional) its resolved ``RefinerConfig`` (as ``PoseRefiner`` does);
    ``config`` and ``extra`` must be plain (dicts, lists, str, numbers, bools, None,
    tensors) - anything else makes the file unreadable with ``weights_only=True``, so it is
    rejected here.  ``optimizer`` is whichever optimiser trained the run (the refiner's for
    a ``rede train-refiner`` run, whose network is frozen).
    """
    import dataclasses

    path = Path(path)
    state = {
        "format": FORMAT, "version": VERSION,
        "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "network": _plain(dataclasses.asdict(model.cfg)),
        "optimizer": None if optimizer is None else _to_cpu(optimizer.state_dict()),
        "config": _plain(config), "epoch": int(epoch), "step": int(step),
        "history": _plain(list(history or [])),
        "objects": object_table_to_dict(objects),
        "extra": _plain(dict(extra or {})),
        "refiner": None if refiner is None else {
            "model": {k: v.detach().cpu() for k, v in refiner.state_dict().items()},
            "config": _plain(dataclasses.asdict(refiner.cfg))},
    }
    return _write_state(state, path)


def _write_state(state: dict, path: Path) -> Path:
    """``torch.save`` ``state`` to ``path`` atomically (temporary sibling, fsync, rename)."""
    with atomic_path(path) as tmp, open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` (``torch.load(weights_only=True)``).

    Returns the stored dict (see the module docstring), its ``objects`` entry still plain
    (turn it into an :class:`ObjectTable` with :func:`object_table_from_dict`).  Raises
    :class:`CheckpointError` (one line, naming the file) when the file is missing, truncated,
    corrupted or holds something else.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # truncated zip, random bytes, disallowed pickled class...
        raise CheckpointError(f"cannot read checkpoint {path}: {_first_line(e)}") from None
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a REDE checkpoint")
    missing = [k for k in REQUIRED_KEYS if k not in state]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks {missing}")
    if int(state["version"]) > VERSION:
        raise CheckpointError(f"checkpoint {path} has format version {state['version']}; "
                              f"this code reads up to {VERSION}")
    if not isinstance(state["objects"], dict) or not state["objects"]:
        raise CheckpointError(f"checkpoint {path} holds no object table")
    ref = state.get("refiner")
    if ref is not None and not (isinstance(ref, dict) and isinstance(ref.get("model"), dict)
                                and isinstance(ref.get("config"), dict)):
        raise CheckpointError(f"checkpoint {path} has a malformed refiner entry (want "
                              f"{{'model': state_dict, 'config': dict}})")
    return state


def inference_copy(src: str | Path, dst: str | Path) -> Path:
    """Write ``dst``: the checkpoint ``src`` without what only resuming needs (the
    optimiser state and ``extra["grad_scaler"]``), so a run's ``last.pt`` ships at the size
    of its ``best.pt``.  Weights, object table, configs, epoch, step and history are kept;
    written atomically.  Returns ``dst``."""
    return _write_state(_without_resume_state(load_checkpoint(src)), Path(dst))


def _without_resume_state(state: dict) -> dict:
    """A loaded checkpoint without what only resuming needs: the optimiser state and
    ``extra["grad_scaler"]``."""
    state = dict(state)
    state["optimizer"] = None
    state["extra"] = {k: v for k, v in dict(state.get("extra") or {}).items()
                      if k != "grad_scaler"}
    return state


def ensemble_copy(srcs: list[str | Path], dst: str | Path) -> Path:
    """Write ``dst``: an inference copy (:func:`inference_copy`) of ``srcs[0]`` that also
    carries the weights of ``srcs[1:]`` under ``"ensemble"`` (a list of state dicts), so
    that :meth:`rede.api.PoseEstimator.from_checkpoint` runs them as one
    :class:`rede.network.REDEEnsemble`.  All must share the network configuration and the
    object table (:class:`CheckpointError` naming the one that does not).  Returns ``dst``."""
    if len(srcs) < 2:
        raise CheckpointError(f"an ensemble wants at least 2 checkpoints, got {len(srcs)}")
    states = [load_checkpoint(p) for p in srcs]
    first = states[0]
    for p, st in zip(srcs, states):
        if st.get("ensemble"):
            raise CheckpointError(f"{p} is an ensemble already; give its members instead")
        if st["network"] != first["network"]:
            raise CheckpointError(f"{p}: its network configuration differs from {srcs[0]}'s")
        if sorted(st["objects"]) != sorted(first["objects"]):
            raise CheckpointError(f"{p}: its object table differs from {srcs[0]}'s")
    state = _without_resume_state(first)
    state["ensemble"] = [st["model"] for st in states[1:]]
    return _write_state(state, Path(dst))


def has_refiner(state: Mapping) -> bool:
    """Whether a loaded checkpoint holds a refiner (see the module docstring)."""
    return state.get("refiner") is not None


def refiner_from_state(state: Mapping, path: str | Path = "checkpoint"):
    """The :class:`rede.refiner.PoseRefiner` of a loaded checkpoint (eval mode), or None
    when it has none; :class:`CheckpointError` (naming ``path``) when it does not match
    this code."""
    from rede.core.config import ConfigError, from_dict
    from rede.refiner import PoseRefiner, RefinerConfig, RefinerError

    ref = state.get("refiner")
    if ref is None:
        return None
    try:
        refiner = PoseRefiner(from_dict(RefinerConfig, dict(ref["config"]),
                                        f"{path}: refiner.config"))
        refiner.load_state_dict(ref["model"])
    except (ConfigError, RefinerError, KeyError, TypeError, RuntimeError, ValueError) as e:
        raise CheckpointError(f"the refiner of checkpoint {path} does not match this code: "
                              f"{_first_line(e)}") from None
    return refiner.eval()


# --------------------------------------------------------------------------- helpers
def _first_line(e: Exception) -> str:
    text = str(e).strip().splitlines()
    return (text[0] if text else type(e).__name__)[:300]


def _to_cpu(obj):
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, dict):
        return {k: _to_cpu(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_to_cpu(v) for v in obj)
    return obj


def _plain(obj, where: str = "checkpoint"):
    """Tuples -> lists, numpy scalars/arrays -> Python / tensors, Paths -> str; reject the rest."""
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, np.ndarray):
        return torch.from_numpy(np.ascontiguousarray(obj))
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, dict):
        return {k if isinstance(k, (str, int)) else str(k): _plain(v, f"{where}.{k}")
                for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v, where) for v in obj]
    if obj is None or isinstance(obj, (str, int, float, bool)):
        return obj
    raise TypeError(f"{where}: cannot store a {type(obj).__name__} in a checkpoint "
                    f"(plain values and tensors only)")
