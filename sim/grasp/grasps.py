"""Per-object grasp sets for the Panda hand and the suction cup: antipodal (jaw) or seal
(suction, :mod:`sim.grasp.suction`) sampling, collision filtering, and simulated lift trials
with the floating effector (``GraspConfig.effector``).

Frames. A grasp is a (4, 4) ``T_obj_grasp`` in the object's mesh frame (metres), in the
convention of :mod:`sim.grasp.gripper`: +z the approach direction, x the closing direction, origin
between the fingertip pads.  ``T_world_grasp = T_world_mesh @ T_obj_grasp``.

Pipeline (:func:`build_grasp_set`):

1. :func:`sample_antipodal_grasps`: surface points, a closing direction drawn in the friction
   cone about the inward normal, a ray cast through the object to the opposite surface; pairs
   whose both normals lie in the friction cone and whose distance fits the hand become
   grasps, each with several approach directions (rotations about the closing axis).  For
   the cup, :func:`sim.grasp.suction.sample_suction_grasps`: surface points approached
   head-on that pass the seal test on the mesh.
2. :func:`filter_collision`: the hand's (or the cup's) boxes (palm, fingers opened, swept back along the
   approach) must not contain object surface points (python-fcl is not a dependency).
3. :func:`simulate_grasp`: the object alone, resting on a plane in one of its stable poses
   (found by dropping it), the floating hand goes to the pre-grasp 10 cm back, approaches,
   closes, lifts 20 cm and holds 1 s; success when the object is still between both fingers
   and off the plane (the cup: still sealed).  A grasp is kept when it succeeds in
   ``min_success`` of ``trials`` trials with the object pose jittered (as a pose estimate
   would be).  Suction candidates are simulated in :func:`diverse_order`, so the few that are
   simulated cover the object's faces.

Grasp sets are cached as ``.npz`` files keyed by the mesh files' content and the config
(:func:`load_or_build_grasps`); :func:`build_grasp_sets` does a whole object set with a
progress bar (what ``rede assets grasps`` calls).
"""
from __future__ import annotations

import hashlib
import json
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pybullet_data

from rede.core.atomic import atomic_path
from rede.core.config import ConfigError, require, to_dict
from rede.core.transforms import translate
from sim.grasp.antipodal import filter_collision, sample_antipodal_grasps
from sim.grasp.gripper import MAX_WIDTH, GripperGeometry
from sim.grasp.suction import SuctionConfig, SuctionGeometry, sample_suction_grasps
from sim.scene.bullet import Bullet, PhysicsConfig
from sim.scene.objects import ObjectSpec, default_cache_dir, load_mesh

#: end effectors with grasp sets: the Panda hand's jaws and a suction cup
EFFECTORS = ("jaw", "suction")


def effector_geometry(cfg: "GraspConfig"):
    """The collision boxes of ``cfg.effector``: GripperGeometry or SuctionGeometry."""
    return SuctionGeometry.from_config(cfg.suction) if cfg.effector == "suction" \
        else GripperGeometry()

CACHE_VERSION = 1


