"""The end-to-end demo: synthetic clutter -> REDE poses -> grasping, in one report folder.

    python demos/demo.py --out out/demo                          # built-in objects, no download
    python demos/demo.py --out out/demo --objects ../shared/ycb  # YCB objects, shipped model
    python demos/demo.py --out out/tiny --tiny                   # a minute-long smoke run

Objects: ``--objects`` (a YCB folder, a mesh folder or ``procedural``), else ``$REDE_YCB_DIR``,
else the ``rede assets fetch-ycb`` download when there is one, else the procedural set.
Model: ``--ckpt``, else for YCB objects the shipped ``checkpoints/ycb_light/model.pt``, else a
small light model trained here within ``--train-minutes`` on a generated training split
(cached in ``OUT/model/``: a rerun with the same settings reuses it).

Stages (progress printed throughout):
1. generate a small cluttered test set (``OUT/data``, BOP format);
2. load or train the model;
3. evaluate it (:func:`rede.evaluate.evaluate`): the per-object table, accuracy and
   occlusion plots;
4. pose overlays on a few test frames: model silhouettes under the true (green) and the
   estimated (red) pose (:mod:`rede.overlay`);
5. closed-loop clutter-removal episodes in ``rede/PickClutter-v0`` with the oracle's and with
   REDE's poses, the same piles for both (:mod:`sim.grasp.runner`), and a GIF of one episode;
6. ``OUT/report/report.html``: settings, timing per stage, the table, the plots, the
   overlays, the grasp results and the GIF (with ``summary.json``, ``eval.json`` and
   ``grasp.json`` beside it).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import os
import shutil
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:      # run as a script from a checkout without `pip install -e`
    sys.path.insert(0, str(REPO))

from rede.core.config import (  # noqa: E402
    ConfigError,
    add_config_arguments,
    apply_command_line,
    from_dict,
    load_yaml,
    to_dict,
)
from sim.grasp.grasps import GraspConfig  # noqa: E402

SHIPPED_YCB_MODEL = REPO / "checkpoints" / "ycb_light" / "model.pt"
TRAIN_RECIPE = REPO / "configs" / "ycb_sim" / "train.yaml"   # the shipped model's recipe
POSE_SOURCES = ("oracle", "rede")
N_STAGES = 6
MAX_GIF_FRAMES = 150


@dataclass
class DemoConfig:
    """Everything the demo does; ``--tiny`` sets :data:`TINY` before the command line."""
    out: Path = field(default=Path("out/demo"), metadata={"help": "output folder"})
    objects: Optional[str] = field(default=None, metadata={
        "help": "objects: a YCB folder, a mesh folder or 'procedural' (default: $REDE_YCB_DIR, "
                "else the fetch-ycb download, else procedural)"})
    ckpt: Optional[Path] = field(default=None, metadata={
        "help": "REDE checkpoint (default: the shipped YCB model for YCB objects, else train "
                "a small one)"})
    scenes: int = field(default=6, metadata={"help": "test scenes"})
    views: int = field(default=3, metadata={"help": "camera views per test scene"})
    width: int = field(default=640, metadata={"help": "test and training image width"})
    height: int = field(default=480, metadata={"help": "test and training image height"})
    train_minutes: float = field(default=7.0, metadata={
        "help": "training time budget, minutes (the optimisation; data generation aside)"})
    train_steps: Optional[int] = field(default=None, metadata={
        "help": "train exactly this many steps instead of filling --train-minutes"})
    train_scenes: int = field(default=160, metadata={"help": "training scenes to generate"})
    train_views: int = field(default=4, metadata={"help": "views per training scene"})
    batch_size: int = field(default=16, metadata={"help": "training batch size"})
    pose_loss: bool = field(default=False, metadata={
        "help": "train the last quarter of the epochs with REDE's DOE pose loss too (a step "
                "costs twice as much; at the demo's budget the offset loss alone, with the "
                "steps that saves, reaches lower rotation errors: docs/learning.md)"})
    crop_size: int = field(default=64, metadata={"help": "colour crop side of the model, px"})
    num_points: int = field(default=128, metadata={"help": "points per object of the model"})
    overlays: int = field(default=4, metadata={"help": "test frames drawn with pose overlays"})
    episodes: int = field(default=3, metadata={"help": "grasp episodes per pose source"})
    objects_per_episode: int = field(default=4, metadata={"help": "objects per grasp pile"})
    grasp_icp: bool = field(default=True, metadata={
        "help": "REDE poses for grasping finish with ICP on the observed depth (rede grasp --icp)"})
    grasp_multi_start: bool = field(default=True, metadata={
        "help": "REDE poses for grasping finish with multi-start ICP and pose verification "
                "(rede grasp --multi-start; replaces the plain ICP)"})
    grasp_objects: Optional[list[str]] = field(default=None, metadata={
        "help": "objects (names or ids) of the grasp piles (default: all of the model's)"})
    workers: int = field(default=2, metadata={"help": "data generation processes"})
    threads: Optional[int] = field(default=None, metadata={"help": "torch CPU threads"})
    device: str = field(default="auto", metadata={"help": "cpu, cuda or auto"})
    seed: int = field(default=0, metadata={"help": "seed of the test set and the episodes"})
    grasp: GraspConfig = field(default_factory=GraspConfig)

    def __post_init__(self):
        self.out = Path(self.out)
        for name in ("scenes", "views", "train_scenes", "train_views", "batch_size", "episodes",
                     "objects_per_episode", "workers", "overlays"):
            if getattr(self, name) < 1:
                raise ConfigError(f"--{name.replace('_', '-')} must be >= 1, got "
                                  f"{getattr(self, name)}")
        if self.train_steps is not None and self.train_steps < 1:
            raise ConfigError(f"--train-steps must be >= 1, got {self.train_steps}")
        if self.train_steps is None and not self.train_minutes > 0:
            raise ConfigError(f"--train-minutes must be > 0 (or give --train-steps), got "
                              f"{self.train_minutes}")
        if self.grasp_objects is not None:
            self.grasp_objects = [str(n) for n in self.grasp_objects]


#: ``--tiny``: a smoke run of every stage in about a minute (the settings of tests/demos/test_demo.py).
TINY = {"scenes": 1, "views": 2, "width": 320, "height": 240, "train_scenes": 2,
        "train_views": 2, "train_steps": 4, "batch_size": 4, "overlays": 2, "episodes": 1,
        "objects_per_episode": 2, "workers": 1,
        "grasp": {"n_candidates": 300, "max_simulated": 8, "trials": 2}}


def build_demo_config(args: argparse.Namespace) -> DemoConfig:
    """Defaults < ``--tiny`` < YAML (``--config``) < command line."""
    data: dict = json.loads(json.dumps(TINY)) if args.tiny else {}
    if args.config is not None:
        data.update(load_yaml(args.config))
    data = apply_command_line(data, args, DemoConfig)
    return from_dict(DemoConfig, data, str(args.config or "options"))


# ----------------------------------------------------------------------- progress

class Stages:
    """Numbered stage headers and the wall time of each stage."""

    def __init__(self, total: int):
        self.total, self.count, self.seconds = total, 0, {}

    @contextlib.contextmanager
    def __call__(self, title: str):
        self.count += 1
        print(f"\n[{self.count}/{self.total}] {title}", flush=True)
        t0 = time.perf_counter()
        yield
        self.seconds[title] = time.perf_counter() - t0
        print(f"    ({title}: {self.seconds[title]:.1f} s)", flush=True)


# ----------------------------------------------------------------------- objects and model

@dataclass
class ObjectChoice:
    source: str         # what sim.scene.objects.load_objects takes
    kind: str           # "ycb", "meshes" or "procedural"
    why: str


def choose_objects(objects: str | None, environ=os.environ) -> ObjectChoice:
    """The object set: ``objects``, else ``$REDE_YCB_DIR``, else the fetch-ycb download
    (``<cache>/ycb``) when it holds models, else the procedural set."""
    from rede.core.ycb import is_ycb_layout
    from sim.scene.objects import ObjectSetError, default_cache_dir

    why = "--objects"
    if objects is None and environ.get("REDE_YCB_DIR"):
        objects, why = environ["REDE_YCB_DIR"], "$REDE_YCB_DIR"
    if objects is None:
        download = default_cache_dir() / "ycb"
        if (download / "objects.json").is_file():
            objects, why = str(download), "the fetch-ycb download"
        else:
            objects, why = "procedural", "no YCB folder given or downloaded"
    if objects == "procedural":
        return ObjectChoice("procedural", "procedural", why)
    folder = Path(objects).expanduser()
    if objects == "ycb" and not folder.is_dir():
        folder = default_cache_dir() / "ycb"
    if not folder.is_dir():
        raise ObjectSetError(f"object folder not found: {folder} (from {why})")
    return ObjectChoice(str(folder), "ycb" if is_ycb_layout(folder) else "meshes", why)


def choose_model(ckpt: Path | None, kind: str, shipped: Path = SHIPPED_YCB_MODEL
                 ) -> tuple[Path | None, str]:
    """-> (checkpoint, where it comes from); (None, why) when the demo must train one."""
    if ckpt is not None:
        if not Path(ckpt).is_file():
            raise ConfigError(f"checkpoint not found: {ckpt}")
        return Path(ckpt), "--ckpt"
    if kind == "ycb":
        if shipped.is_file():
            return shipped, "the shipped YCB model"
        return None, (f"no shipped YCB model at {shipped} (build it with "
                      f"demos/build_ycb_model.py): training a small one instead")
    return None, f"no shipped model for {kind} objects: training a small one"


def checkpoint_obj_ids(ckpt: Path) -> list[int]:
    from rede.checkpoint import load_checkpoint, object_table_from_dict
    return list(object_table_from_dict(load_checkpoint(ckpt)["objects"]).obj_ids)


def generate(objects: str, root: Path, split: str, scenes: int, views: int, seed: int,
             cfg: DemoConfig, select: list[str] | None = None) -> dict:
    """One BOP split under ``root`` (replacing an earlier one) -> datagen's summary."""
    from datagen.generate import DatagenConfig
    from datagen.runner import format_summary, run_datagen

    dg = DatagenConfig(objects=objects, select=select, out=root, split=split, scenes=scenes,
                       views=views, seed=seed, workers=cfg.workers, overwrite=True,
                       width=cfg.width, height=cfg.height)
    summary = run_datagen(dg)
    print("    " + format_summary(summary), flush=True)
    return summary


