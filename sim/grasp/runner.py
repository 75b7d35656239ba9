"""``rede grasp``: closed-loop clutter-removal episodes in ``rede/PickClutter-v0``.

    rede grasp --episodes 20 --objects-per-episode 5 --pose-source oracle --json report.json
    rede grasp --pose-source rede --ckpt runs/x/best.pt --json rede.json --video rede.mp4

Each episode drops a pile into the tray and picks until the tray is empty, two picks in a row
fail or the step limit is reached (VGN's clutter-removal protocol).  Per step the pose source
estimates the visible objects, :func:`sim.grasp.pose_sources.choose_target` takes the best one that
the planner can grasp, and the environment executes the pick.

Report (printed, and written as JSON): ``grasp_success_rate`` (successful grasps / grasps
executed, a fraction: VGN's definition, steps without a valid grasp are not grasps),
``step_success_rate`` (successful picks / all steps, ``no_valid_grasp`` included),
``percent_cleared`` (objects picked / objects dropped, percent), ``episodes`` and
``picks`` (one record each), ``per_object`` and ``per_failure`` tables, ``adds_bins`` (pick
success per ADD-S bin of the acted-on pose), ``timing`` (picks per minute, wall clock).  A
PNG beside the JSON plots success against ADD-S.  ``--video`` saves the viewing camera
(MP4 through imageio's ffmpeg plugin, else a GIF, said so).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from rede.core.atomic import atomic_path, save_figure
from rede.core.jsonio import write_json

ADDS_BINS_MM = (0.0, 5.0, 10.0, 20.0, 40.0, 80.0, float("inf"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    SOURCES, POLICIES = ("oracle", "noisy", "rede", "centroid"), ("score", "topmost")  # cheap
    parser.add_argument("--episodes", type=int, default=10, help="episodes to run (default: 10)")
    parser.add_argument("--objects-per-episode", type=int, nargs="+", default=[5], metavar="N",
                        help="objects per pile: N, or MIN MAX (default: 5)")
    parser.add_argument("--pose-source", choices=SOURCES, default="oracle",
                        help="where poses come from (default: oracle)")
    parser.add_argument("--ckpt", type=Path, default=None, help="REDE checkpoint (pose source rede)")
    parser.add_argument("--model-frame", choices=("mesh", "ycbv"), default="mesh",
                        help="model frame the checkpoint was trained in (default: mesh)")
    parser.add_argument("--noise-translation", type=float, default=0.01,
                        help="noisy source: translation error, m (default: 0.01)")
    parser.add_argument("--noise-rotation", type=float, default=5.0,
                        help="noisy source: rotation error, degrees (default: 5)")
    parser.add_argument("--robot", choices=("hand", "arm", "suction", "auto"), default="auto",
                        help="floating Panda hand, full Panda arm, floating suction cup, or "
                             "auto: the floating hand and cup, per pick the effector whose "
                             "grasps fit the target (default: auto)")
    parser.add_argument("--object-filter", choices=("all", "graspable", "pickable"),
                        default=None, help="which objects are targets (default: the env's, "
                                           "pickable)")
    parser.add_argument("--min-pickable", type=float, default=None, metavar="F",
                        help="pickable filter threshold (default: the env's, 0.5)")
    parser.add_argument("--no-clutter", action="store_true",
                        help="piles of targets only (the benchmark before suction: "
                             "--robot hand --no-clutter --min-pickable 0.9)")
    parser.add_argument("--objects", default=None, metavar="SRC",
                        help="object source (default: $REDE_YCB_DIR, else procedural)")
    parser.add_argument("--object-names", nargs="+", default=None, metavar="NAME",
                        help="only these objects of the source")
    parser.add_argument("--target-policy", choices=POLICIES, default="score",
                        help="which estimated object to pick first (default: score)")
    parser.add_argument("--seed", type=int, default=0, help="seed of episode 0 (default: 0)")
    parser.add_argument("--config", type=Path, default=None,
                        help="YAML with PickClutterConfig fields (section 'env' if present)")
    parser.add_argument("--json", type=Path, default=None, help="write the report here")
    parser.add_argument("--plot", type=Path, default=None,
                        help="success-vs-ADD-S plot (default: beside --json, *_adds.png)")
    parser.add_argument("--video", type=Path, default=None, help="save a video (mp4 or gif)")
    parser.add_argument("--video-episodes", type=int, default=1,
                        help="episodes recorded in the video (default: 1)")
    parser.add_argument("--device", default="cpu", help="torch device of the rede source")
    parser.add_argument("--icp", action="store_true",
                        help="rede source: finish each pose with ICP on the observed depth")
    parser.add_argument("--multi-start", action="store_true",
                        help="rede source: finish each pose with ICP from many start rotations, "
                             "keeping the one that best explains depth and colour (rede.multistart)")
    parser.add_argument("--multi-start-config", type=Path, default=None, metavar="YAML",
                        help="rede source: MultiStartConfig fields for --multi-start (section "
                             "'multi_start' if present)")
    parser.add_argument("--quiet", action="store_true", help="no per-pick lines")


# ----------------------------------------------------------------------- episodes

def run_episode(env, source, seed: int, policy: str = "score", log=None) -> tuple[dict, list[dict]]:
    """One clutter-removal episode of ``env`` (a PickClutterEnv) with ``source``: the
    episode record and its pick records."""
    from sim.grasp.pose_sources import choose_target, make_action
    base = env.unwrapped
    obs, info = env.reset(seed=seed)
    targets0 = list(info.get("targets", []))
    clutter0 = [i for i in info.get("true_poses", {}) if i not in set(targets0)]
    n0 = len(targets0) if "targets" in info else info["objects_left"]
    picks: list[dict] = []
    t0 = time.perf_counter()
    end = "step_limit"
    while True:
        estimates = source.estimate(obs, info)
        if "targets" in info:                   # clutter is seen, never picked
            estimates = {i: v for i, v in estimates.items() if i in set(info["targets"])}

        def feasible(i: int) -> bool:
            T, s = estimates[i]
            return base.plan(make_action(i, T, s, source.kind)).T_world_grasp is not None
        # an object whose pick just failed is tried again only when no other one is feasible
        failed = [p["obj_id"] for p in picks[-1:] if not p["success"] and p["object"]]
        target = choose_target(estimates, obs, policy, feasible, avoid=failed)
        if target is None:
            action = make_action(0, np.eye(4), 0.0)
        else:
            T, s = estimates[target]
            action = make_action(target, T, s, source.kind)
        tp = time.perf_counter()
        obs, reward, terminated, truncated, info = env.step(action)
        rec = {"episode_seed": seed, "step": len(picks), "obj_id": int(action["obj_id"]),
               "object": base.specs[target].name if target is not None else None,
               "outcome": info["outcome"], "success": bool(info["success"]),
               "adds": info["adds"], "score": float(action["score"]),
               "effector": info.get("effector"),
               "sim_seconds": info["timing"]["sim_seconds"],
               "wall_seconds": time.perf_counter() - tp}
        picks.append(rec)
        if log is not None:
            adds = "-" if rec["adds"] is None else f"{rec['adds'] * 1000:.1f} mm"
            log(f"  seed {seed} pick {rec['step']}: {rec['object']} -> {rec['outcome']} "
                f"(ADD-S {adds})")
        if terminated or truncated:
            end = "cleared" if terminated else (
                "failures" if base.failures_in_row >= base.cfg.max_consecutive_failures else "step_limit")
            break
    picked = sum(p["success"] for p in picks)
    ep = {"seed": seed, "objects": n0, "picked": picked, "picks": len(picks),
          "targets": [base.specs[i].name for i in targets0],
          "clutter": [base.specs[i].name for i in clutter0],
          "cleared": picked / n0 if n0 else 1.0, "end": end,
          "wall_seconds": time.perf_counter() - t0}
    return ep, picks


def _adds_bins(picks: list[dict]) -> list[dict]:
    bins = []
    for lo, hi in zip(ADDS_BINS_MM[:-1], ADDS_BINS_MM[1:]):
        sel = [p for p in picks if p["adds"] is not None and lo <= p["adds"] * 1000 < hi]
        bins.append({"adds_mm_min": lo, "adds_mm_max": None if np.isinf(hi) else hi,
                     "picks": len(sel), "successes": sum(p["success"] for p in sel),
                     "success_rate": (sum(p["success"] for p in sel) / len(sel)) if sel else None})
    return bins


def summarize(episodes: list[dict], picks: list[dict], source: str, robot: str,
              objects: list[str] | None = None, pickable: dict | None = None) -> dict:
    """The report (see the module docstring) from episode and pick records.

    ``objects``: every object name of the set, so that objects never picked get a row too;
    ``pickable``: {name: {effector: fraction}} (the env's pickable fractions) for the table.
    """
    from sim.grasp.task import FAILURES
    n = len(picks)
    succ = sum(p["success"] for p in picks)
    executed = sum(p["outcome"] != "no_valid_grasp" for p in picks)
    dropped = sum(e["objects"] for e in episodes)
    picked = sum(e["picked"] for e in episodes)
    per_object: dict[str, dict] = {name: {"picks": 0, "successes": 0} for name in objects or ()}
    appeared: dict[str, int] = {}
    for e in episodes:
        for name in e.get("targets", []):
            appeared[name] = appeared.get(name, 0) + 1
    for p in picks:
        if p["object"] is None:
            continue
        row = per_object.setdefault(p["object"], {"picks": 0, "successes": 0})
        row["picks"] += 1
        row["successes"] += int(p["success"])
    for name, row in per_object.items():
        mine = [p for p in picks if p["object"] == name]
        adds = [p["adds"] for p in mine if p["adds"] is not None]
        row["success_rate"] = row["successes"] / row["picks"] if row["picks"] else None
        row["episodes_as_target"] = appeared.get(name, 0)
        row["adds_median_mm"] = float(np.median(adds) * 1000) if adds else None
        row["effectors"] = {e: sum(p.get("effector") == e for p in mine)
                            for e in sorted({p.get("effector") for p in mine} - {None})}
        if pickable is not None and name in pickable:
            row["pickable"] = pickable[name]
    per_failure = {f: {"count": sum(p["outcome"] == f for p in picks)} for f in FAILURES}
    for row in per_failure.values():
        row["fraction_of_picks"] = row["count"] / n if n else 0.0
    per_effector = {}
    for eff in sorted({p.get("effector") for p in picks} - {None}):
        mine = [p for p in picks if p.get("effector") == eff]
        per_effector[eff] = {"grasps": len(mine), "successes": sum(p["success"] for p in mine),
                             "success_rate": sum(p["success"] for p in mine) / len(mine),
                             "adds_bins": _adds_bins(mine)}
    wall = sum(p["wall_seconds"] for p in picks)
    sim_s = sum(p["sim_seconds"] for p in picks)
    return {
        "pose_source": source, "robot": robot,
        "grasp_success_rate": succ / executed if executed else 0.0,
        "step_success_rate": succ / n if n else 0.0,
        "n_grasps_executed": executed,
        "percent_cleared": 100.0 * picked / dropped if dropped else 0.0,
        "n_episodes": len(episodes), "n_picks": n, "n_successes": succ,
        "objects_dropped": dropped, "objects_picked": picked,
        "objects_picked_at_least_once": sum(r["successes"] > 0 for r in per_object.values()),
        "n_objects": len(per_object),
        "per_object": dict(sorted(per_object.items())), "per_failure": per_failure,
        "per_effector": per_effector,
        "adds_bins": _adds_bins(picks),
        "timing": {"pick_wall_seconds": wall, "pick_sim_seconds": sim_s,
                   "picks_per_minute": 60.0 * n / wall if wall else 0.0},
        "episodes": episodes, "picks": picks,
    }


def format_report(rep: dict) -> str:
    """Human-readable tables of a report."""
    lines = [f"pose source {rep['pose_source']}, robot {rep['robot']}: "
             f"{rep['n_episodes']} episodes, {rep['n_picks']} picks",
             f"grasp success rate {rep['grasp_success_rate']:.3f} "
             f"({rep['n_successes']}/{rep['n_grasps_executed']} grasps executed; "
             f"{rep['step_success_rate']:.3f} of all steps)   "
             f"percent cleared {rep['percent_cleared']:.1f} % of the targets   "
             f"{rep['timing']['picks_per_minute']:.1f} picks/min",
             f"objects picked at least once: {rep.get('objects_picked_at_least_once', 0)}/"
             f"{rep.get('n_objects', len(rep['per_object']))}",
             "", f"{'object':24s} {'target':>6s} {'picks':>6s} {'success':>8s} "
                 f"{'ADD-S mm':>9s} {'pickable jaw/suction/any':>25s}"]
    for name, row in rep["per_object"].items():
        rate = "-" if row.get("success_rate") is None else f"{row['success_rate']:.2f}"
        adds = "-" if row.get("adds_median_mm") is None else f"{row['adds_median_mm']:.1f}"
        pk = row.get("pickable") or {}
        frac = "/".join("-" if pk.get(k) is None else f"{pk[k]:.2f}"
                        for k in ("jaw", "suction", "any"))
        lines.append(f"{name:24s} {row.get('episodes_as_target', 0):6d} {row['picks']:6d} "
                     f"{rate:>8s} {adds:>9s} {frac:>25s}")
    if rep.get("per_effector"):
        lines += ["", f"{'effector':24s} {'grasps':>6s} {'success':>8s}"]
        for name, row in rep["per_effector"].items():
            lines.append(f"{name:24s} {row['grasps']:6d} {row['success_rate']:8.2f}")
    lines += ["", f"{'failure':24s} {'count':>6s} {'of picks':>9s}"]
    for name, row in rep["per_failure"].items():
        lines.append(f"{name:24s} {row['count']:6d} {row['fraction_of_picks']:9.2f}")
    lines += ["", f"{'ADD-S bin (mm)':24s} {'picks':>6s} {'success':>8s}"]
    for b in rep["adds_bins"]:
        hi = "inf" if b["adds_mm_max"] is None else f"{b['adds_mm_max']:g}"
        rate = "-" if b["success_rate"] is None else f"{b['success_rate']:.2f}"
        lines.append(f"{b['adds_mm_min']:g}-{hi:<19s} {b['picks']:6d} {rate:>8s}")
    return "\n".join(lines)


# ----------------------------------------------------------------------- outputs

def plot_adds(rep: dict, path: Path) -> Path:
    """Pick success rate per ADD-S bin of the pose acted on: bars for all picks (pick counts
    on them) and one curve per end effector."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    bins = rep["adds_bins"]
    labels = [f"{b['adds_mm_min']:g}-{'inf' if b['adds_mm_max'] is None else format(b['adds_mm_max'], 'g')}"
              for b in bins]
    rates = [b["success_rate"] or 0.0 for b in bins]
    fig, ax = plt.subplots(figsize=(6, 3.5), dpi=120)
    x = np.arange(len(labels))
    bars = ax.bar(x, rates, color="0.8", label="all picks")
    for bar, b in zip(bars, bins):
        ax.text(bar.get_x() + bar.get_width() / 2, bar.get_height() + 0.02, f"n={b['picks']}",
                ha="center", fontsize=8)
    for eff, row in (rep.get("per_effector") or {}).items():
        y = [np.nan if b["success_rate"] is None else b["success_rate"] for b in row["adds_bins"]]
        ax.plot(x, y, "o-", label=f"{eff} ({row['grasps']} grasps)")
    ax.set_xticks(x, labels)
    ax.set_ylim(0, 1.15)
    ax.set_xlabel("ADD-S of the pose acted on (mm)")
    ax.set_ylabel("pick success rate")
    ax.set_title(f"{rep['pose_source']} / {rep['robot']}: success "
                 f"{rep['grasp_success_rate']:.2f}, cleared {rep['percent_cleared']:.0f} %")
    ax.legend(fontsize=7, loc="lower left")
    fig.tight_layout()
    return save_figure(fig, path, close=True)


def write_video(frames: list[np.ndarray], path: Path, fps: float = 10.0) -> Path:
    """MP4 (or any format imageio's ffmpeg plugin writes); a GIF at ``path.with_suffix('.gif')``
    when that plugin is missing.  Returns the path written."""
    import imageio.v2 as imageio
    if not frames:
        frames = [np.zeros((16, 16, 3), np.uint8)]
    try:
        import imageio_ffmpeg  # noqa: F401
        out = path
    except ImportError:
        out = path.with_suffix(".gif")
    with atomic_path(out) as tmp:
        if out.suffix == ".gif":
            imageio.mimsave(tmp, frames, duration=1000.0 / fps, loop=0)
        else:
            imageio.mimsave(tmp, frames, fps=fps)
    return out


# ----------------------------------------------------------------------- CLI

def _multi_start_options(args) -> dict | None:
    """``--multi-start-config`` as a mapping (section 'multi_start' if present); the estimator
    checks its fields."""
    from rede.core.config import ConfigError, load_yaml
    if args.multi_start_config is None:
        return None
    if not args.multi_start:
        raise ConfigError("--multi-start-config needs --multi-start")
    return load_yaml(args.multi_start_config, "multi_start", section_optional=True)


def _env_config(args):
    from rede.core.config import load_yaml
    from sim.grasp.env import PickClutterConfig
    data = {}
    if args.config is not None:
        data = load_yaml(args.config)
        data = data.get("env", data) if isinstance(data.get("env"), dict) else data
    n = args.objects_per_episode
    if len(n) not in (1, 2):
        from rede.core.config import ConfigError
        raise ConfigError(f"--objects-per-episode takes N or MIN MAX, got {n}")
    data["objects_per_episode"] = (n[0], n[-1])
    data["robot"] = args.robot
    if args.object_filter is not None:
        data["object_filter"] = args.object_filter
    if args.min_pickable is not None:
        data["min_pickable"] = args.min_pickable
    if args.no_clutter:
        data["clutter"] = False
    if args.objects is not None:
        data["objects"] = args.objects
    if args.object_names:
        data["object_names"] = tuple(args.object_names)
    data["wall_clock_info"] = True
    from rede.core.config import from_dict
    return from_dict(PickClutterConfig, data, str(args.config or "rede grasp"))


def run(args: argparse.Namespace) -> int:
    from rede.core.config import ConfigError
    from sim.grasp.env import PickClutterEnv
    from sim.grasp.pose_sources import make_pose_source
    if args.episodes < 1:
        raise ConfigError(f"--episodes must be >= 1, got {args.episodes}")
    if args.pose_source == "rede" and args.ckpt is None:
        raise ConfigError("--pose-source rede needs --ckpt CKPT")
    if args.ckpt is not None and not args.ckpt.is_file():
        raise ConfigError(f"checkpoint not found: {args.ckpt}")
    cfg = _env_config(args)
    ms_options = _multi_start_options(args)
    env = PickClutterEnv(cfg, render_mode="rgb_array" if args.video else None)
    try:
        source = make_pose_source(args.pose_source, env.objects, args.ckpt, args.noise_translation,
                                  args.noise_rotation, args.seed, args.model_frame, args.device,
                                  args.icp, args.multi_start, ms_options)
        log = None if args.quiet else print
        episodes, picks, frames = [], [], []
        for k in range(args.episodes):
            record = args.video is not None and k < args.video_episodes
            if record:
                env.start_recording(fps=10.0)
            ep, ps = run_episode(env, source, args.seed + k, args.target_policy, log)
            if record:
                frames += env.stop_recording()
                frames.append(env.render())
            episodes.append(ep)
            picks += ps
            if log:
                log(f"episode {k + 1}/{args.episodes} (seed {ep['seed']}): {ep['picked']}/"
                    f"{ep['objects']} picked in {ep['picks']} picks, ended: {ep['end']}")
    finally:
        env.close()
    names = {s.obj_id: s.name for s in env.objects}
    pickable = {names[i]: {e: env.pickable_by_effector[e][i] for e in env.pickable_by_effector}
                for i in names}
    rep = summarize(episodes, picks, args.pose_source, args.robot,
                    list(names.values()), pickable)
    rep["targets"] = [names[i] for i in env.target_ids]
    rep["clutter"] = [n for i, n in names.items() if i not in env.target_ids]
    rep["settings"] = {"objects": args.objects, "seed": args.seed, "episodes": args.episodes,
                       "objects_per_episode": list(cfg.objects_per_episode),
                       "object_filter": cfg.object_filter, "min_pickable": cfg.min_pickable,
                       "clutter": cfg.clutter,
                       "ckpt": None if args.ckpt is None else str(args.ckpt),
                       "icp": bool(args.icp), "multi_start": bool(args.multi_start),
                       "multi_start_options": ms_options}
    print(format_report(rep))
    if args.json is not None:
        write_json(args.json, rep, indent=2)
        print(f"report: {args.json}")
    plot = args.plot or (args.json.with_name(args.json.stem + "_adds.png") if args.json else None)
    if plot is not None:
        plot_adds(rep, plot)
        print(f"ADD-S plot: {plot}")
    if args.video is not None:
        out = write_video(frames, args.video)
        note = "" if out == args.video else " (imageio's ffmpeg plugin is missing: GIF instead)"
        print(f"video: {out}{note}")
    return 0
