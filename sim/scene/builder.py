"""Settled clutter scenes: drop objects onto a tray or table, let physics settle them.

:func:`build_scene` works on a live :class:`~sim.scene.bullet.Bullet` (the grasp environment keeps
the bodies; the data generator keeps one client per worker), :func:`generate_scene` is the
one-shot version (fresh DIRECT client, built, closed). Both are deterministic: the same objects, config and
random state give bit-identical poses, whatever ran before in the process.

One attempt: reset the world, load the support, draw the number of objects, which objects and
distractors, and a uniformly random orientation and an (x, y) in the drop area for each; stack
their bounding spheres (without overlap) above the support so that they fall into a pile; step
until every body has been at rest for a few checks or ``settle_seconds`` ran out. The attempt
is kept when every object and distractor is at rest, above the support surface and inside its
footprint; otherwise the next attempt draws again from the same generator.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pybullet_data

from rede.core.config import ConfigError
from rede.core.errors import UserError
from rede.core.transforms import invert_rigid
from sim.scene.bullet import Bullet, PhysicsConfig, urdf_visuals
from sim.scene.hulls import read_parts
from sim.scene.objects import ObjectSpec
from sim.scene.scene_state import SceneItem, SceneState


class SceneError(UserError):
    """No stable scene could be built (or the input objects cannot make one)."""


@dataclass(frozen=True)
class Support:
    """A fixed support from pybullet_data, placed with its URDF link frame at the world origin."""
    urdf: str                              # path relative to pybullet_data
    surface_z: float                       # height of the surface objects rest on, metres
    half_extent: tuple[float, float]       # footprint (x, y) half sizes an object's centre must stay in


SUPPORTS = {
    # floor box 0.6 x 0.6 x 0.02 centred at z 0.005; walls slope out to a rim at |x|, |y| ~ 0.29
    "tray": Support("tray/traybox.urdf", surface_z=0.015, half_extent=(0.28, 0.28)),
    # top box 1.5 x 1.0 x 0.05 centred at z 0.6
    "table": Support("table/table.urdf", surface_z=0.625, half_extent=(0.75, 0.5)),
}
N_RANDOM_URDFS = 1000                      # pybullet_data/random_urdfs/000 ... 999


@dataclass
class SceneConfig:
    objects_per_scene: tuple[int, int] = field(default=(6, 10), metadata={
        "help": "inclusive range of annotated objects per scene (clipped to the objects given)"})
    support: str = field(default="tray", metadata={
        "help": "what the objects fall onto", "choices": tuple(SUPPORTS)})
    distractors: tuple[int, int] = field(default=(0, 0), metadata={
        "help": "inclusive range of unannotated pybullet_data random_urdfs shapes per scene"})
    drop_extent: tuple[float, float] = field(default=(0.2, 0.2), metadata={
        "help": "(x, y) size in metres of the area above the support centre objects are dropped over"})
    drop_height: float = field(default=0.03, metadata={
        "help": "gap in metres between the support surface and the lowest object's bounding sphere"})
    drop_gap: float = field(default=0.005, metadata={
        "help": "minimum gap in metres between the bounding spheres of dropped bodies"})
    settle_seconds: float = field(default=4.0, metadata={
        "help": "simulated seconds an attempt may take to come to rest"})
    check_interval: float = field(default=0.05, metadata={
        "help": "simulated seconds between two rest checks"})
    rest_checks: int = field(default=3, metadata={
        "help": "consecutive rest checks all bodies must pass to stop settling"})
    max_linear_velocity: float = field(default=0.02, metadata={
        "help": "m/s under which a body is at rest"})
    max_angular_velocity: float = field(default=0.2, metadata={
        "help": "rad/s under which a body is at rest"})
    floor_tolerance: float = field(default=0.005, metadata={
        "help": "a body whose centre of mass is this far (m) below the support surface fell off"})
    max_attempts: int = field(default=10, metadata={
        "help": "drops to try before giving up on a scene"})
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)

    def __post_init__(self):
        self.objects_per_scene = _check_range("objects_per_scene", self.objects_per_scene, 1)
        self.distractors = _check_range("distractors", self.distractors, 0)
        if self.support not in SUPPORTS:
            raise ConfigError(f"support must be one of {sorted(SUPPORTS)}, got {self.support!r}")
        ext = tuple(float(v) for v in self.drop_extent)
        if len(ext) != 2 or min(ext) < 0:
            raise ConfigError(f"drop_extent must be two sizes >= 0 (m), got {self.drop_extent!r}")
        self.drop_extent = ext
        for name in ("drop_height", "drop_gap", "floor_tolerance"):
            if getattr(self, name) < 0:
                raise ConfigError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("settle_seconds", "check_interval", "max_linear_velocity", "max_angular_velocity"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("rest_checks", "max_attempts"):
            if int(getattr(self, name)) != getattr(self, name) or getattr(self, name) < 1:
                raise ConfigError(f"{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if isinstance(self.physics, dict):
            from rede.core.config import from_dict
            self.physics = from_dict(PhysicsConfig, self.physics, "physics")
        if not self.physics.time_step > 0 or self.physics.solver_iterations < 1:
            raise ConfigError(f"physics.time_step must be > 0 and physics.solver_iterations >= 1, "
                              f"got {self.physics.time_step!r}, {self.physics.solver_iterations!r}")


def _check_range(name: str, value, low: int) -> tuple[int, int]:
    try:
        lo, hi = value
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a (min, max) pair, got {value!r}") from None
    if int(lo) != lo or int(hi) != hi:
        raise ConfigError(f"{name} must hold integers, got {value!r}")
    if lo < low:
        raise ConfigError(f"{name} minimum must be >= {low}, got {value!r}")
    if lo > hi:
        raise ConfigError(f"{name} minimum {lo} is larger than its maximum {hi}")
    return int(lo), int(hi)


# ---------------------------------------------------------------- drawing (pure)

def random_rotations(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3, 3) rotations uniform on SO(3) (normalised 4-D Gaussian quaternions)."""
    q = rng.normal(size=(n, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q.T
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], 1)