# ----------------------------------------------------------------------- training

#: Fraction of the demo's epochs trained with the DOE pose loss (the last ones) under
#: ``--pose-loss``, as in the shipped YCB recipe: a step with it costs twice as much.
POSE_FRACTION = 0.25


def plan_training(total_steps: int, steps_per_epoch: int = 40, max_epochs: int = 25,
                  pose_loss: bool = True) -> tuple[int, int, int | None]:
    """Split ``total_steps`` into (epochs, steps per epoch, first epoch of the pose loss):
    at most ``max_epochs`` epochs of about ``steps_per_epoch`` steps, the DOE pose loss on
    for the last :data:`POSE_FRACTION` of the epochs (at least the last one), or never
    (``None``) without ``pose_loss``."""
    epochs = max(1, min(max_epochs, round(total_steps / steps_per_epoch)))
    if total_steps >= 2:
        epochs = max(2, epochs)
    per_epoch = max(1, total_steps // epochs)
    if not pose_loss:
        return epochs, per_epoch, None
    if epochs == 1:
        return epochs, per_epoch, 0
    return epochs, per_epoch, min(epochs - 1, max(1, round((1 - POSE_FRACTION) * epochs)))


def steps_in_budget(seconds: float, seconds_per_pose_step: float,
                    offset_cost: float = 0.5, pose_fraction: float = POSE_FRACTION) -> int:
    """Training steps that fit in ``seconds`` when a step with the pose loss takes
    ``seconds_per_pose_step`` and an offset-only step ``offset_cost`` of that."""
    mean = seconds_per_pose_step * (pose_fraction + (1 - pose_fraction) * offset_cost)
    return max(1, int(seconds / max(mean, 1e-6)))


class _OutOfTime(Exception):
    pass


def train_config(cfg: DemoConfig, device: str, epochs: int, steps: int,
                 pose_start: int | None):
    """The small model's TrainConfig: the shipped model's recipe on smaller crops, with the
    pose loss from epoch ``pose_start`` (0-based) or, for ``None``, the offset loss only."""
    from rede.core.config import build_config
    from rede.train import TrainConfig

    base = build_config(TrainConfig, None, TRAIN_RECIPE)
    return dataclasses.replace(
        base, epochs=epochs, max_steps_per_epoch=steps,
        pose_loss_start_epoch=0 if pose_start is None else pose_start,
        loss=dataclasses.replace(base.loss, use_pose_loss=pose_start is not None),
        batch_size=cfg.batch_size, num_workers=0, val_fraction=0.0, seed=cfg.seed,
        device=device, log_every=max(1, min(10, steps)),
        data=dataclasses.replace(base.data, crop_size=cfg.crop_size, num_points=cfg.num_points))


def train_small_model(cfg: DemoConfig, objects: ObjectChoice, model_dir: Path,
                      device: str) -> tuple[Path, dict]:
    """Train (or reuse) the demo's model in ``model_dir`` -> (model.pt, its record)."""
    from rede.train import train

    key = {"objects": objects.source, "train_scenes": cfg.train_scenes,
           "train_views": cfg.train_views, "width": cfg.width, "height": cfg.height,
           "seed": cfg.seed, "batch_size": cfg.batch_size, "crop_size": cfg.crop_size,
           "num_points": cfg.num_points, "train_minutes": cfg.train_minutes,
           "pose_loss": cfg.pose_loss,
           "train_steps": cfg.train_steps}
    model, record_path = model_dir / "model.pt", model_dir / "model.json"
    if model.is_file() and record_path.is_file():
        record = json.loads(record_path.read_text())
        if record.get("key") == key:
            print(f"    reusing the model trained by an earlier run: {model} "
                  f"({record['steps']} steps; delete {model_dir} to retrain)")
            return model, {**record, "reused": True}
    data, run = model_dir / "data", model_dir / "run"
    print(f"    training split: {cfg.train_scenes} scenes x {cfg.train_views} views "
          f"-> {data}", flush=True)
    generate(objects.source, data, "train", cfg.train_scenes, cfg.train_views,
             cfg.seed + 1000, cfg)
    t_start = time.perf_counter()
    if cfg.train_steps is not None:
        total = cfg.train_steps
        budget = None
        print(f"    training {total} steps", flush=True)
    else:
        budget = 60.0 * cfg.train_minutes
        calib = model_dir / "calibration"
        shutil.rmtree(calib, ignore_errors=True)
        rows: list[dict] = []
        n_cal = 20     # two epochs: the first warms up (allocations, caches), the second is timed
        train(train_config(cfg, device, 2, n_cal, 0 if cfg.pose_loss else None), data,
              "train", calib, progress=False, on_epoch_end=lambda e, row: rows.append(row))
        shutil.rmtree(calib, ignore_errors=True)
        per_step = rows[-1]["seconds"] / n_cal
        left = budget - (time.perf_counter() - t_start)
        if cfg.pose_loss:
            total = steps_in_budget(left, per_step)
        else:
            total = steps_in_budget(left, per_step, offset_cost=1.0, pose_fraction=0.0)
        print(f"    {per_step:.2f} s per step {'with' if cfg.pose_loss else 'without'} the "
              f"pose loss: {total} steps fit in {cfg.train_minutes:g} min", flush=True)
    epochs, per_epoch, pose_start = plan_training(total, pose_loss=cfg.pose_loss)
    tcfg = train_config(cfg, device, epochs, per_epoch, pose_start)
    losses = ("offset loss only" if pose_start is None
              else f"pose loss from epoch {pose_start + 1}")
    print(f"    {epochs} epochs x {per_epoch} steps (batch {cfg.batch_size}, crop "
          f"{cfg.crop_size} px, {cfg.num_points} points; {losses}) -> {run}", flush=True)
    shutil.rmtree(run, ignore_errors=True)
    epoch_s: list[float] = []

    def check_time(epoch: int, row: dict) -> None:
        epoch_s.append(row["seconds"])
        spent = time.perf_counter() - t_start
        if budget is not None and epoch + 1 < epochs and spent + epoch_s[-1] > 1.15 * budget:
            raise _OutOfTime

    stopped = False
    try:
        result = train(tcfg, data, "train", run, progress=True, on_epoch_end=check_time)
        history = result["history"]
    except _OutOfTime:
        stopped = True
        from rede.checkpoint import load_checkpoint
        history = load_checkpoint(run / "last.pt")["history"]
        print(f"    time budget spent: stopped after epoch {len(history)}/{epochs}")
    tmp = model.with_suffix(".pt.tmp")
    shutil.copyfile(run / "last.pt", tmp)
    os.replace(tmp, model)
    record = {"key": key, "epochs": len(history), "planned_epochs": epochs,
              "steps_per_epoch": per_epoch, "steps": int(history[-1]["step"]) if history else 0,
              "pose_loss_start_epoch": pose_start, "stopped_early": stopped,
              "final_loss": history[-1]["loss"] if history else None,
              "train_seconds": time.perf_counter() - t_start, "reused": False}
    from rede.core.bop import atomic_write_bytes
    atomic_write_bytes(record_path, json.dumps(record, indent=1).encode())
    return model, record


# ----------------------------------------------------------------------- overlays

def pose_overlays(ckpt: Path, root: Path, split: str, n: int, out_dir: Path,
                  names: dict[int, str], device: str) -> list[dict]:
    """Overlays of ``n`` evenly spread frames of ``split``: the model's estimate (REDE's
    frame API on the ground-truth visible masks) against the truth -> one record per PNG."""
    import cv2
    import numpy as np

    from rede.api import PoseEstimator
    from rede.core import bop
    from rede.evaluate import evenly_spaced
    from rede.metrics import adds
    from rede.overlay import legend, pose_overlay

    pe = PoseEstimator.from_checkpoint(ckpt, device=device)
    scenes = {s: bop.load_scene(root, split, s) for s in bop.list_scenes(root, split)}
    frames = [(s, im) for s, sc in scenes.items() for im in sorted(sc["gt"])]
    models: dict[int, tuple] = {}
    records = []
    out_dir.mkdir(parents=True, exist_ok=True)
    for k in evenly_spaced(len(frames), n):
        s, im = frames[int(k)]
        scene = scenes[s]
        cam, gts = scene["camera"][im], scene["gt"][im]
        rgb = bop.load_rgb(bop.image_path(scene["dir"], "rgb", im))
        depth = bop.load_depth(bop.image_path(scene["dir"], "depth", im), cam["depth_scale"])
        truth, masks = {}, {}
        for g, ann in enumerate(gts):
            if ann.obj_id in pe.obj_ids and ann.obj_id not in truth:
                truth[ann.obj_id] = ann.T_cam_model
                masks[ann.obj_id] = bop.load_mask(bop.image_path(scene["dir"], "mask_visib",
                                                                 im, g))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")      # objects it cannot estimate are left out
            est = pe.estimate(rgb, depth, cam["K"], masks)
        est_T, objs = {}, []
        for oid, T in truth.items():
            if oid not in models:
                ply = bop.load_ply(bop.model_path(root, oid))
                models[oid] = (ply["pts"] / 1000.0, ply["faces"])
            err = None
            if oid in est:
                R, t, _ = est[oid]
                est_T[oid] = np.eye(4)
                est_T[oid][:3, :3], est_T[oid][:3, 3] = R, t
                err = float(adds(R, t, T[:3, :3], T[:3, 3], pe.objects[oid].model_points))
            objs.append({"obj_id": int(oid), "name": names.get(oid, str(oid)), "adds_m": err})
        labels = {o["obj_id"]: (f"{o['name']} " + ("-" if o["adds_m"] is None
                                                    else f"{1000 * o['adds_m']:.0f} mm"))
                  for o in objs}
        img = legend(pose_overlay(rgb, cam["K"], models, truth, est_T, labels))
        path = out_dir / f"overlay_{s:06d}_{im:06d}.png"
        ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        bop.atomic_write_bytes(path, buf.tobytes())
        records.append({"file": path, "scene_id": int(s), "im_id": int(im), "objects": objs})
        print(f"    {path.name}: " + ", ".join(labels[o["obj_id"]] for o in objs), flush=True)
    return records


# ----------------------------------------------------------------------- grasping

def grasp_episodes(cfg: DemoConfig, objects: ObjectChoice, names: list[str], ckpt: Path,
                   out_dir: Path, device: str) -> dict:
    """``cfg.episodes`` episodes per pose source (the same seeds, so the same piles) ->
    {"reports": {source: rede grasp's report}, "json", "plots", "gif"}; the first REDE
    episode is recorded as a GIF."""
    from rede.core.jsonio import write_json
    from sim.grasp.env import PickClutterConfig, PickClutterEnv
    from sim.grasp.grasps import build_grasp_sets
    from sim.grasp.pose_sources import make_pose_source
    from sim.grasp.runner import (
        format_report,
        plot_adds,
        run_episode,
        summarize,
        write_video,
    )
    from sim.scene.objects import load_objects, select_objects

    specs = select_objects(load_objects(objects.source), names)
    build_grasp_sets(specs, cfg.grasp, progress=True)       # cached: the env loads them
    env_cfg = PickClutterConfig(objects=objects.source, object_names=tuple(names),
                                objects_per_episode=(cfg.objects_per_episode,) * 2,
                                wall_clock_info=True, grasp=cfg.grasp)
    env = PickClutterEnv(env_cfg, render_mode="rgb_array")
    print(f"    pickable objects: {', '.join(s.name for s in env.objects)}", flush=True)
    reports, frames, fps = {}, [], 10.0
    out_dir.mkdir(parents=True, exist_ok=True)
    try:
        for name in POSE_SOURCES:
            source = make_pose_source(name, env.objects, ckpt, seed=cfg.seed, device=device,
                                      icp=cfg.grasp_icp, multi_start=cfg.grasp_multi_start)
            episodes, picks = [], []
            for k in range(cfg.episodes):
                record = name == "rede" and k == 0
                if record:
                    env.start_recording(fps=fps)
                ep, ps = run_episode(env, source, cfg.seed + k, log=print)
                if record:
                    frames = env.stop_recording() + [env.render()]
                    frames = frames[::max(1, -(-len(frames) // MAX_GIF_FRAMES))]
                episodes.append(ep)
                picks += ps
                print(f"    {name} episode {k + 1}/{cfg.episodes}: {ep['picked']}/"
                      f"{ep['objects']} picked in {ep['picks']} picks ({ep['end']})", flush=True)
            reports[name] = summarize(episodes, picks, name, env_cfg.robot)
            print("\n".join("    " + ln for ln in format_report(reports[name]).splitlines()[:2]))
    finally:
        env.close()
    plots = {name: plot_adds(rep, out_dir / f"grasp_{name}_adds.png")
             for name, rep in reports.items()}
    json_path = out_dir / "grasp.json"
    write_json(json_path, reports, indent=2)
    gif = write_video(frames, out_dir / "episode_rede.gif", fps)
    print(f"    {len(frames)} frames of the first REDE episode -> {gif}", flush=True)
    return {"reports": reports, "json": json_path, "plots": plots, "gif": gif,
            "gif_frames": len(frames), "objects": [s.name for s in env.objects]}


# ----------------------------------------------------------------------- report

def named_table(report: dict, names: dict[int, str]) -> str:
    """The evaluation's per-object table with object names."""
    from rede.metrics import ObjectRow, ObjectTable, format_table

    table = ObjectTable([ObjectRow(**r) for r in report["objects"]], ObjectRow(**report["mean"]),
                        ObjectRow(**report["all"]))
    return format_table(table, {i: f"{i} {n}" for i, n in names.items()})


def rotation_paragraph(ev: dict, h) -> str:
    """The network's rotation error (median, 90th percentile over the samples of objects that
    are not symmetric) against the floor's, and its keypoint error and spread."""
    rot = (ev.get("rotation") or {}).get("all")
    if not rot:
        return ""
    floor = (ev.get("floor") or {}).get("rot_median_deg", float("nan"))
    return h.paragraph(f"Rotation error of the {rot['count']} samples of non-symmetric "
                       f"objects: median {rot['rot_median_deg']:.1f} deg, 90th percentile "
                       f"{rot['rot_p90_deg']:.1f} deg (a random rotation: median "
                       f"{floor:.1f} deg). Keypoints: mean error {rot['kp_err_mm']:.1f} mm, "
                       f"spread ratio {rot['kp_spread_ratio']:.2f} (1 = the true size).")


def write_demo_report(out: Path, summary: dict) -> Path:
    """``out/report.html`` from the demo's summary (paths in it relative to ``out``)."""
    from rede import report as h

    s, ev, gr = summary["settings"], summary["eval"], summary["grasp"]
    settings = [["objects", f"{s['objects']} ({s['objects_kind']}; {s['objects_why']})"],
                ["model", f"{s['model']} ({s['model_origin']})"],
                ["test set", f"{_count(s['test_scenes'], 'scene')} x "
                             f"{_count(s['test_views'], 'view')} at "
                             f"{s['width']} x {s['height']} ({summary['test_set']['frames']} "
                             f"frames, {ev['n_samples']} object instances)"],
                ["grasp episodes", f"{s['episodes']} per pose source, "
                                   f"{s['objects_per_episode']} objects each"],
                ["device", s["device"]], ["command", s["command"]]]
    if summary.get("training"):
        t = summary["training"]
        settings.insert(2, ["training", f"{t['epochs']} epochs x {t['steps_per_epoch']} steps "
                                        f"in {t['train_seconds'] / 60:.1f} min, final loss "
                                        f"{h.cell(t['final_loss'], 4)}"])
    timing = [[k, v] for k, v in summary["timing"].items()]
    obj_rows = [[f"{r['obj_id']} {r['name']}", r["count"], r["adds_auc"], r["add_s_auc"],
                 r["adds_below_2cm"], r["add_s_below_01d"]] for r in ev["objects"]]
    summ = [[label, ev[key]["count"], ev[key]["adds_auc"], ev[key]["add_s_auc"],
             ev[key]["adds_below_2cm"], ev[key]["add_s_below_01d"]]
            for label, key in (("mean over objects", "mean"), ("all samples", "all"))]
    if ev.get("floor"):
        f = ev["floor"]["mean"]
        summ.append(["floor: true centroid + random rotation (mean over objects)", f["count"],
                     f["adds_auc"], f["add_s_auc"], f["adds_below_2cm"], f["add_s_below_01d"]])
    head = ["object", "n", "ADD-S AUC", "ADD(-S) AUC", "ADD-S < 2 cm", "ADD(-S) < 0.1 d"]
    accuracy = (h.table(head, obj_rows, summ)
                + h.paragraph(f"{ev['failed']} of {ev['n_samples']} samples failed (counted "
                              f"as wrong). Percentages; AUC over 0-10 cm. The network alone "
                              f"(DOE, no ICP); the floor row scores the true centroid with a "
                              f"uniformly random rotation on the same samples.", note=True)
                + rotation_paragraph(ev, h)
                + h.gallery([(p, c) for p, c in ev["plots"]], width=520)
                + h.paragraph("Full report: ", True, h.link(ev["json"])))
    overlays = h.paragraph("Model silhouettes under the true pose (green) and REDE's estimate "
                           "(red) on the ground-truth visible masks; labels: ADD-S.", note=True)
    overlays += h.gallery([(o["file"], f"scene {o['scene_id']} frame {o['im_id']}")
                           for o in summary["overlays"]])
    reps = gr["reports"]
    cols = list(reps)
    rows = [["grasp success rate"] + [f"{reps[c]['grasp_success_rate']:.3f}" for c in cols],
            ["percent cleared"] + [f"{reps[c]['percent_cleared']:.1f} %" for c in cols],
            ["step success rate"] + [f"{reps[c]['step_success_rate']:.3f}" for c in cols],
            ["episodes"] + [reps[c]["n_episodes"] for c in cols],
            ["picks (grasps executed)"] + [f"{reps[c]['n_picks']} ({reps[c]['n_grasps_executed']})"
                                           for c in cols],
            ["objects picked / dropped"] + [f"{reps[c]['objects_picked']} / "
                                            f"{reps[c]['objects_dropped']}" for c in cols]]
    fails = [[f"failure: {f}"] + [reps[c]["per_failure"][f]["count"] for c in cols]
             for f in reps[cols[0]]["per_failure"]]
    grasp = (h.table(["", *[f"{c} poses" for c in cols]], rows + fails)
             + h.paragraph(f"Objects: {', '.join(gr['objects'])}. Grasp success rate: "
                           f"successful grasps over grasps executed (VGN); percent cleared: "
                           f"objects picked over objects dropped.", note=True)
             + h.gallery([(p, f"{c}: pick success against the ADD-S of the pose acted on")
                          for c, p in gr["plots"].items()], width=420)
             + h.gallery([(gr["gif"], f"the first episode with REDE poses "
                                      f"({gr['gif_frames']} frames)")])
             + h.paragraph("Full report: ", True, h.link(gr["json"])))
    files = h.paragraph("Machine-readable: ", True, ", ".join(
        h.link(p) for p in (summary["files"]["summary"], ev["json"], gr["json"])))
    sections = [h.section("Settings", h.table(["setting", "value"], settings)),
                h.section("Time per stage (s)", h.table(["stage", "seconds"], timing, digits=1)),
                h.section("Pose accuracy on the test set", accuracy),
                h.section("Pose overlays", overlays),
                h.section("Grasping from clutter", grasp),
                h.section("Files", files)]
    return h.write_page(out / "report.html", "REDE-Sim demo", sections,
                        subtitle=f"{s['objects_kind']} objects, written "
                                 f"{time.strftime('%Y-%m-%d %H:%M')}")


def _count(n: int, noun: str) -> str:
    return f"{n} {noun}{'' if n == 1 else 's'}"


def _rel(p, base: Path) -> str:
    return os.path.relpath(Path(p), base).replace(os.sep, "/")


# ----------------------------------------------------------------------- main

def run_demo(cfg: DemoConfig, command: str = "", shipped: Path = SHIPPED_YCB_MODEL) -> dict:
    """Every stage (see the module docstring) -> the summary written to
    ``OUT/report/summary.json``."""
    import torch

    from rede.core.jsonio import write_json
    from rede.evaluate import evaluate
    from rede.train import resolve_device
    from sim.scene.objects import load_objects

    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    device = str(resolve_device(cfg.device))
    t_all = time.perf_counter()
    out, report = cfg.out, cfg.out / "report"
    data = out / "data"
    objects = choose_objects(cfg.objects)
    ckpt, origin = choose_model(cfg.ckpt, objects.kind, shipped)
    specs = load_objects(objects.source)
    names = {s.obj_id: s.name for s in specs}
    select = None
    if ckpt is not None:
        ids = checkpoint_obj_ids(ckpt)
        known = [i for i in ids if i in names]
        if not known:
            raise ConfigError(f"the checkpoint {ckpt} knows objects {ids}, none of which is "
                              f"in {objects.source} (ids {sorted(names)})")
        select = [names[i] for i in known] if len(known) < len(names) else None
    print(f"REDE-Sim demo -> {out}\n  objects: {objects.source} ({objects.kind}; {objects.why})"
          f"\n  model: {ckpt if ckpt is not None else 'train'} ({origin})\n  device: {device}",
          flush=True)
    shutil.rmtree(report, ignore_errors=True)
    report.mkdir(parents=True, exist_ok=True)
    stage = Stages(N_STAGES)
    summary: dict = {"settings": {**to_dict(cfg), "objects": objects.source,
                                  "objects_kind": objects.kind, "objects_why": objects.why,
                                  "device": device, "command": command,
                                  "test_scenes": cfg.scenes, "test_views": cfg.views}}

    with stage(f"test set: {_count(cfg.scenes, 'scene')} x {_count(cfg.views, 'view')}"):
        summary["test_set"] = generate(objects.source, data, "test", cfg.scenes, cfg.views,
                                       cfg.seed, cfg, select)
    with stage("model"):
        if ckpt is None:
            ckpt, summary["training"] = train_small_model(cfg, objects, out / "model", device)
            origin = "trained by the demo" + (", by an earlier run" if summary["training"][
                "reused"] else "")
        else:
            print(f"    {ckpt} ({origin})")
    summary["settings"].update(model=str(ckpt), model_origin=origin)
    model_ids = checkpoint_obj_ids(ckpt)

    with stage("pose estimation on the test set"):
        ev = evaluate(ckpt, data, "test", json_path=report / "eval.json",
                      plots_dir=report / "plots", device=device, seed=cfg.seed, progress=True)
        print(f"    {ev['settings']['n_samples']} samples ({ev['failed']} failed)")
        print(named_table(ev, names))
        print(ev["floor_text"])
        print(ev["rotation_text"])
        summary["eval"] = {
            "objects": [{**r, "name": names.get(r["obj_id"], "")} for r in ev["objects"]],
            "mean": ev["mean"], "all": ev["all"], "failed": ev["failed"],
            "floor": {"mean": ev["floor"]["mean"], "rot_median_deg": ev["floor"]["rot_median_deg"]},
            "rotation": ev["rotation"],
            "n_samples": ev["settings"]["n_samples"], "json": report / "eval.json",
            "plots": [(Path(p), c) for p, c in zip(ev["plots"], (
                "accuracy against the ADD-S / ADD(-S) threshold",
                "accuracy against occlusion (1 - visible fraction)"))]}

    with stage(f"pose overlays on {min(cfg.overlays, summary['test_set']['frames'])} frames"):
        summary["overlays"] = pose_overlays(ckpt, data, "test", cfg.overlays,
                                            report / "overlays", names, device)

    grasp_names = [names[i] for i in model_ids if i in names]
    if cfg.grasp_objects:
        from sim.scene.objects import select_objects
        wanted = {s.name for s in select_objects(specs, cfg.grasp_objects)}
        grasp_names = [n for n in grasp_names if n in wanted]
        if not grasp_names:
            raise ConfigError(f"none of --grasp-objects {cfg.grasp_objects} is one of the "
                              f"model's objects")
    with stage(f"grasping: {_count(cfg.episodes, 'episode')} x {len(POSE_SOURCES)} pose "
               f"sources"):
        summary["grasp"] = grasp_episodes(cfg, objects, grasp_names, ckpt, report / "grasp",
                                          device)

    with stage("report"):
        summary["timing"] = {**stage.seconds, "total so far": time.perf_counter() - t_all}
        summary["files"] = {"summary": report / "summary.json"}
        rel = _relative(summary, report)
        page = write_demo_report(report, rel)
        slim = {**rel, "grasp": {k: v for k, v in rel["grasp"].items() if k != "reports"}}
        slim["grasp"]["summary"] = {
            name: {k: rep[k] for k in ("grasp_success_rate", "percent_cleared",
                                       "step_success_rate", "n_episodes", "n_picks",
                                       "per_failure")}
            for name, rep in summary["grasp"]["reports"].items()}
        print(f"    {page}")
    slim["timing"] = {**stage.seconds, "total": time.perf_counter() - t_all}
    write_json(report / "summary.json", slim)
    total = time.perf_counter() - t_all
    print(f"\ndone in {total / 60:.1f} min: open {page}", flush=True)
    return slim


def _relative(obj, base: Path):
    """``obj`` with every Path made relative to ``base`` (for the page and the JSON)."""
    if isinstance(obj, Path):
        return _rel(obj, base)
    if isinstance(obj, dict):
        return {k: _relative(v, base) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return type(obj)(_relative(v, base) for v in obj)
    return obj


def main(argv=None) -> int:
    from rede.core.logs import configure_logging
    configure_logging()
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tiny", action="store_true",
                   help="a smoke run of every stage in about a minute (see TINY)")
    p.add_argument("--config", type=Path, help="YAML with DemoConfig fields (section grasp: "
                                               "sim.grasp.grasps.GraspConfig)")
    add_config_arguments(p, DemoConfig)
    args = p.parse_args(argv)
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from rede.core.errors import UserError
    try:
        cfg = build_demo_config(args)
        run_demo(cfg, command="python demos/demo.py " + " ".join(
            sys.argv[1:] if argv is None else list(argv)))
    except UserError as e:
        print(f"demo: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
