"""Which grasps can pick an object at rest: grasp sets turned about the closing axis, the
object's resting poses (trimesh's stable poses), the fraction of them a grasp set can pick
with a vertical-enough approach, and the suction set's reach-checked expansion."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from sim.grasp.grasps import GraspSet
from sim.grasp.gripper import MAX_WIDTH
from sim.grasp.hand_checks import approach_angles, hand_below
from sim.scene.objects import ObjectSpec

if TYPE_CHECKING:
    from sim.grasp.task import PickConfig


def turn_about_closing_axis(T_obj_grasp: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """Grasps (G, 4, 4) turned about their own closing axis x by each of ``angles`` (A,) rad:
    (G, A, 4, 4), same contacts, other approach directions."""
    c, s = np.cos(angles), np.sin(angles)
    Rx = np.zeros((len(angles), 4, 4))
    Rx[:, 0, 0], Rx[:, 3, 3] = 1.0, 1.0
    Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = c, -s, s, c
    return np.asarray(T_obj_grasp, float)[:, None] @ Rx[None]


def expand_grasp_set(gs: GraspSet, mesh, n_angles: int, score_factor: float = 0.9,
                     approach: float = 0.1, margin: float = 0.002, open_margin: float = 0.03
                     ) -> GraspSet:
    """``gs`` plus its grasps turned about their closing axes to ``n_angles`` evenly spaced
    approaches (:func:`turn_about_closing_axis`) whose opened hand, swept back ``approach``
    m, stays clear of ``mesh`` (:func:`sim.grasp.antipodal.filter_collision`); the variants score
    ``score_factor`` times their parent.  Verified grasps first."""
    if n_angles < 1 or not len(gs):
        return gs
    from sim.grasp.antipodal import filter_collision
    angles = np.arange(1, n_angles) * (2 * np.pi / n_angles)
    T = turn_about_closing_axis(gs.T_obj_grasp, angles).reshape(-1, 4, 4)
    w = np.repeat(gs.widths, len(angles))
    sc = np.repeat(gs.scores, len(angles)) * score_factor
    free = np.zeros(len(T), bool)
    for opening in np.unique(np.round(np.minimum(w + open_margin, MAX_WIDTH), 3)):
        sel = np.isclose(np.round(np.minimum(w + open_margin, MAX_WIDTH), 3), opening)
        free[sel] = filter_collision(T[sel], mesh, width=float(opening), approach=approach,
                                     margin=margin)
    return GraspSet(np.concatenate([gs.T_obj_grasp, T[free]]), np.concatenate([gs.widths, w[free]]),
                    np.concatenate([gs.scores, sc[free]]),
                    dict(gs.stats, variants=int(free.sum())))


def resting_poses(mesh, min_probability: float = 0.02) -> tuple[np.ndarray, np.ndarray]:
    """The resting poses of ``mesh`` alone on a floor (trimesh's quasi-static stable poses of
    its convex hull) at least ``min_probability`` likely: poses (P, 4, 4), probabilities (P,)."""
    import trimesh
    poses, prob = trimesh.poses.compute_stable_poses(mesh.convex_hull, n_samples=1)
    prob = np.asarray(prob, float)
    keep = prob >= min_probability
    return np.asarray(poses)[keep], prob[keep]


def pickable_poses(mesh, grasp_set: GraspSet, max_angle: float, floor_clearance: float = 0.002,
                   open_margin: float = 0.03, min_probability: float = 0.02,
                   gripper=None, rest: tuple[np.ndarray, np.ndarray] | None = None
                   ) -> tuple[np.ndarray, np.ndarray]:
    """The resting poses of ``mesh`` (:func:`resting_poses`, or ``rest`` when already
    computed): their probabilities (P,) and whether (P,) bool ``grasp_set`` has a grasp in
    each within ``max_angle`` rad of straight down whose effector (``gripper``, default the
    Panda hand's boxes) stays ``floor_clearance`` above the floor."""
    poses, prob = rest if rest is not None else resting_poses(mesh, min_probability)
    ok = np.zeros(len(prob), bool)
    if not len(grasp_set):
        return prob, ok
    opening = np.minimum(np.asarray(grasp_set.widths) + open_margin, MAX_WIDTH)
    for k, T in enumerate(poses):
        G = T @ grasp_set.T_obj_grasp
        good = (approach_angles(G) <= max_angle) & ~hand_below(G, floor_clearance, gripper,
                                                                width=opening)
        ok[k] = bool(good.any())
    return prob, ok


def pickable_fraction(mesh, grasp_set: GraspSet, max_angle: float, floor_clearance: float = 0.002,
                      open_margin: float = 0.03, min_probability: float = 0.02,
                      gripper=None) -> float:
    """Probability mass of the resting poses of ``mesh`` in which ``grasp_set`` can pick it
    (:func:`pickable_poses`): how often the object can be picked at all once the pile around
    it is gone."""
    prob, ok = pickable_poses(mesh, grasp_set, max_angle, floor_clearance, open_margin,
                              min_probability, gripper)
    return float((prob * ok).sum() / prob.sum()) if prob.sum() > 0 else 0.0


def prepare_grasp_sets(objects: list[ObjectSpec], grasp_sets: dict[int, GraspSet],
                       cfg: PickConfig) -> dict[int, GraspSet]:
    """The grasp sets planning uses: each verified set with its turned variants
    (:func:`expand_grasp_set`, ``cfg.approach_variants``)."""
    from sim.scene.objects import load_mesh
    if cfg.approach_variants < 1:
        return dict(grasp_sets)
    return {s.obj_id: expand_grasp_set(grasp_sets[s.obj_id], load_mesh(s), cfg.approach_variants,
                                       cfg.variant_score, cfg.pregrasp_distance,
                                       open_margin=cfg.open_margin) for s in objects}


def cup_stops_short(T_obj_grasp: np.ndarray, spec: ObjectSpec, radius: float,
                    physics=None, back: float = 0.05) -> np.ndarray:
    """How far (m) before each suction grasp (G, 4, 4) (mesh frame) a cup of rim ``radius``
    coming along its approach first meets the object's *collision* parts, the convex hulls the
    simulation uses (:meth:`sim.scene.bullet.Bullet.hulls` for ``physics``): (G,), negative when it
    would pass the grasp point.  Rays along the approach through the rim centre and four rim
    points, from ``back`` m behind it; no hit counts as ``-back``."""
    import trimesh

    from sim.grasp.antipodal import cast_rays
    from sim.scene.bullet import PhysicsConfig
    from sim.scene.hulls import load_hulls
    physics = physics or PhysicsConfig()
    hulls = load_hulls(spec.collision_path, spec.mesh_path, physics.hull_tolerance / float(spec.scale))
    parts = [trimesh.convex.convex_hull(np.asarray(v, float) * float(spec.scale)) for v in hulls.hulls]
    mesh = trimesh.util.concatenate(parts)
    T = np.asarray(T_obj_grasp, float).reshape(-1, 4, 4)
    rim = np.array([[0, 0, 0], [radius, 0, 0], [-radius, 0, 0], [0, radius, 0], [0, -radius, 0]])
    starts = np.einsum("gij,kj->gki", T[:, :3, :3], rim - [0, 0, back]) + T[:, None, :3, 3]
    dirs = np.broadcast_to(T[:, None, :3, 2], starts.shape)
    hit, points, _ = cast_rays(mesh, starts.reshape(-1, 3), dirs.reshape(-1, 3), 2 * back)
    dist = np.where(hit, np.linalg.norm(points - starts.reshape(-1, 3), axis=1), 2 * back)
    return (back - dist.reshape(len(T), len(rim))).max(1)


def expand_suction_set(gs: GraspSet, spec: ObjectSpec, cfg, score_factor: float = 0.9,
                       approach: float = 0.1, seed: int = 0, physics=None) -> GraspSet:
    """``gs`` (verified suction grasps) plus those of ``cfg.candidates`` grasps of the
    object's mesh that pass the seal test with a rim ``cfg.candidate_margin`` wider
    (:func:`sim.grasp.suction.sample_suction_grasps`), whose cup, swept back ``approach``
    m, stays clear of the mesh and meets its collision hulls within the bellows' stroke
    (:func:`cup_stops_short`, ``physics``' hulls), scoring ``score_factor`` times the
    verified ones' mean; verified grasps first.  An object with no verified grasp gets none
    (its seals did not survive the lifts)."""
    import zlib

    from sim.grasp.antipodal import filter_collision
    from sim.grasp.grasps import _dense_surface
    from sim.grasp.suction import SuctionGeometry, sample_suction_grasps
    from sim.scene.objects import load_mesh
    if cfg.candidates < 1 or not len(gs):
        return gs
    rng = np.random.default_rng([int(seed), zlib.crc32(spec.name.encode()), 7])
    mesh = load_mesh(spec)
    from dataclasses import replace
    wide = replace(cfg, radius=cfg.radius + cfg.candidate_margin)
    T, _ = sample_suction_grasps(mesh, cfg.candidates, rng, wide, _dense_surface(spec))
    w = np.full(len(T), 2 * cfg.radius)
    free = filter_collision(T, mesh, SuctionGeometry.from_config(cfg), approach=approach,
                            margin=0.002)
    if free.any():          # the simulated cup stops on the collision hulls: within reach?
        free[free] = cup_stops_short(T[free], spec, cfg.radius, physics) <= cfg.stroke - 0.003
    sc = np.full(int(free.sum()), float(np.mean(gs.scores)) * score_factor)
    return GraspSet(np.concatenate([gs.T_obj_grasp, T[free]]), np.concatenate([gs.widths, w[free]]),
                    np.concatenate([gs.scores, sc]), dict(gs.stats, variants=int(free.sum())))