def stack_spheres(xy: np.ndarray, radii: np.ndarray, z0: float, gap: float) -> np.ndarray:
    """Heights (n,) of spheres dropped in order at ``xy`` (n, 2): each the lowest z >= z0 + r
    at which it clears every sphere placed before it by ``gap``."""
    z = np.zeros(len(radii))
    for i, (p, r) in enumerate(zip(xy, radii)):
        reach = radii[:i] + r + gap
        d2 = np.sum((xy[:i] - p) ** 2, axis=1)
        near = d2 < reach ** 2
        lift = np.sqrt(reach[near] ** 2 - d2[near])           # |dz| needed to clear sphere j
        cands = np.sort(np.concatenate([[z0 + r], z[:i][near] + lift]))
        for c in cands:
            if c >= z0 + r and np.all(np.abs(c - z[:i][near]) >= lift - 1e-12):
                z[i] = c
                break
    return z


def _distractor_urdf(index: int) -> Path:
    return Path(pybullet_data.getDataPath()) / "random_urdfs" / f"{index:03d}" / f"{index:03d}.urdf"


# ---------------------------------------------------------------- building

def _support_items(bullet: Bullet, support: Support) -> list[SceneItem]:
    urdf = Path(pybullet_data.getDataPath()) / support.urdf
    body = bullet.load_urdf(urdf, fixed=True)
    T_link = bullet.get_link_pose(body)
    return [SceneItem(kind="support", mesh_path=v.mesh_path, pose=T_link @ v.T_link_visual,
                      scale=v.scale, body_id=body, rgba=v.rgba) for v in urdf_visuals(urdf)]


@functools.lru_cache(maxsize=1024)
def _distractor_radius(urdf: Path) -> float:
    """Bounding radius (m) about the link origin of a random_urdfs shape (its COM frame)."""
    radius = 0.0
    for v in urdf_visuals(urdf):
        verts = np.concatenate(read_parts(v.mesh_path)) * np.asarray(v.scale)
        verts = verts @ v.T_link_visual[:3, :3].T + v.T_link_visual[:3, 3]
        radius = max(radius, float(np.linalg.norm(verts, axis=1).max()))
    return radius


def draw_object_count(rng: np.random.Generator, cfg: SceneConfig, available: int) -> int:
    """How many objects a drop uses, uniform in ``cfg.objects_per_scene`` clipped to the
    ``available`` objects: the first draw of every attempt."""
    lo, hi = cfg.objects_per_scene
    return int(rng.integers(min(lo, available), min(hi, available) + 1))


