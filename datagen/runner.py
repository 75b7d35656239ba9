"""Run ``rede datagen``: prepare the data set folder, then make the missing scenes on a backend.

Backends run the same unit of work, :func:`datagen.generate.generate_scene_folder`:
- ``local``: in this process for one worker, else a process pool started with ``spawn`` (so that
  pyrender / EGL are imported inside each worker, never inherited through ``fork``);
- ``ray``: one Ray task per scene, on the cluster ``ray.init()`` finds (or a local one).

With several workers the scenes are handed out largest first (by :func:`~datagen.generate.scene_size`),
so that the workers finish at about the same time; the output does not depend on the order.

One run at a time per output folder: ``OUT/.datagen.lock`` names the PID that holds it, and
a second ``rede datagen`` on a folder a live run holds is refused.  Pool workers die with the
run (``PR_SET_PDEATHSIG``, and a parent check before each scene), so a run killed with
SIGKILL stops writing; ``--resume`` then completes it.
"""
from __future__ import annotations

import json
import os
import time
import uuid
from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context
from pathlib import Path

from datagen.generate import DatagenConfig, generate_scene_folder, scene_size
from datagen.models import write_models
from rede.core import bop
from rede.core.config import to_dict
from rede.core.errors import UserError
from rede.core.logs import progress_bar
from sim.scene.objects import load_objects, select_objects

# Fields that may differ between a run and its --resume without changing the data.
_RUN_ONLY = {"workers", "backend", "resume", "overwrite", "scenes", "first_scene"}


class DatagenError(UserError):
    pass


def _check_writable(root: Path) -> None:
    try:
        root.mkdir(parents=True, exist_ok=True)
        probe = root / f".write-test-{uuid.uuid4().hex[:8]}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise DatagenError(f"output folder {root} is not writable: {e.strerror or e}") from None


def prepare_output(cfg: DatagenConfig, objects) -> list[int]:
    """Write camera.json, the models and the run's config; return the scene ids still to make."""
    if cfg.out is None:
        raise DatagenError("--out is required")
    root = Path(cfg.out)
    _check_writable(root)
    split_dir = root / cfg.split
    record_path = root / f"datagen_{cfg.split}.json"
    record = {k: v for k, v in to_dict(cfg).items() if k not in _RUN_ONLY and k != "out"}
    wanted = list(range(cfg.first_scene, cfg.first_scene + cfg.scenes))
    existing = bop.list_scenes(root, cfg.split) if split_dir.is_dir() else []
    if existing and not (cfg.resume or cfg.overwrite):
        raise DatagenError(f"{split_dir} already holds {len(existing)} scenes; "
                           f"use --resume to complete it or --overwrite to replace it")
    if cfg.resume and record_path.is_file():
        old = bop.load_json(record_path, int_keys=False)
        # settings added since that run was made count with their defaults
        defaults = to_dict(DatagenConfig())
        old = {**{k: defaults[k] for k in record if k not in old and k in defaults}, **old}
        diff = sorted(k for k in set(old) | set(record) if old.get(k) != record.get(k))
        if diff:
            raise DatagenError(f"--resume with settings that differ from the run that made "
                               f"{split_dir}: {', '.join(diff)} (see {record_path})")
    if cfg.overwrite and split_dir.is_dir():
        import shutil
        shutil.rmtree(split_dir)
        existing = []
    split_dir.mkdir(parents=True, exist_ok=True)
    bop.remove_partial_scenes(root, cfg.split)
    intr = cfg.intrinsics()
    bop.save_json(root / "camera.json", bop.camera_json(intr.K, intr.width, intr.height))
    if not (root / "models" / "models_info.json").is_file() or cfg.overwrite or not cfg.resume:
        write_models(root, objects, cfg.model_frame)
    bop.save_json(record_path, record)
    done = set(existing) if cfg.resume else set()
    return [i for i in wanted if i not in done]


def resolve_objects(cfg: DatagenConfig):
    objects = load_objects(cfg.objects, units=cfg.units)
    if cfg.select:
        objects = select_objects(objects, cfg.select)
    return objects


LOCK_NAME = ".datagen.lock"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def acquire_lock(root: Path) -> Path:
    """Claim ``root`` for this run: ``root/.datagen.lock`` holding this PID and host, made
    atomically.  A lock of a live ``rede datagen`` on this host is refused with one line
    naming its PID; a stale one (its process gone) is taken over."""
    import socket
    root.mkdir(parents=True, exist_ok=True)
    path = root / LOCK_NAME
    me = {"pid": os.getpid(), "host": socket.gethostname()}
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                held = json.loads(path.read_text() or "{}")
            except (OSError, ValueError):
                held = {}
            pid, host = int(held.get("pid", -1)), held.get("host")
            if pid > 0 and (host not in (None, me["host"]) or _pid_alive(pid)):
                where = "" if host in (None, me["host"]) else f" on {host}"
                raise DatagenError(f"{root} is being written by another rede datagen (PID "
                                   f"{pid}{where}, {path}); wait for it, or stop it") from None
            path.unlink(missing_ok=True)          # stale: its process is gone
            continue
        with os.fdopen(fd, "w") as f:
            json.dump(me, f)
        return path
    raise DatagenError(f"cannot take the lock {path}")


