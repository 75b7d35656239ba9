"""The pick-from-clutter task: which grasps are valid, how a pick runs, how it is judged.

Kept apart from the robot (:mod:`sim.grasp.robot`) and the PyBullet wrapper (:mod:`sim.scene.bullet`), in
the manner of panda-gym's ``Task``: the environment (:mod:`sim.grasp.env`) owns a :class:`Bullet`,
a robot and a :class:`PickTask`, and asks the task to build the pile, to plan a grasp from
what the agent believes, to execute it with the robot and to judge the result.

Frames. World: metres, z up, the tray centred on the origin (:mod:`sim.scene.builder`).  An object's
*model frame* is its mesh frame (:func:`sim.scene.objects.load_mesh`, the frame of the BOP models
that datagen writes with its default ``frame="mesh"``).  Grasps follow :mod:`sim.grasp.gripper`:
(4, 4) TCP poses, +z approaching, x closing.

Planning (:meth:`PickTask.plan`): the target's grasp set moved by the *estimated* object pose,
then the grasps that approach more than ``max_approach_angle_deg`` from straight down, whose
hand boxes (swept back to the pre-grasp) would hit the scene *as observed* - the depth point
cloud without the target's own mask pixels - or reach below the tray floor, or that the robot
cannot reach, or whose open finger pads hold none of the target's own observed points (a grasp
on a handle that the estimate put where nothing is seen), are dropped; the best remaining one
(grasp-set score, then verticality) is run, after a local refinement: it is moved by the
translation that aligns the estimated model's camera-facing surface near its pads with the
target's observed points there (:func:`refine_grasp_offset`, at most ``refine_shift``), since
a narrow pinch is lost to a few millimetres of error at a handle or rim that the pose's
overall fit does not show.  Suction grasps are instead re-seated on the target's observed
surface (:func:`sim.grasp.suction.seat_on_observed`): those whose observed patch, or one
within ``seat_shift`` of it, passes the seal test run first, squared to that patch; the
bellows take up neither a rim over an edge nor a tilt, which is what a few millimetres and
degrees of pose error make of a grasp placed by the estimate.

Execution (:meth:`PickTask.execute`): pre-grasp ``pregrasp_distance`` back along the approach
(the floating hand is put there, the arm moves there), approach, close, lift ``lift_height``
along world +z, hold ``hold_seconds``.  Outcome: ``"success"`` when the target, and no other
object, is above its start by at least half the lift and touched by the hand throughout the
hold; else one of :data:`FAILURES`.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from rede.core.config import ConfigError, require
from rede.core.transforms import translate
from sim.grasp.clouds import body_box_points
from sim.grasp.grasps import GraspSet
from sim.grasp.gripper import MAX_WIDTH, GripperGeometry
from sim.grasp.hand_checks import (
    approach_angles,
    hand_below,
    hand_hits_points,
    points_between_pads,
    rank_grasps,
    refine_grasp_offset,
)
from sim.scene.builder import SUPPORTS, SceneConfig, build_scene
from sim.scene.bullet import Bullet
from sim.scene.objects import ObjectSpec
from sim.scene.scene_state import SceneItem, SceneState

FAILURES = ("no_valid_grasp", "collision_on_approach", "missed", "slipped", "wrong_object",
            "no_seal", "dropped")
OUTCOMES = ("success",) + FAILURES


@dataclass
class PickConfig:
    """How a pick is planned and executed."""
    max_approach_angle_deg: float = field(default=40.0, metadata={
        "help": "largest angle between a grasp's approach and straight down, degrees (oracle "
                "picks from 30-45 degrees succeeded 66 % of the time, from below 30 degrees "
                "96 %)"})
    pregrasp_distance: float = field(default=0.1, metadata={
        "help": "the pre-grasp is this far back along the approach, m"})
    lift_height: float = field(default=0.2, metadata={"help": "lift after closing, m"})
    hold_seconds: float = field(default=1.0, metadata={"help": "hold after the lift, s"})
    close_force: float = field(default=40.0, metadata={"help": "finger closing force, N"})
    collision_margin: float = field(default=0.0, metadata={
        "help": "clearance, m, the hand boxes keep from observed scene points (0 suits the "
                "env's exact depth; 3 mm kept more objects in the tray for the same success "
                "rate; raise it with depth_noise)"})
    floor_clearance: float = field(default=0.002, metadata={
        "help": "clearance, m, the hand boxes keep above the tray floor"})
    floor_band: float = field(default=0.006, metadata={
        "help": "observed points less than this (m) above the tray floor are taken for the floor "
                "(its depth noise included) and left out of the collision check: the hand's "
                "floor_clearance already keeps it off the floor"})
    cloud_voxel: float = field(default=0.004, metadata={
        "help": "voxel size, m, the observed point cloud is thinned to for collision checks"})
    mask_dilation_px: int = field(default=2, metadata={
        "help": "the target's mask is grown by this many pixels before its points are removed"})
    target_clearance: float = field(default=0.006, metadata={
        "help": "observed points this close (m) to the target's surface at its believed pose "
                "are the target's (its grasps are already clear of it)"})
    approach_tolerance: float = field(default=0.01, metadata={
        "help": "an approach ending farther than this (m) from the grasp was blocked"})
    open_margin: float = field(default=0.03, metadata={
        "help": "the fingers open to the grasp's width plus this, m (capped at the full "
                "opening); a grasp without a known width opens fully"})
    approach_variants: int = field(default=48, metadata={
        "help": "each verified grasp also counts turned about its closing axis to this many "
                "evenly spaced approaches (same contacts), those clear of the object (0: off)"})
    variant_score: float = field(default=0.9, metadata={
        "help": "score factor of those turned variants (verified grasps rank first)"})
    max_reach_checks: int = field(default=16, metadata={
        "help": "most candidates checked for reachability (arm IK) per pick"})
    settle_seconds: float = field(default=1.5, metadata={
        "help": "simulated seconds the pile may take to come to rest after a pick"})
    min_support_points: int = field(default=3, metadata={
        "help": "a grasp is 'supported' when at least this many of the target's observed "
                "points (its visible mask, back-projected) lie between the open finger pads "
                "(0: no check).  A pose turned about a near-symmetry (a mug about its axis) "
                "puts handle grasps where nothing is seen"})
    require_support: bool = field(default=True, metadata={
        "help": "run only supported grasps (else they merely rank first)"})
    support_voxel: float = field(default=0.002, metadata={
        "help": "the target's observed points are thinned to one per this voxel, m"})
    refine_shift: float = field(default=0.006, metadata={
        "help": "local grasp refinement: the chosen grasp may move by up to this much (m) to "
                "align the estimated model's camera-facing surface near the pads with the "
                "target's observed points there (0: off; see refine_grasp_offset)"})
    refine_region: float = field(default=0.01, metadata={
        "help": "local grasp refinement: observed points within this margin (m) of the pads' "
                "box take part"})
    refine_pair_distance: float = field(default=0.005, metadata={
        "help": "local grasp refinement: observed / model point pairs farther apart (m) are "
                "left out"})
    refine_min_points: int = field(default=10, metadata={
        "help": "local grasp refinement: fewer observed points near the pads leave the grasp "
                "as it is"})
    refine_surface_points: int = field(default=20000, metadata={
        "help": "local grasp refinement: model surface samples (with normals) per object"})

    def __post_init__(self):
        if not 0 < self.max_approach_angle_deg <= 180:
            raise ConfigError(f"max_approach_angle_deg must be in (0, 180], got "
                              f"{self.max_approach_angle_deg!r}")
        require(self, "positive", "pregrasp_distance", "lift_height", "close_force", "cloud_voxel",
                "floor_band", "approach_tolerance", "settle_seconds", "refine_pair_distance",
                "refine_surface_points")
        require(self, "non_negative", "hold_seconds", "collision_margin", "floor_clearance",
                "mask_dilation_px", "target_clearance", "min_support_points", "support_voxel",
                "refine_shift", "refine_region", "refine_min_points")
        require(self, "count", "approach_variants")
        require(self, "fraction", "variant_score")
        require(self, "count1", "max_reach_checks")


# ----------------------------------------------------------------------- results

@dataclass
class Plan:
    """What planning chose: the grasp (or None), the finger opening for it (m), and how many
    candidates each filter left."""
    T_world_grasp: np.ndarray | None
    counts: dict
    width: float = MAX_WIDTH
    effector: str = "jaw"


@dataclass
class PickResult:
    outcome: str                        # one of OUTCOMES
    lifted: list[int]                   # obj_ids above their start at the end of the hold
    sim_seconds: float = 0.0
    wall_seconds: float = 0.0


# ----------------------------------------------------------------------- the task

class PickTask:
    """The objects in the tray, their grasp sets, and the rules of a pick.

    ``objects`` the object set (specs keyed by ``obj_id`` inside: every object that may go
    into a pile), ``grasp_sets`` {obj_id: :class:`GraspSet`} of the Panda hand in each
    object's mesh frame, as planning uses them (see :func:`prepare_grasp_sets`);
    ``suction_sets`` the same for the suction cup of ``suction``
    (:class:`sim.grasp.suction.SuctionConfig`).  An object without grasps is clutter.  A
    suction grasp whose weight lever the cup cannot hold is left out, the others rank by
    score times exp(-lever / ``lever_scale``).
    """

    def __init__(self, bullet: Bullet, objects: list[ObjectSpec], grasp_sets: dict[int, GraspSet],
                 scene_cfg: SceneConfig, cfg: PickConfig | None = None,
                 suction_sets: dict[int, GraspSet] | None = None, suction=None):
        if scene_cfg.support != "tray":
            raise ConfigError(f"the pick task needs support='tray', got {scene_cfg.support!r}")
        self.bullet, self.scene_cfg = bullet, scene_cfg
        self.cfg = cfg or PickConfig()
        self.specs = {s.obj_id: s for s in objects}
        self.grasp_sets = grasp_sets
        self.support = SUPPORTS[scene_cfg.support]
        self.gripper = GripperGeometry()
        self.sets = {"jaw": grasp_sets, "suction": suction_sets or {}}
        from sim.grasp.suction import SuctionConfig, SuctionGeometry
        self.suction = suction or SuctionConfig()
        self.geometries = {"jaw": self.gripper, "suction": SuctionGeometry.from_config(self.suction)}
        self.centers = {s.obj_id: bullet.mesh_body_frame(s)[:3, 3] for s in objects
                        if s.obj_id in self.sets["suction"]}   # centres of mass, mesh frame
        self.state: SceneState | None = None
        self.bodies: dict[int, int] = {}           # obj_id -> body id, objects in the tray
        self.initial_ids: list[int] = []
        self.reach_tolerance = 0.005             # m, IK residual of a reachable arm pose

    # ---- scene
    def reset(self, rng: np.random.Generator) -> SceneState:
        """Build a settled pile (:func:`sim.scene.builder.build_scene`) and track its objects."""
        self.state = build_scene(self.bullet, list(self.specs.values()), self.scene_cfg, rng)
        self.bodies = {it.spec.obj_id: it.body_id for it in self.state.objects}
        self.initial_ids = list(self.bodies)
        self.tray_body = next(it.body_id for it in self.state.items if it.kind == "support")
        walls = body_box_points(self.bullet.client, self.tray_body)
        self.tray_points = walls[walls[:, 2] > self.support.surface_z + 1e-3]   # floor: hand_below
        return self.state

    @property
    def object_ids(self) -> list[int]:
        """obj_ids of the objects still in the tray, in pile order."""
        return list(self.bodies)

    def true_pose(self, obj_id: int) -> np.ndarray:
        """(4, 4) T_world_model of an object in the tray (model frame = mesh frame)."""
        return self.bullet.get_mesh_pose(self.bodies[obj_id])

    def items(self) -> list[SceneItem]:
        """Support items and the objects still in the tray at their current poses."""
        out = [it for it in self.state.items if it.kind != "object"]
        for it in self.state.objects:
            oid = it.spec.obj_id
            if oid in self.bodies:
                out.append(SceneItem(kind="object", mesh_path=it.mesh_path, pose=self.true_pose(oid),
                                     scale=it.scale, spec=it.spec, body_id=it.body_id))
        return out

    def remove(self, obj_id: int) -> None:
        self.bullet.remove_body(self.bodies.pop(obj_id))

    def settle(self, max_seconds: float | None = None) -> list[int]:
        """Step until the objects rest (or ``max_seconds``); remove and return the obj_ids of
        objects that left the tray (below its floor or outside its footprint)."""
        b, cfg = self.bullet, self.scene_cfg
        max_seconds = self.cfg.settle_seconds if max_seconds is None else max_seconds
        ids = self.object_ids
        if ids:
            bodies = [self.bodies[i] for i in ids]
            n = max(1, int(round(cfg.check_interval / b.physics.time_step)))
            for _ in range(max(1, int(max_seconds / (n * b.physics.time_step)))):
                b.step(n)
                lin, ang = b.velocities(bodies)
                if (np.linalg.norm(lin, axis=1) < cfg.max_linear_velocity).all() and \
                        (np.linalg.norm(ang, axis=1) < cfg.max_angular_velocity).all():
                    break
        gone = []
        for oid in ids:
            p = b.positions([self.bodies[oid]])[0]
            if p[2] < self.support.surface_z - cfg.floor_tolerance or \
                    np.any(np.abs(p[:2]) > np.asarray(self.support.half_extent) + 0.02):
                self.remove(oid)
                gone.append(oid)
        return gone

    # ---- planning
    def candidates(self, obj_id: int, T_world_obj: np.ndarray, effector: str = "jaw"
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The ``effector``'s grasp set of ``obj_id`` placed at the (believed) pose (4, 4):
        world grasps (G, 4, 4), their scores (G,) and finger openings (G,) m (for the cup:
        its rim diameter)."""
        gs = self.sets[effector].get(obj_id)
        if gs is None or not len(gs):
            return np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0)
        T = np.asarray(T_world_obj, float) @ gs.T_obj_grasp
        scores = np.asarray(gs.scores, float)
        if effector == "suction":
            # a cup holds best near the centre of mass: the weight's lever peels the rim
            com = T_world_obj[:3, :3] @ self.centers[obj_id] + T_world_obj[:3, 3]
            lever = np.linalg.norm(T[:, :2, 3] - com[:2], axis=1)
            ok = lever <= self.suction.max_lever(self.specs[obj_id].mass)
            scores = scores * np.exp(-lever / self.suction.lever_scale)
            return T[ok], scores[ok], np.asarray(gs.widths, float)[ok]
        opening = np.minimum(np.asarray(gs.widths, float) + self.cfg.open_margin, MAX_WIDTH)
        return T, scores, opening

    def plan(self, T_world_grasps: np.ndarray, scores: np.ndarray, cloud: np.ndarray,
             robot=None, widths=None, target_cloud: np.ndarray | None = None,
             target_surface: tuple[np.ndarray, np.ndarray] | None = None,
             camera: np.ndarray | None = None, effector: str = "jaw") -> Plan:
        """Filter candidate grasps (G, 4, 4) against the observed ``cloud`` (N, 3) (the scene
        without the target) and the tray's known walls, and pick the best one (see the module
        docstring); the arm (``robot`` with ``solve``) must reach the grasp, its pre-grasp and
        its lift.  With the target's own observed points ``target_cloud`` (M, 3), only the
        grasps whose open pads hold at least ``min_support_points`` of them are kept
        (``require_support``; else they rank first).  With the estimated model's surface
        ``target_surface`` (points (S, 3), outward normals (S, 3), world frame, at the
        estimated pose) and the ``camera`` position (3,) too, the chosen grasp is moved by
        :func:`refine_grasp_offset` (``refine_shift``), unless the moved hand would hit the
        scene; ``counts["refined_mm"]`` says by how much.  ``effector`` "suction" checks the
        cup's boxes instead of the hand's and, with ``target_cloud``, runs first the grasps
        re-seated on the observed surface (:meth:`_seat_suction`; ``counts["observed_seal"]``)."""
        cfg = self.cfg
        gripper = self.geometries[effector]
        if effector == "suction":
            target_surface = None
        cloud = np.asarray(cloud, float).reshape(-1, 3)
        cloud = np.concatenate([cloud[cloud[:, 2] > self.support.surface_z + cfg.floor_band],
                                self.tray_points])
        T = np.asarray(T_world_grasps, float).reshape(-1, 4, 4)
        W = np.broadcast_to(np.asarray(MAX_WIDTH if widths is None else widths, float), (len(T),))
        counts = {"candidates": int(len(T))}
        max_angle = self.suction.max_approach_angle_deg if effector == "suction" \
            else cfg.max_approach_angle_deg
        ok = approach_angles(T) <= np.radians(max_angle)
        margin = cfg.collision_margin + (self.suction.collision_margin if effector == "suction"
                                         else 0.0)
        counts["vertical"] = int(ok.sum())
        floor = self.support.surface_z + cfg.floor_clearance
        ok[ok] &= ~hand_below(T[ok], floor, gripper, W[ok])
        counts["above_floor"] = int(ok.sum())
        ok[ok] &= ~hand_hits_points(T[ok], cloud, gripper, W[ok],
                                    cfg.pregrasp_distance, margin)
        counts["collision_free"] = int(ok.sum())
        idx = np.flatnonzero(ok)
        supported = None
        if target_cloud is not None and cfg.min_support_points > 0:
            supported = points_between_pads(T[idx], target_cloud, gripper, W[idx]) \
                >= cfg.min_support_points
            counts["supported"] = int(supported.sum())
            if cfg.require_support:
                idx, supported = idx[supported], None
        idx = idx[rank_grasps(T[idx], np.asarray(scores)[idx], supported)]
        seated: dict[int, np.ndarray] = {}
        if effector == "suction" and target_cloud is not None and self.suction.observed_seal:
            need = cfg.max_reach_checks if robot is not None and hasattr(robot, "solve") else 1
            idx = self._seat_suction(idx, T, target_cloud, cloud, gripper, max_angle, floor,
                                     margin, seated, counts, need)

        def refined(i: int) -> np.ndarray:
            if i in seated:
                return seated[i]
            if target_surface is None or camera is None or target_cloud is None \
                    or cfg.refine_shift <= 0:
                return T[i]
            delta = refine_grasp_offset(T[i], target_cloud, target_surface[0], target_surface[1],
                                        camera, gripper, float(W[i]), cfg.refine_region,
                                        cfg.refine_pair_distance, cfg.refine_shift,
                                        cfg.refine_min_points)
            moved = translate(T[i], world=delta)
            if hand_below(moved[None], floor, gripper, W[i])[0] or hand_hits_points(
                    moved[None], cloud, gripper, W[i], cfg.pregrasp_distance,
                    cfg.collision_margin)[0]:
                delta, moved = np.zeros(3), T[i]
            counts["refined_mm"] = round(float(np.linalg.norm(delta)) * 1000, 2)
            return moved

        if robot is None or not hasattr(robot, "solve"):          # the floating hand
            return Plan(refined(idx[0]), counts, float(W[idx[0]]), effector) if len(idx) \
                else Plan(None, counts, effector=effector)
        for i in idx[:cfg.max_reach_checks]:
            goal, _, err = robot.solve(refined(i), allow_flip=True)   # the twin the arm fits
            pre = translate(goal, local=(0, 0, -cfg.pregrasp_distance))
            lift = translate(goal, world=(0, 0, cfg.lift_height))
            if err <= self.reach_tolerance and all(
                    robot.can_reach(p, self.reach_tolerance, allow_flip=False) for p in (pre, lift)):
                return Plan(goal, counts, float(W[i]), effector)
        return Plan(None, counts)

    def _seat_suction(self, idx: np.ndarray, T: np.ndarray, target_cloud: np.ndarray,
                      cloud: np.ndarray, cup, max_angle_deg: float, floor: float,
                      margin: float, seated: dict, counts: dict, need: int) -> np.ndarray:
        """The ranked suction candidates ``idx`` with those that seal on the target's observed
        surface first, in their order: up to ``need`` of the first ``seal_checks`` (one for
        the floating cup, ``max_reach_checks`` for the arm) are re-seated by
        :func:`sim.grasp.suction.seat_on_observed` (the re-seated grasp must still pass the
        approach, floor and collision checks); their poses go into ``seated`` (index ->
        (4, 4)), ``counts["observed_seal"]`` says how many.  The others follow unchanged, as
        a fallback."""
        from sim.grasp.suction import seat_on_observed
        s = self.suction
        found = []
        for i in idx[:s.seal_checks]:
            moved = seat_on_observed(T[i], target_cloud, s.radius, s.flatness,
                                     np.radians(s.max_normal_angle_deg), s.sectors,
                                     s.observed_window, max_shift=s.seat_shift)
            if moved is None or approach_angles(moved[None])[0] > np.radians(max_angle_deg) \
                    or hand_below(moved[None], floor, cup)[0] \
                    or hand_hits_points(moved[None], cloud, cup, cup.width,
                                        self.cfg.pregrasp_distance, margin)[0]:
                continue
            seated[int(i)] = moved
            found.append(int(i))
            if len(found) >= need:
                break
        counts["observed_seal"] = len(found)
        rest = [int(i) for i in idx if int(i) not in seated]
        return np.asarray(found + rest, int)

    # ---- execution
    def _touching(self, robot, obj_id: int) -> bool:
        return robot.in_contact_with(self.bodies[obj_id])

    def _in_collision(self, robot) -> bool:
        c = self.bullet.client
        others = [self.tray_body] + list(self.bodies.values())
        return any(c.getClosestPoints(robot.body, b, 0.0) for b in others)

    def execute(self, robot, T_world_grasp: np.ndarray, target: int,
                width: float = MAX_WIDTH) -> PickResult:
        """Run the pick with ``robot`` (a :class:`~sim.grasp.robot.FloatingHand` or
        :class:`~sim.grasp.robot.PandaArm`), fingers opened ``width`` apart; the target is removed
        from the tray on success.  The caller moves the robot away afterwards."""
        t_wall, t_sim = time.perf_counter(), self.bullet.time
        cfg, b = self.cfg, self.bullet
        T_grasp = np.asarray(T_world_grasp, float)
        T_pre = translate(T_grasp, local=(0, 0, -cfg.pregrasp_distance))
        z0 = {oid: b.positions([body])[0, 2] for oid, body in self.bodies.items()}

        names = getattr(robot, "failure_names", {})       # the cup: no_seal, dropped

        def done(outcome: str, lifted=()) -> PickResult:
            outcome = names.get(outcome, outcome)
            return PickResult(outcome, list(lifted), b.time - t_sim, time.perf_counter() - t_wall)

        speed = robot.speed * robot.dt
        steps = lambda dist: int(2 * dist / speed) + 120        # noqa: E731
        if hasattr(robot, "reset") and not hasattr(robot, "solve"):     # floating effectors
            robot.reset(T_pre, width)
        else:
            robot.open(width)
            dist = float(np.linalg.norm(robot.tcp_pose()[:3, 3] - T_pre[:3, 3]))
            robot.move_tcp(T_pre, max_steps=steps(dist) + 240, allow_flip=False)
        if self._in_collision(robot):
            return done("collision_on_approach")
        robot.move_tcp(T_grasp, max_steps=steps(cfg.pregrasp_distance), tol=0.002)
        slack = getattr(robot, "approach_slack", 0.0)      # the cup: its bellows' stroke
        if np.linalg.norm(robot.tcp_pose()[:3, 3] - T_grasp[:3, 3]) > cfg.approach_tolerance + slack:
            return done("collision_on_approach")
        robot.close(cfg.close_force)
        grasped = all(robot.fingers_in_contact_with(self.bodies[target]))
        T_lift = translate(robot.tcp_pose(), world=(0, 0, cfg.lift_height))
        robot.move_tcp(T_lift, max_steps=steps(cfg.lift_height))

        def lifted() -> list[int]:
            return [oid for oid, body in self.bodies.items()
                    if b.positions([body])[0, 2] - z0[oid] >= cfg.lift_height / 2]

        held = True
        hold, check = int(round(cfg.hold_seconds / b.physics.time_step)), 30
        for k in range(0, hold + 1, check):
            up = lifted()
            if target not in up or not self._touching(robot, target):
                held = False
                break
            if k < hold:
                b.step(min(check, hold - k))
        up = lifted()
        if any(oid != target for oid in up):
            return done("wrong_object", up)
        if held and target in up:
            if hasattr(robot, "release"):
                robot.release()
            self.remove(target)
            return done("success", up)
        return done("slipped" if grasped else "missed", up)