@dataclass
class GraspConfig:
    """How grasp sets are sampled and verified."""
    n_candidates: int = field(default=1000, metadata={
        "help": "surface points drawn for antipodal sampling"})
    n_approaches: int = field(default=8, metadata={
        "help": "approach directions (rotations about the closing axis) per antipodal pair"})
    max_width: float = field(default=MAX_WIDTH, metadata={"help": "widest grasp, m"})
    min_width: float = field(default=0.002, metadata={"help": "narrowest grasp, m"})
    friction_coef: float = field(default=0.5, metadata={
        "help": "friction coefficient of the antipodal friction cones"})
    collision_margin: float = field(default=0.002, metadata={
        "help": "clearance, m, the hand boxes are grown by in the collision check"})
    max_simulated: int = field(default=24, metadata={
        "help": "most collision-free candidates verified in simulation per object"})
    trials: int = field(default=5, metadata={"help": "jittered lift trials per candidate"})
    min_success: float = field(default=0.9, metadata={
        "help": "fraction of trials a kept grasp must lift the object in"})
    jitter_translation: float = field(default=0.005, metadata={
        "help": "largest object position error in a trial, m"})
    jitter_rotation_deg: float = field(default=5.0, metadata={
        "help": "largest object rotation error in a trial, degrees"})
    pregrasp_distance: float = field(default=0.1, metadata={
        "help": "the hand starts this far back along the approach, m"})
    lift_height: float = field(default=0.2, metadata={"help": "lift after closing, m"})
    hold_seconds: float = field(default=1.0, metadata={"help": "hold after the lift, s"})
    close_force: float = field(default=40.0, metadata={"help": "finger closing force, N"})
    hand_speed: float = field(default=0.3, metadata={"help": "floating hand speed, m/s"})
    max_approach_angle_deg: float = field(default=75.0, metadata={
        "help": "a candidate is tried in the resting pose where its approach is closest to "
                "straight down, if within this angle of it"})
    max_rest_poses: int = field(default=8, metadata={
        "help": "most resting poses the object is tried in (the most distinct stable poses)"})
    min_rest_probability: float = field(default=0.01, metadata={
        "help": "stable poses less likely than this (quasi-static drop) are not used"})
    seed: int = field(default=0, metadata={"help": "random seed (combined with the object name)"})
    effector: str = field(default="jaw", metadata={
        "help": "jaw: the Panda hand's antipodal grasps; suction: the cup's seal grasps",
        "choices": EFFECTORS})
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    suction: SuctionConfig = field(default_factory=SuctionConfig)

    def __post_init__(self):
        from rede.core.config import from_dict
        if isinstance(self.physics, dict):
            self.physics = from_dict(PhysicsConfig, self.physics, "physics")
        if isinstance(self.suction, dict):
            self.suction = from_dict(SuctionConfig, self.suction, "suction")
        if self.effector not in EFFECTORS:
            raise ConfigError(f"effector must be one of {EFFECTORS}, got {self.effector!r}")
        require(self, "count1", "n_candidates", "n_approaches", "max_simulated", "trials",
                "max_rest_poses")
        if not 0 < self.min_width < self.max_width <= MAX_WIDTH:
            raise ConfigError(f"need 0 < min_width < max_width <= {MAX_WIDTH}, got "
                              f"{self.min_width!r}, {self.max_width!r}")
        require(self, "fraction", "min_success")
        require(self, "positive", "friction_coef", "pregrasp_distance", "lift_height", "close_force",
                "hand_speed")


@dataclass
class GraspSet:
    """The verified grasps of one object, in its mesh frame."""
    T_obj_grasp: np.ndarray            # (G, 4, 4)
    widths: np.ndarray                 # (G,) distance between the two contacts, m
    scores: np.ndarray                 # (G,) fraction of jittered trials that lifted the object
    stats: dict = field(default_factory=dict)   # counts per stage, build time

    def __len__(self) -> int:
        return len(self.widths)


# ----------------------------------------------------------------------- simulation

OUTCOMES = ("lifted", "pregrasp_collision", "missed", "dropped_in_lift", "dropped_in_hold")


def grasp_outcome(bullet: Bullet, hand, body: int, T_world_grasp: np.ndarray,
                  cfg: GraspConfig | None = None, support: int | None = None) -> str:
    """One grasp trial of the floating ``hand`` on ``body`` (at rest) in ``bullet``; one of
    :data:`OUTCOMES`.

    The hand is put at the pre-grasp (``pregrasp_distance`` back along the grasp's -z), fully
    open; it approaches ``T_world_grasp`` (4, 4), closes with ``close_force``, lifts
    ``lift_height`` along world +z and holds ``hold_seconds``.  "lifted": both fingers still
    touch the object and it rose by at least half the lift.  A pre-grasp already touching the
    object or ``support`` is a "pregrasp_collision"; fingers that close on nothing or touch
    the object with one finger only "missed".
    """
    cfg = cfg or GraspConfig()
    c = bullet.client
    T_grasp = np.asarray(T_world_grasp, float)
    z0 = bullet.positions([body])[0, 2]
    hand.reset(translate(T_grasp, local=(0, 0, -cfg.pregrasp_distance)), MAX_WIDTH)
    for other in (body, support):
        if other is not None and c.getClosestPoints(hand.body, other, 0.0):
            return "pregrasp_collision"
    steps = lambda dist: int(2 * dist / (hand.speed * hand.dt)) + 60   # noqa: E731
    hand.move_tcp(T_grasp, max_steps=steps(cfg.pregrasp_distance))
    if hand.close(cfg.close_force) < 1e-3 or not all(hand.fingers_in_contact_with(body)):
        return "missed"
    hand.move_tcp(translate(T_grasp, world=(0, 0, cfg.lift_height)),
                  max_steps=steps(cfg.lift_height))

    def held() -> bool:
        return bullet.positions([body])[0, 2] - z0 >= cfg.lift_height / 2 \
            and all(hand.fingers_in_contact_with(body))

    if not held():
        return "dropped_in_lift"
    hold, check = int(round(cfg.hold_seconds / hand.dt)), 30
    for done in range(0, hold, check):
        bullet.step(min(check, hold - done))
        if not held():
            return "dropped_in_hold"
    return "lifted"