def release_lock(path: Path) -> None:
    try:
        if json.loads(path.read_text()).get("pid") == os.getpid():
            path.unlink()
    except (OSError, ValueError):
        pass


def _die_with_parent(parent: int) -> None:
    """Pool initializer: this worker gets SIGTERM when its parent dies (Linux prctl
    PR_SET_PDEATHSIG); :func:`_work` also checks the parent before each scene."""
    import signal
    try:
        import ctypes
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(1, int(signal.SIGTERM), 0, 0, 0)            # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass                                   # not Linux: the per-scene check remains
    if os.getppid() != parent:                 # the parent died before the prctl
        os._exit(1)
    os.environ["REDE_DATAGEN_PARENT"] = str(parent)


def _work(objects, cfg, scene_id, parallel: bool = False):  # top-level: pools pickle it
    parent = os.environ.get("REDE_DATAGEN_PARENT")
    if parent is not None and os.getppid() != int(parent):
        os._exit(1)                            # orphaned: never write into the folder
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if parallel:  # one llvmpipe render thread per worker: the workers already fill the cores
        os.environ.setdefault("LP_NUM_THREADS", "1")
        import cv2
        cv2.setNumThreads(1)   # nor OpenCV's pool (depth noise): it would only contend
    return generate_scene_folder(objects, cfg, scene_id)


def run_datagen(cfg: DatagenConfig, progress: bool = True) -> dict:
    """Generate the missing scenes of ``cfg``; returns a summary with frames/s."""
    from sim.scene.system_check import check_egl

    check_egl()
    objects = resolve_objects(cfg)
    if cfg.out is None:
        raise DatagenError("--out is required")
    lock = acquire_lock(Path(cfg.out))
    try:
        return _run_locked(cfg, objects, progress)
    finally:
        release_lock(lock)


def _run_locked(cfg: DatagenConfig, objects, progress: bool) -> dict:
    todo = prepare_output(cfg, objects)
    if cfg.workers > 1:  # largest scenes first: the last ones to finish are then the shortest
        todo = sorted(todo, key=lambda i: -scene_size(objects, cfg, i))
    t0 = time.perf_counter()
    bar = progress_bar(total=len(todo) * cfg.views, unit="frame", enabled=progress,
               desc=f"datagen {cfg.split}", dynamic_ncols=True)
    results = []

    def done(res):
        results.append(res)
        bar.update(res["frames"])
        bar.set_postfix(fps=f"{bar.n / max(time.perf_counter() - t0, 1e-9):.2f}")

    try:
        if not todo:
            pass
        elif cfg.backend == "ray":
            _run_ray(objects, cfg, todo, done)
        elif cfg.workers == 1:
            for i in todo:
                done(_work(objects, cfg, i))
        else:
            with ProcessPoolExecutor(max_workers=min(cfg.workers, len(todo)),
                                     mp_context=get_context("spawn"),
                                     initializer=_die_with_parent,
                                     initargs=(os.getpid(),)) as pool:
                futures = [pool.submit(_work, objects, cfg, i, True) for i in todo]
                for fut in as_completed(futures):
                    done(fut.result())
    finally:
        bar.close()
    wall = time.perf_counter() - t0
    frames = sum(r["frames"] for r in results)
    summary = {"out": str(cfg.out), "split": cfg.split, "scenes_made": len(results),
               "scenes_skipped": cfg.scenes - len(todo), "frames": frames, "seconds": wall,
               "frames_per_s": frames / wall if wall > 0 else 0.0,
               **{k: sum(r[k] for r in results) for k in ("physics_s", "render_s", "noise_s", "write_s")}}
    return summary


def _run_ray(objects, cfg, todo, done) -> None:
    try:
        import ray
    except ImportError:
        raise DatagenError("--backend ray needs Ray: pip install 'rede-sim[ray]'") from None
    if not ray.is_initialized():
        ray.init(num_cpus=cfg.workers, include_dashboard=False, log_to_driver=False)
    task = ray.remote(num_cpus=1)(_work)
    objects_ref, cfg_ref = ray.put(objects), ray.put(cfg)
    pending = [task.remote(objects_ref, cfg_ref, i, True) for i in todo]
    while pending:
        ready, pending = ray.wait(pending, num_returns=1)
        for r in ready:
            done(ray.get(r))


def format_summary(s: dict) -> str:
    return (f"wrote {s['scenes_made']} scenes ({s['frames']} frames) to {s['out']}/{s['split']} "
            f"in {s['seconds']:.1f} s: {s['frames_per_s']:.2f} frames/s"
            + (f"; kept {s['scenes_skipped']} complete scenes" if s["scenes_skipped"] else ""))


def summary_json(s: dict) -> str:
    return json.dumps(s, indent=1)