def _attempt(bullet: Bullet, objects: list[ObjectSpec], cfg: SceneConfig,
             rng: np.random.Generator) -> tuple[list[SceneItem], str | None]:
    """One drop; returns the items and None if stable, else the reason it is not."""
    support = SUPPORTS[cfg.support]
    bullet.reset()
    items = _support_items(bullet, support)

    n_obj = draw_object_count(rng, cfg, len(objects))
    chosen = [objects[i] for i in rng.choice(len(objects), size=n_obj, replace=False)]
    n_dis = int(rng.integers(cfg.distractors[0], cfg.distractors[1] + 1))
    dis_urdfs = [_distractor_urdf(int(i)) for i in rng.choice(N_RANDOM_URDFS, size=n_dis, replace=False)]

    # Bodies drop in a random order, objects and distractors mixed.
    radii = np.array([bullet.hulls(s).radius * s.scale for s in chosen]
                     + [_distractor_radius(u) for u in dis_urdfs])
    n = len(radii)
    order = rng.permutation(n)
    rots = random_rotations(rng, n)
    half = np.asarray(cfg.drop_extent) / 2
    xy = rng.uniform(-half, half, size=(n, 2))
    z = np.empty(n)
    z[order] = stack_spheres(xy[order], radii[order], support.surface_z + cfg.drop_height, cfg.drop_gap)

    bodies = []
    for k in range(n):
        T_body = np.eye(4)
        T_body[:3, :3] = rots[k]
        T_body[:3, 3] = [xy[k, 0], xy[k, 1], z[k]]
        if k < n_obj:
            spec = chosen[k]
            T_mesh = T_body @ invert_rigid(bullet.mesh_body_frame(spec))
            body = bullet.add_mesh_body(spec, T_mesh)
        else:
            body = bullet.load_urdf(dis_urdfs[k - n_obj], T_body)
        bodies.append(body)

    names = [s.name for s in chosen] + [u.stem for u in dis_urdfs]
    reason = _settle(bullet, bodies, names, cfg, support)

    for k, body in enumerate(bodies):
        if k < n_obj:
            spec = chosen[k]
            items.append(SceneItem(kind="object", mesh_path=Path(spec.mesh_path), pose=bullet.get_mesh_pose(body),
                                   scale=(spec.scale,) * 3, spec=spec, body_id=body))
        else:
            T_link = bullet.get_link_pose(body)
            items += [SceneItem(kind="distractor", mesh_path=v.mesh_path, pose=T_link @ v.T_link_visual,
                                scale=v.scale, body_id=body, rgba=v.rgba)
                      for v in urdf_visuals(dis_urdfs[k - n_obj])]
    return items, reason


def _settle(bullet: Bullet, bodies: list[int], names: list[str], cfg: SceneConfig,
            support: Support) -> str | None:
    """Step until all bodies rest for ``rest_checks`` checks; None when the result is stable."""
    steps = max(1, int(round(cfg.check_interval / bullet.physics.time_step)))
    n_checks = max(1, int(np.ceil(cfg.settle_seconds / (steps * bullet.physics.time_step))))
    quiet = 0
    for _ in range(n_checks):
        bullet.step(steps)
        pos = bullet.positions(bodies)
        low = pos[:, 2] < support.surface_z - cfg.floor_tolerance
        if low.any():                       # fell off the support: no use waiting
            return f"{names[int(np.argmax(low))]} fell below the support surface"
        lin, ang = bullet.velocities(bodies)
        rest = ((np.linalg.norm(lin, axis=1) < cfg.max_linear_velocity)
                & (np.linalg.norm(ang, axis=1) < cfg.max_angular_velocity))
        quiet = quiet + 1 if rest.all() else 0
        if quiet >= cfg.rest_checks:
            break
    else:
        moving = [n for n, r in zip(names, rest) if not r]
        return f"{', '.join(moving)} still moving after settle_seconds={cfg.settle_seconds}"
    outside = np.any(np.abs(pos[:, :2]) > np.asarray(support.half_extent), axis=1)
    if outside.any():
        return f"{names[int(np.argmax(outside))]} came to rest outside the {cfg.support}"
    return None


def build_scene(bullet: Bullet, objects: list[ObjectSpec], cfg: SceneConfig,
                rng: np.random.Generator) -> SceneState:
    """Build a settled scene in ``bullet`` (reset first); its bodies stay alive in the client.

    Returns the support, object and distractor items with their world poses and body ids, and
    the number of attempts it took. Raises :class:`SceneError` without objects or when no
    attempt out of ``cfg.max_attempts`` came to a stable rest.
    """
    if not objects:
        raise SceneError("build_scene needs at least one object; the object list is empty")
    reason = None
    for attempt in range(1, cfg.max_attempts + 1):
        items, reason = _attempt(bullet, list(objects), cfg, rng)
        if reason is None:
            return SceneState(items=items, attempts=attempt)
    raise SceneError(f"no stable scene on '{cfg.support}' after max_attempts={cfg.max_attempts} drops "
                     f"(objects_per_scene={cfg.objects_per_scene}, distractors={cfg.distractors}); "
                     f"last attempt: {reason}. Try fewer objects, a larger settle_seconds or a "
                     f"smaller drop_extent")


def generate_scene(objects: list[ObjectSpec], cfg: SceneConfig,
                   seed: int | np.random.SeedSequence) -> SceneState:
    """One scene in a fresh DIRECT client, closed afterwards (``body_id`` then refers to it).

    Deterministic in (objects, cfg, seed): bit-identical poses in any process.
    """
    rng = np.random.default_rng(seed)
    with Bullet(cfg.physics) as bullet:
        return build_scene(bullet, objects, cfg, rng)