def simulate_grasp(bullet: Bullet, hand, body: int, T_world_grasp: np.ndarray,
                   cfg: GraspConfig | None = None, support: int | None = None) -> bool:
    """Whether the floating ``hand`` lifts ``body`` with ``T_world_grasp`` (4, 4) and holds it
    (see :func:`grasp_outcome`)."""
    return grasp_outcome(bullet, hand, body, T_world_grasp, cfg, support) == "lifted"


def _random_rotation(rng: np.random.Generator, max_angle: float) -> np.ndarray:
    """(3, 3) rotation about a uniform random axis by an angle uniform in [0, max_angle]."""
    from scipy.spatial.transform import Rotation
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    return Rotation.from_rotvec(axis * rng.random() * max_angle).as_matrix()


def jitter_pose(T_world_obj: np.ndarray, center_obj: np.ndarray, rng: np.random.Generator,
                translation: float, rotation: float) -> np.ndarray:
    """A perturbed (4, 4) object pose: rotated by at most ``rotation`` rad about the object
    point ``center_obj`` (3,) and shifted by at most ``translation`` m (uniform in a ball)."""
    c = T_world_obj[:3, :3] @ center_obj + T_world_obj[:3, 3]
    R = _random_rotation(rng, rotation)
    t = rng.normal(size=3)
    t *= translation * rng.random() ** (1 / 3) / np.linalg.norm(t)
    J = np.eye(4)
    J[:3, :3] = R
    J[:3, 3] = c - R @ c + t
    return J @ T_world_obj


def stable_poses(mesh, center_mass: np.ndarray, max_poses: int = 8,
                 min_probability: float = 0.01) -> np.ndarray:
    """Up to ``max_poses`` distinct stable poses of ``mesh`` on the plane z = 0: (K, 4, 4)
    T_world_mesh, the most probable first, then each the one whose up direction (in the
    object frame) is farthest from those already chosen (farthest-point selection).

    Poses and probabilities are trimesh's quasi-static analysis of the convex hull about
    ``center_mass`` (3,); poses less probable than ``min_probability`` are skipped.
    """
    import trimesh
    T, prob = trimesh.poses.compute_stable_poses(mesh.convex_hull, center_mass=center_mass,
                                                 n_samples=1)
    order = np.argsort(-np.asarray(prob))
    order = order[np.asarray(prob)[order] >= min_probability] if prob[order[0]] >= min_probability \
        else order[:1]
    T = np.asarray(T)[order]
    ups = T[:, 2, :3]                          # world +z in the object frame: row 2 of R
    chosen = [0]
    while len(chosen) < min(max_poses, len(T)):
        cos = ups @ ups[chosen].T                                  # (n, chosen)
        far = np.argmin(cos.max(1))
        if cos[far].max() > np.cos(np.radians(10)):                # nothing new left
            break
        chosen.append(int(far))
    return T[chosen]


class GraspTrialWorld:
    """One object on a plane and a floating hand, for repeated grasp trials.

    On creation the object is dropped in each of its :func:`stable_poses` from 5 mm above
    the plane and let settle: ``rest_poses`` (K, 4, 4) T_world_mesh, centred on the origin.
    """

    def __init__(self, spec: ObjectSpec, cfg: GraspConfig):
        self.spec, self.cfg = spec, cfg
        self.bullet = Bullet(cfg.physics)
        self.plane = self.bullet.load_urdf(Path(pybullet_data.getDataPath()) / "plane.urdf", fixed=True)
        far = np.eye(4)
        far[:3, 3] = (0.0, 0.0, 2.0)
        self.body = self.bullet.add_mesh_body(spec, far)
        self.hand = make_floating_effector(self.bullet, cfg, far)
        if cfg.effector == "suction":
            register_surface(self.hand, self.bullet, self.body, spec)
        self.center = self.bullet.mesh_body_frame(spec)[:3, 3]
        self.rest_poses = self._settled_poses()
        self._corners = effector_geometry(cfg).corners(MAX_WIDTH).reshape(-1, 3)

    def close(self) -> None:
        self.bullet.close()

    def __enter__(self) -> "GraspTrialWorld":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _settle(self, max_seconds: float = 2.0) -> None:
        b = self.bullet
        for _ in range(int(max_seconds / (10 * b.physics.time_step))):
            b.step(10)
            lin, ang = b.velocities([self.body])
            if np.linalg.norm(lin) < 0.005 and np.linalg.norm(ang) < 0.05:
                break

    def _settled_poses(self) -> np.ndarray:
        b = self.bullet
        poses = []
        for T in stable_poses(load_mesh(self.spec), self.center, self.cfg.max_rest_poses,
                              self.cfg.min_rest_probability):
            T = T.copy()
            T[2, 3] += 0.005
            b.set_mesh_pose(self.body, T)
            self._settle()
            T = b.get_mesh_pose(self.body)
            T[:2, 3] -= (T[:3, :3] @ self.center + T[:3, 3])[:2]     # centre of mass over the origin
            poses.append(T)
        b.set_mesh_pose(self.body, poses[0])
        return np.stack(poses)

    def best_rest_pose(self, T_obj_grasp: np.ndarray, clearance: float = 0.002) -> int | None:
        """Index of the resting pose where the grasp approaches most nearly straight down
        with the opened hand's boxes ``clearance`` m above the plane; None when there is no
        such pose within ``max_approach_angle_deg`` of straight down."""
        T = self.rest_poses @ T_obj_grasp                                   # (K, 4, 4)
        down = -T[:, 2, 2]                                                  # cos of angle to -z
        corners = self._corners @ T[:, :3, :3].transpose(0, 2, 1)         # (K, 24, 3)
        low = corners[..., 2].min(1) + T[:, 2, 3]
        down[low < clearance] = -np.inf
        k = int(np.argmax(down))
        return k if down[k] >= np.cos(np.radians(self.cfg.max_approach_angle_deg)) else None

    def trial(self, T_obj_grasp: np.ndarray, rest: int, rng: np.random.Generator | None = None
              ) -> str:
        """One lift trial with the object in resting pose ``rest``; with ``rng`` the hand
        aims at a jittered object pose (the object itself rests where it is).  The outcome,
        one of :data:`OUTCOMES`."""
        T_obj = self.rest_poses[rest]
        self.bullet.set_mesh_pose(self.body, T_obj)
        aim = T_obj
        if rng is not None:
            aim = jitter_pose(T_obj, self.center, rng, self.cfg.jitter_translation,
                              np.radians(self.cfg.jitter_rotation_deg))
        return grasp_outcome(self.bullet, self.hand, self.body, aim @ T_obj_grasp, self.cfg,
                             support=self.plane)


def make_floating_effector(bullet: Bullet, cfg: GraspConfig, T_world_tcp: np.ndarray):
    """The floating hand (``cfg.effector`` "jaw") or the floating suction cup, at
    ``T_world_tcp`` (4, 4)."""
    if cfg.effector == "suction":
        from sim.grasp.suction import FloatingSuctionCup
        return FloatingSuctionCup(bullet, T_world_tcp, cfg.suction, speed=cfg.hand_speed)
    from sim.grasp.robot import FloatingHand
    return FloatingHand(bullet, T_world_tcp, speed=cfg.hand_speed)


def register_surface(cup, bullet: Bullet, body: int, spec: ObjectSpec) -> None:
    """Tell a suction ``cup`` the true surface of ``body`` (a mesh body of ``spec``), so it
    can test a seal on it (:func:`sim.grasp.suction.surface_density_points`, cached per
    object in this process)."""
    pts, nrm = _dense_surface(spec)
    T_body_mesh = np.linalg.inv(bullet.get_body_pose(body)) @ bullet.get_mesh_pose(body)
    cup.register(body, pts, nrm, T_body_mesh)


_SURFACES: dict = {}


def _dense_surface(spec: ObjectSpec) -> tuple[np.ndarray, np.ndarray]:
    from sim.grasp.suction import surface_density_points
    key = (str(spec.mesh_path), float(spec.scale))
    if key not in _SURFACES:
        _SURFACES[key] = surface_density_points(load_mesh(spec), seed=0)
    return _SURFACES[key]


def diverse_order(T: np.ndarray, n_first: int, rng: np.random.Generator,
                  metres_per_radian: float = 0.25) -> tuple[np.ndarray, np.ndarray]:
    """An order of grasps (G, 4, 4) whose first ``n_first`` are spread over the object:
    farthest-point selection in (approach direction x ``metres_per_radian``, position), from
    a random start; the rest follow in their given order.  Returns (order (G,), the
    selected count)."""
    feat = np.concatenate([T[:, :3, 2] * metres_per_radian, T[:, :3, 3]], axis=1)
    n = min(int(n_first), len(T))
    chosen = [int(rng.integers(len(T)))]
    d = np.linalg.norm(feat - feat[chosen[0]], axis=1)
    while len(chosen) < n:
        k = int(np.argmax(d))
        chosen.append(k)
        d = np.minimum(d, np.linalg.norm(feat - feat[k], axis=1))
    rest = np.setdiff1d(np.arange(len(T)), chosen, assume_unique=False)
    return np.concatenate([np.asarray(chosen, int), rest]), n


def _object_rng(spec: ObjectSpec, seed: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), zlib.crc32(spec.name.encode())])


def build_grasp_set(spec: ObjectSpec, cfg: GraspConfig | None = None,
                    rng: np.random.Generator | None = None, progress: bool = False) -> GraspSet:
    """Sample, filter and verify the grasps of ``spec`` (see the module docstring).

    At most ``cfg.max_simulated`` collision-free candidates (drawn at random; for the
    suction cup ``cfg.suction.max_simulated``, spread over its faces by
    :func:`diverse_order`) are simulated;
    each stops at its first failure beyond what ``min_success`` allows.
    """
    cfg = cfg or GraspConfig()
    rng = rng if rng is not None else _object_rng(spec, cfg.seed)
    t0 = time.perf_counter()
    mesh = load_mesh(spec)
    if cfg.effector == "suction":
        T, widths = sample_suction_grasps(mesh, cfg.n_candidates, rng, cfg.suction,
                                          _dense_surface(spec))
    else:
        T, widths = sample_antipodal_grasps(mesh, cfg.n_candidates, rng, cfg.max_width,
                                            cfg.friction_coef, cfg.n_approaches, cfg.min_width)
    free = filter_collision(T, mesh, effector_geometry(cfg), width=MAX_WIDTH,
                            approach=cfg.pregrasp_distance, margin=cfg.collision_margin,
                            seed=int(rng.integers(2**31)))
    T, widths = T[free], widths[free]
    stats = {"sampled": int(len(free)), "collision_free": int(free.sum())}
    allowed = int(np.floor((1 - cfg.min_success) * cfg.trials + 1e-9))
    kept, scores = [], []
    simulated = untestable = 0
    outcomes: dict[str, int] = {}
    order = rng.permutation(len(T))
    if cfg.effector == "suction":       # cover the faces: the most distinct approaches first
        if len(T):
            order = order[diverse_order(T[order], cfg.suction.max_simulated, rng)[0]]
    max_simulated = cfg.suction.max_simulated if cfg.effector == "suction" else cfg.max_simulated
    with GraspTrialWorld(spec, cfg) as world:
        stats["rest_poses"] = int(len(world.rest_poses))
        bar = _progress(total=min(max_simulated, len(T)), desc=spec.name, enabled=progress)
        for i in order:
            if simulated >= max_simulated:
                break
            rest = world.best_rest_pose(T[i])
            if rest is None:
                untestable += 1
                continue
            simulated += 1
            bar.update(1)
            wins = fails = 0
            for _ in range(cfg.trials):
                outcome = world.trial(T[i], rest, rng)
                outcomes[outcome] = outcomes.get(outcome, 0) + 1
                if outcome == "lifted":
                    wins += 1
                else:
                    fails += 1
                    if fails > allowed:
                        break
            if fails <= allowed:
                kept.append(i)
                scores.append(wins / cfg.trials)
        bar.close()
    idx = np.asarray(kept, int)
    stats.update(simulated=simulated, untestable=untestable, kept=int(len(idx)), trials=outcomes,
                 seconds=round(time.perf_counter() - t0, 3))
    return GraspSet(T_obj_grasp=T[idx].reshape(-1, 4, 4), widths=widths[idx],
                    scores=np.asarray(scores, float), stats=stats)


def _progress(total: int, desc: str, enabled: bool):
    from rede.core.logs import progress_bar
    return progress_bar(total=total, desc=desc, enabled=enabled, leave=False, unit="grasp")


# ----------------------------------------------------------------------- cache

def _file_digest(path: Path, h) -> None:
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)


def grasp_cache_path(spec: ObjectSpec, cache_dir: Path | None = None,
                     cfg: GraspConfig | None = None) -> Path:
    """``<cache_dir>/grasps/<name>-<key>.npz``: the key hashes the visual and collision mesh
    files, the scale and mass, and the grasp config."""
    cfg = cfg or GraspConfig()
    cache_dir = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    h = hashlib.sha1(f"grasps-v{CACHE_VERSION}".encode())
    for path in (spec.mesh_path, spec.collision_path):
        _file_digest(Path(path), h)
    settings = to_dict(cfg)
    if settings["effector"] == "jaw":         # jaw sets keep the keys they had before suction
        settings.pop("effector")
        settings.pop("suction")
    else:                                     # how planning uses a set is not part of it
        from sim.grasp.suction import PLANNING_ONLY
        for name in PLANNING_ONLY:
            settings["suction"].pop(name)
    h.update(json.dumps({"scale": spec.scale, "mass": spec.mass, "cfg": settings},
                        sort_keys=True).encode())
    tag = "" if cfg.effector == "jaw" else f"-{cfg.effector}"
    return cache_dir / "grasps" / f"{spec.name}{tag}-{h.hexdigest()[:16]}.npz"


def save_grasp_set(grasps: GraspSet, path: Path) -> None:
    """Write ``grasps`` to ``path`` (.npz) through a temporary file and a rename."""
    with atomic_path(path, ".npz") as tmp:
        np.savez(tmp, T_obj_grasp=grasps.T_obj_grasp, widths=grasps.widths,
                 scores=grasps.scores, stats=json.dumps(grasps.stats))


def load_grasp_set(path: Path) -> GraspSet:
    """Read a grasp set written by :func:`save_grasp_set`."""
    with np.load(Path(path)) as z:
        return GraspSet(T_obj_grasp=z["T_obj_grasp"], widths=z["widths"], scores=z["scores"],
                        stats=json.loads(str(z["stats"])))


def load_or_build_grasps(spec: ObjectSpec, cfg: GraspConfig | None = None,
                         cache_dir: Path | None = None, progress: bool = False) -> GraspSet:
    """The cached grasp set of ``spec`` for ``cfg``, built (and cached) when missing."""
    cfg = cfg or GraspConfig()
    path = grasp_cache_path(spec, cache_dir, cfg)
    if path.is_file():
        return load_grasp_set(path)
    grasps = build_grasp_set(spec, cfg, _object_rng(spec, cfg.seed), progress=progress)
    save_grasp_set(grasps, path)
    return grasps


def build_grasp_sets(objects: list[ObjectSpec], cfg: GraspConfig | None = None,
                     cache_dir: Path | None = None, progress: bool = True, workers: int = 1
                     ) -> dict[int, GraspSet]:
    """Grasp sets of every object (cached), keyed by ``obj_id``, with a progress bar.

    ``workers`` > 1 builds the missing sets in that many spawned processes.
    """
    from rede.core.logs import progress_bar
    cfg = cfg or GraspConfig()
    out: dict[int, GraspSet] = {}
    bar = progress_bar(total=len(objects), desc="grasp sets", unit="object", enabled=progress)
    if workers <= 1:
        for spec in objects:
            bar.set_postfix_str(spec.name)
            out[spec.obj_id] = load_or_build_grasps(spec, cfg, cache_dir)
            bar.update(1)
    else:
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed
        ctx = multiprocessing.get_context("spawn")
        with ProcessPoolExecutor(max_workers=int(workers), mp_context=ctx) as pool:
            jobs = {pool.submit(load_or_build_grasps, spec, cfg, cache_dir): spec for spec in objects}
            for job in as_completed(jobs):
                out[jobs[job].obj_id] = job.result()
                bar.update(1)
    bar.close()
    return {spec.obj_id: out[spec.obj_id] for spec in objects}
