"""``rede/PickClutter-v0``: pick objects one by one out of a cluttered tray, given their poses.

A Gymnasium environment in panda-gym's layout: one :class:`~sim.scene.bullet.Bullet` (its own
PyBullet client, so vector envs get one client per env), a robot (:mod:`sim.grasp.robot`: the
floating Panda hand or the full arm) and a :class:`~sim.grasp.task.PickTask` (the pile, the grasp
sets, planning and judging picks).  Registered when :mod:`sim` is imported::

    env = gymnasium.make("rede/PickClutter-v0", objects_per_episode=(5, 5), robot="hand")

Episode. ``reset(seed=)`` drops ``objects_per_episode`` objects into the tray
(:func:`sim.scene.builder.build_scene`) and renders the first observation from an overhead camera
whose pose is drawn around straight-down per episode.  Each ``step`` is one pick attempt.

Observation (fixed shapes; ``N = objects_per_episode[1]``)::

    rgb          (H, W, 3) uint8
    depth        (H, W) float32, metres along the optical axis, 0 = no measurement
    masks        (N, H, W) uint8 visible-instance masks, row i for ids[i]
    ids          (N,) int64 obj_ids of the visible objects, padded with 0
    K            (3, 3) float32 intrinsics (YCB-Video's, scaled to W x H)
    camera_pose  (4, 4) float32 T_world_cam (OpenCV: x right, y down, z forward)

Action (a dict)::

    obj_id  int, the target
    pose    (4, 4) T_cam_model: the target's estimated pose, model frame -> camera frame;
            the model frame is the object's mesh frame (sim.scene.objects.load_mesh; datagen's
            default "mesh" model frame)
    score   float in [0, 1], optional (recorded only)
    kind    optional: 0 (default) ``pose`` is an object pose; 1 ``pose`` is a grasp (TCP pose
            in the camera frame, sim.grasp.gripper's convention), for model-free baselines

Step: the target's grasp set is moved by the pose, invalid grasps are filtered where the scene
is believed to be (:mod:`sim.grasp.task`), and so are those whose open finger pads hold none of the
target's observed points; the best one is moved onto the observed target near its pads
(:func:`sim.grasp.hand_checks.refine_grasp_offset`) and executed; reward 1 when the target and only it
is held above the tray through the hold.  ``info``: ``outcome`` ("success" or one of
:data:`sim.grasp.task.FAILURES`), ``success``, ``failure`` (None on success), ``adds`` (ADD-S of the
given pose against the truth, metres; None for a grasp action or an invalid pose),
``target``, ``plan`` (candidates left after each filter; ``refined_mm``: how far the
chosen grasp was moved), ``timing`` (simulated seconds; wall
seconds too with ``wall_clock_info``), ``objects_left``, ``removed`` and ``true_poses``
{obj_id: T_cam_model (4, 4)} of the objects in the tray - the ground truth, documented for
oracle pose sources (SceneReplica-style), never needed by a real agent.

A well-formed action with an unusable content (obj_id not in the tray, non-finite pose,
rotation not orthonormal) is a failed step (``no_valid_grasp``, reason in
``info["invalid_action"]``); an action of the wrong structure raises
:class:`InvalidActionError`.  Termination: the tray is empty.  Truncation:
``max_consecutive_failures`` failed picks in a row, or ``max_steps`` steps.

``render_mode="rgb_array"``: :meth:`render` draws the scene and the robot from a fixed oblique
viewing camera.

Processes.  The PyBullet client and the renderer's EGL context are made at the first
``reset`` in the process that runs the env, so ``gym.make_vec(..., vectorization_mode=
"async")`` gives each worker its own.  EGL does not survive ``fork``: a parent process that has
already rendered (an env of its own was reset) must start async workers with
``vector_kwargs={"context": "spawn"}`` (or "forkserver").
"""
from __future__ import annotations

import os
import time

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from rede.core.config import ConfigError, from_dict
from rede.core.transforms import invert_rigid
from sim.grasp.clouds import dilate, scene_cloud
from sim.grasp.env_config import (
    PARK,
    PARK_SUCTION,
    ROBOT_EFFECTORS,
    ZFAR,
    InvalidActionError,
    PickClutterConfig,
)
from sim.grasp.grasps import (
    GraspConfig,
    GraspSet,
    load_or_build_grasps,
    register_surface,
)
from sim.grasp.pickable import expand_suction_set, pickable_poses, prepare_grasp_sets, resting_poses
from sim.grasp.task import PickTask
from sim.grasp.views import _FixedCenter, overhead_camera, robot_items
from sim.scene.bullet import Bullet
from sim.scene.camera import CameraIntrinsics, look_at
from sim.scene.objects import (
    load_objects,
    sample_surface,
    sample_surface_points,
    select_objects,
)
from sim.scene.scene_state import SceneItem, SceneState

# ----------------------------------------------------------------------- helpers (pure)

def check_pose(T) -> str | None:
    """Why ``T`` is not a usable rigid transform (4, 4) (None when it is)."""
    T = np.asarray(T, float)
    if T.shape != (4, 4):
        return f"pose must be 4 x 4, got shape {T.shape}"
    if not np.all(np.isfinite(T)):
        return "pose has non-finite entries"
    if not np.allclose(T[3], (0, 0, 0, 1), atol=1e-6):
        return f"pose's last row must be (0, 0, 0, 1), got {T[3].tolist()}"
    R = T[:3, :3]
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > 1e-3 or np.linalg.det(R) < 0:
        return f"pose's rotation is not orthonormal with det +1 (|R^T R - I| = {err:.3g}, " \
               f"det = {np.linalg.det(R):.3g})"
    return None


def orthonormalize(R: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) nearest to an almost-orthonormal ``R`` (SVD)."""
    U, _, Vt = np.linalg.svd(R)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def adds_distance(T_est: np.ndarray, T_true: np.ndarray, points: np.ndarray) -> float:
    """ADD-S (m) of the estimate ``T_est`` (4, 4) against ``T_true`` (4, 4) over the model
    ``points`` (N, 3): :func:`rede.metrics.adds`, the one ADD-S of the project."""
    from rede.metrics import adds
    T_est, T_true = np.asarray(T_est, np.float64), np.asarray(T_true, np.float64)
    return float(adds(T_est[:3, :3], T_est[:3, 3], T_true[:3, :3], T_true[:3, 3],
                      np.asarray(points, np.float64)))


# ----------------------------------------------------------------------- the environment

class PickClutterEnv(gym.Env):
    """See the module docstring.  Keyword arguments are :class:`PickClutterConfig` fields
    (or ``config=PickClutterConfig(...)``)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, config: PickClutterConfig | dict | None = None,
                 render_mode: str | None = None, **overrides):
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ConfigError(f"render_mode must be one of {self.metadata['render_modes']}, "
                              f"got {render_mode!r}")
        if isinstance(config, PickClutterConfig):
            from rede.core.config import to_dict
            data = to_dict(config)
        else:
            data = dict(config or {})
        data.update(overrides)
        self.cfg = cfg = from_dict(PickClutterConfig, data, "PickClutterConfig")
        self.render_mode = render_mode

        objects = load_objects(cfg.objects)
        if cfg.object_names:
            objects = select_objects(objects, list(cfg.object_names))
        self.effectors = ROBOT_EFFECTORS[cfg.robot]
        sets = {e: {s.obj_id: load_or_build_grasps(s, self.grasp_config(e)) for s in objects}
                for e in self.effectors}
        if "jaw" in sets:
            sets["jaw"] = prepare_grasp_sets(objects, sets["jaw"], cfg.pick)
        if "suction" in sets:
            sets["suction"] = {s.obj_id: expand_suction_set(
                sets["suction"][s.obj_id], s, cfg.grasp.suction, cfg.pick.variant_score,
                cfg.pick.pregrasp_distance, cfg.grasp.seed, cfg.scene.physics) for s in objects}
        self.pickable_by_effector = self._pickable(objects, sets)
        self.pickable = {s.obj_id: self.pickable_by_effector["any"][s.obj_id] for s in objects}
        if cfg.object_filter == "all":
            targets = [s for s in objects]
        elif cfg.object_filter == "graspable":
            targets = [s for s in objects if any(len(sets[e][s.obj_id]) for e in sets)]
        else:
            targets = [s for s in objects if self.pickable[s.obj_id] >= cfg.min_pickable]
        if not targets:
            raise ConfigError(f"no object passes object_filter={cfg.object_filter!r} with robot "
                              f"{cfg.robot!r} (pickable fractions: {self.pickable}): nothing "
                              f"can be picked")
        self.target_ids = tuple(s.obj_id for s in targets)
        self.objects = objects if cfg.clutter else targets
        self.specs = {s.obj_id: s for s in self.objects}
        self.max_objects = cfg.objects_per_episode[1]
        self.max_steps = cfg.max_steps or 2 * self.max_objects
        self.intrinsics = CameraIntrinsics().scaled(cfg.width, cfg.height)
        empty = GraspSet(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0))
        self.effector_sets = {e: {s.obj_id: sets[e][s.obj_id] if s.obj_id in self.target_ids
                                  else empty for s in self.objects} for e in self.effectors}
        self.grasp_sets = self.effector_sets.get("jaw", {})

        H, W, N = cfg.height, cfg.width, self.max_objects
        max_id = max(self.specs)
        self.observation_space = spaces.Dict({
            "rgb": spaces.Box(0, 255, (H, W, 3), np.uint8),
            "depth": spaces.Box(0.0, ZFAR, (H, W), np.float32),
            "masks": spaces.Box(0, 1, (N, H, W), np.uint8),
            "ids": spaces.Box(0, max_id, (N,), np.int64),
            "K": spaces.Box(-1e5, 1e5, (3, 3), np.float32),
            "camera_pose": spaces.Box(-10.0, 10.0, (4, 4), np.float32),
        })
        low, high = np.full((4, 4), -1.0, np.float32), np.full((4, 4), 1.0, np.float32)
        low[:3, 3], high[:3, 3] = -5.0, 5.0          # a valid pose has (0, 0, 0, 1) below
        self.action_space = spaces.Dict({
            "obj_id": spaces.Discrete(max_id + 1),
            "pose": spaces.Box(low, high, dtype=np.float32),
            "score": spaces.Box(0.0, 1.0, (), np.float32),
            "kind": spaces.Discrete(2),
        })
        # created on first reset, in the process that runs the env (vector-env workers)
        self.bullet: Bullet | None = None
        self.robot = None
        self.robots: dict = {}
        self.task: PickTask | None = None
        self._renderer = None
        self._points: dict[int, np.ndarray] = {}
        self._dense: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._frames: list[np.ndarray] | None = None

    def grasp_config(self, effector: str) -> GraspConfig:
        """The grasp-set configuration of ``effector`` ("jaw" or "suction")."""
        from dataclasses import replace
        return replace(self.cfg.grasp, effector=effector)

    def _pickable(self, objects, sets) -> dict[str, dict[int, float]]:
        """Pickable fraction of each object per effector, and for "any" of them (a resting
        pose counts when one effector can pick it)."""
        from sim.grasp.grasps import effector_geometry
        from sim.scene.objects import load_mesh
        p = self.cfg.pick
        out: dict[str, dict[int, float]] = {e: {} for e in sets}
        out["any"] = {}
        for s in objects:
            mesh = load_mesh(s)
            rest = resting_poses(mesh)                   # once per object, for every effector
            prob, union = None, None
            for e in sets:
                angle = self.cfg.grasp.suction.max_approach_angle_deg if e == "suction" \
                    else p.max_approach_angle_deg
                pr, ok = pickable_poses(mesh, sets[e][s.obj_id], np.radians(angle),
                                        p.floor_clearance, 0.0 if e == "suction" else p.open_margin,
                                        gripper=effector_geometry(self.grasp_config(e)),
                                        rest=rest)
                out[e][s.obj_id] = float((pr * ok).sum() / pr.sum()) if pr.sum() > 0 else 0.0
                prob, union = pr, ok if union is None else (union | ok)
            out["any"][s.obj_id] = float((prob * union).sum() / prob.sum()) \
                if prob is not None and prob.sum() > 0 else 0.0
        return out

    # ---- life cycle
    def _ensure_sim(self) -> None:
        if self.bullet is not None:
            return
        from sim.grasp.robot import FloatingHand, PandaArm
        from sim.grasp.suction import FloatingSuctionCup
        self.bullet = Bullet(self.cfg.scene.physics)
        suction = self.cfg.grasp.suction
        self.task = PickTask(self.bullet, self.objects, self.effector_sets.get("jaw", {}),
                             self.cfg.scene, self.cfg.pick, self.effector_sets.get("suction"),
                             suction)

        def make_robots() -> dict:
            robots = {}
            if self.cfg.robot == "arm":
                robots["jaw"] = PandaArm(self.bullet)
            elif "jaw" in self.effectors:
                robots["jaw"] = FloatingHand(self.bullet, PARK, speed=self.cfg.grasp.hand_speed)
            if "suction" in self.effectors:
                robots["suction"] = FloatingSuctionCup(self.bullet, PARK_SUCTION, suction,
                                                       speed=self.cfg.grasp.hand_speed)
            return robots
        self._make_robots = make_robots

    def _ensure_renderer(self):
        if self._renderer is None:
            os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
            from sim.scene.render import RenderConfig, Renderer
            self._renderer = Renderer(self.intrinsics, RenderConfig(shading=self.cfg.shading))
        return self._renderer

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        if self.robot is not None and hasattr(self.robot, "kinematics"):
            self.robot.kinematics.close()
        self.robot, self.robots = None, {}
        if self.bullet is not None:
            self.bullet.close()
            self.bullet = None

    # ---- episode
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self._ensure_sim()
        t0 = time.perf_counter()
        rng = self.np_random
        if self.robot is not None and hasattr(self.robot, "kinematics"):
            self.robot.kinematics.close()
        state = self.task.reset(rng)              # resets the client: the robot is re-made
        self.robots = self._make_robots()
        self.robot = self.robots[self.effectors[0]]
        if "suction" in self.robots:
            for oid, body in self.task.bodies.items():
                register_surface(self.robots["suction"], self.bullet, body, self.specs[oid])
        self._render_seed = int(rng.integers(2**63))
        self._noise_seed = int(rng.integers(2**63))
        self._center = state.center()
        self.T_world_cam = overhead_camera(rng, self.cfg, np.array([0.0, 0.0, self._center[2]]))
        self._episode_items = list(state.items)
        self._removed: set[int] = set()
        self.steps = 0
        self.failures_in_row = 0
        t1 = time.perf_counter()
        obs = self._observe()
        info = {"objects_left": len(self.task.object_ids), "targets": self.targets_left(),
                "true_poses": self.true_poses(),
                "timing": {"sim_seconds": float(self.bullet.time)}}
        if self.cfg.wall_clock_info:
            info["timing"].update(scene_wall=t1 - t0, render_wall=time.perf_counter() - t1)
        return obs, info

    def targets_left(self) -> list[int]:
        """obj_ids of the targets still in the tray (the others are clutter)."""
        return [oid for oid in self.task.object_ids if oid in self.target_ids]

    def true_poses(self) -> dict[int, np.ndarray]:
        """{obj_id: (4, 4) T_cam_model} of every object in the tray (the ground truth)."""
        T_cam_world = invert_rigid(self.T_world_cam)
        return {oid: T_cam_world @ self.task.true_pose(oid) for oid in self.task.object_ids}

    # ---- rendering
    def _scene_view(self, with_robot: bool = False) -> SceneState:
        """All of the episode's objects, those still in the tray at their poses and the others
        parked far under the floor (a constant item list keeps the appearance constant)."""
        items = []
        for it in self._episode_items:
            if it.kind == "object":
                oid = it.spec.obj_id
                if oid in self.task.bodies:
                    pose = self.task.true_pose(oid)
                else:
                    pose = np.eye(4)
                    pose[2, 3] = -50.0
                it = SceneItem(kind="object", mesh_path=it.mesh_path, pose=pose, scale=it.scale,
                               spec=it.spec, body_id=it.body_id)
            items.append(it)
        if with_robot and self.robot is not None:
            items += robot_items(self.bullet.client, self.robot.body)
        return _FixedCenter(items, self._center)

    def _observe(self) -> dict:
        r = self._ensure_renderer()
        view = self._scene_view()
        r.set_scene(view, np.random.default_rng(self._render_seed))
        out = r.render(self.T_world_cam)
        depth = out.depth
        if self.cfg.depth_noise:
            from sim.scene.noise import apply_depth_noise
            rng = np.random.default_rng([self._noise_seed, self.steps])
            depth = apply_depth_noise(depth, rng, rgb=out.rgb)
        H, W, N = self.cfg.height, self.cfg.width, self.max_objects
        masks = np.zeros((N, H, W), np.uint8)
        ids = np.zeros(N, np.int64)
        objs = view.objects
        counts = np.bincount(out.inst[out.inst >= 0].ravel(), minlength=len(objs))
        k = 0
        for i in np.argsort(-counts, kind="stable"):
            oid = objs[i].spec.obj_id
            if counts[i] < self.cfg.min_visible_pixels or oid not in self.task.bodies or k >= N:
                continue
            masks[k] = out.inst == i
            ids[k] = oid
            k += 1
        self._rgb, self._depth, self._masks, self._ids = out.rgb, depth, masks, ids
        return {"rgb": out.rgb.copy(), "depth": np.asarray(depth, np.float32).copy(),
                "masks": masks.copy(), "ids": ids.copy(),
                "K": self.intrinsics.K.astype(np.float32),
                "camera_pose": self.T_world_cam.astype(np.float32)}

    def view_camera(self) -> tuple[np.ndarray, np.ndarray]:
        """(T_world_cam (4, 4), K (3, 3)) of the viewing camera :meth:`render` uses."""
        cfg = self.cfg
        e, a = np.radians(cfg.view_elevation), np.radians(cfg.view_azimuth)
        target = np.array([0.0, 0.0, 0.08])
        eye = target + cfg.view_distance * np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a),
                                                     np.sin(e)])
        K = self.intrinsics.K.copy()
        K[0, 0] *= 0.6
        K[1, 1] *= 0.6
        return look_at(eye, target), K

    def render(self):
        """(H, W, 3) uint8 frame of the scene and the robot from the viewing camera."""
        if self.render_mode != "rgb_array":
            return None
        if self.task is None or self.task.state is None:
            return np.zeros((self.cfg.height, self.cfg.width, 3), np.uint8)
        r = self._ensure_renderer()
        r.set_scene(self._scene_view(with_robot=True), np.random.default_rng(self._render_seed))
        T, K = self.view_camera()
        return r.render(T, K).rgb.copy()

    # ---- frames during picks (for videos)
    def start_recording(self, fps: float = 10.0) -> None:
        """Collect a :meth:`render` frame every 1/``fps`` simulated seconds from now on
        (needs ``render_mode="rgb_array"``); :meth:`stop_recording` returns them."""
        if self.render_mode != "rgb_array":
            raise ConfigError("recording frames needs render_mode='rgb_array'")
        self._ensure_sim()
        self._frames = []
        every = max(1, int(round(1.0 / (fps * self.bullet.physics.time_step))))
        step = Bullet.step.__get__(self.bullet)
        count = [0]

        def recording_step(n: int = 1) -> None:
            for _ in range(n):
                step(1)
                count[0] += 1
                if count[0] % every == 0 and self._frames is not None and self.task.state is not None:
                    self._frames.append(self.render())
        self.bullet.step = recording_step

    def stop_recording(self) -> list[np.ndarray]:
        frames, self._frames = self._frames or [], None
        if self.bullet is not None and "step" in vars(self.bullet):
            del self.bullet.step
        return frames

    # ---- acting
    def _parse(self, action) -> tuple[int, np.ndarray, float, int]:
        if not isinstance(action, dict) or "obj_id" not in action or "pose" not in action:
            raise InvalidActionError(f"an action is a dict with at least 'obj_id' and 'pose' "
                                     f"(4 x 4); got {type(action).__name__}"
                                     f"{' with keys ' + str(sorted(action)) if isinstance(action, dict) else ''}")
        try:
            oid = np.asarray(action["obj_id"]).reshape(())
            pose = np.asarray(action["pose"], dtype=np.float64)
            score = float(np.asarray(action.get("score", 1.0)).reshape(()))
            kind = int(np.asarray(action.get("kind", 0)).reshape(()))
        except (TypeError, ValueError) as e:
            raise InvalidActionError(f"malformed action: {e}") from None
        if not np.issubdtype(oid.dtype, np.integer):
            if not (np.isfinite(oid) and float(oid) == int(oid)):
                raise InvalidActionError(f"obj_id must be an integer, got {action['obj_id']!r}")
        if pose.shape != (4, 4):
            raise InvalidActionError(f"pose must be a 4 x 4 matrix, got shape {pose.shape}")
        if kind not in (0, 1):
            raise InvalidActionError(f"kind must be 0 (object pose) or 1 (grasp), got {kind}")
        return int(oid), pose, score, kind

    def _park(self) -> None:
        if self.cfg.robot != "arm":
            for effector, robot in self.robots.items():
                robot.reset(PARK_SUCTION if effector == "suction" else PARK)
            return
        robot = self.robot
        robot.open()
        home = robot.kinematics.forward(np.asarray(robot.rest_pose))
        home = robot.base_pose @ home
        T = robot.tcp_pose()
        up = T.copy()
        up[2, 3] = max(T[2, 3], home[2, 3])
        robot.move_tcp(up, max_steps=600)
        robot.move_tcp(home, max_steps=900)
        robot.reset(robot.rest_pose)

    def step(self, action):
        if self.task is None or self.task.state is None:
            raise gym.error.ResetNeeded("call reset() before step()")
        t0 = time.perf_counter()
        sim0 = self.bullet.time
        oid, pose, score, kind = self._parse(action)
        info: dict = {"target": oid, "score": score, "adds": None, "invalid_action": None,
                      "plan": {}, "lifted": [], "removed": [], "effector": None}
        problem = self._problem(oid, pose)
        physics = False
        if problem is not None:
            outcome = "no_valid_grasp"
            info["invalid_action"] = problem
        else:
            t_plan = time.perf_counter()
            plan, info["adds"] = self._plan(oid, pose, kind, with_adds=True)
            info["plan"] = plan.counts
            t_exec = time.perf_counter()
            if plan.T_world_grasp is None:
                outcome = "no_valid_grasp"
            else:
                info["effector"] = plan.effector
                result = self.task.execute(self.robots[plan.effector], plan.T_world_grasp, oid,
                                           plan.width)
                outcome, info["lifted"] = result.outcome, result.lifted
                physics = True
                self._park()
                info["removed"] = self.task.settle()
                if "suction" in self.robots:
                    cup, alive = self.robots["suction"], set(self.task.bodies.values())
                    for body in [b for b in cup.surfaces if b not in alive]:
                        cup.forget(body)
            t_done = time.perf_counter()
        success = outcome == "success"
        self.steps += 1
        self.failures_in_row = 0 if success else self.failures_in_row + 1
        t_obs = time.perf_counter()
        obs = self._observe() if physics else self._copy_obs()
        terminated = not self.targets_left()
        truncated = (not terminated) and (self.failures_in_row >= self.cfg.max_consecutive_failures
                                          or self.steps >= self.max_steps)
        info.update(outcome=outcome, success=success, failure=None if success else outcome,
                    objects_left=len(self.task.object_ids), targets=self.targets_left(),
                    true_poses=self.true_poses(),
                    timing={"sim_seconds": float(self.bullet.time - sim0)})
        if self.cfg.wall_clock_info:
            info["timing"]["step_wall"] = time.perf_counter() - t0
            info["timing"]["render_wall"] = time.perf_counter() - t_obs
            if problem is None:
                info["timing"]["plan_wall"] = t_exec - t_plan
                info["timing"]["pick_wall"] = t_done - t_exec
        return obs, float(success), terminated, truncated, info

    def _problem(self, oid: int, pose: np.ndarray) -> str | None:
        """Why a well-formed action cannot be carried out (None when it can)."""
        if oid not in self.task.bodies:
            known = "not in the tray" if oid in self.specs else "not an object of this set"
            return f"obj_id {oid} is {known}; objects in the tray: {self.task.object_ids}"
        if oid not in self.target_ids:
            return (f"obj_id {oid} ({self.specs[oid].name}) is clutter: robot {self.cfg.robot!r} "
                    f"has no grasps for it; targets in the tray: {self.targets_left()}")
        return check_pose(pose)

    def _plan(self, oid: int, pose: np.ndarray, kind: int, with_adds: bool = False):
        pose = pose.copy()
        pose[:3, :3] = orthonormalize(pose[:3, :3])
        T_world = self.T_world_cam @ pose
        adds = None
        if kind == 0:
            if with_adds:
                adds = adds_distance(T_world, self.task.true_pose(oid), self._surface(oid))
        else:
            grasps, scores, widths = T_world[None], np.ones(1), None
        seen = self._ids == oid
        exclude = dilate(self._masks[seen].any(0), self.cfg.pick.mask_dilation_px) if seen.any() else None
        cloud = scene_cloud(self._depth, self.intrinsics.K, self.T_world_cam, exclude,
                            self.cfg.pick.cloud_voxel)
        if kind == 0 and len(cloud) and self.cfg.pick.target_clearance > 0:
            from scipy.spatial import cKDTree
            model = self._surface(oid) @ T_world[:3, :3].T + T_world[:3, 3]
            d, _ = cKDTree(model).query(cloud, distance_upper_bound=self.cfg.pick.target_clearance)
            cloud = cloud[~np.isfinite(d)]
        pick = self.cfg.pick
        target = surface = None
        if kind == 0 and seen.any() and (pick.min_support_points > 0 or pick.refine_shift > 0):
            target = scene_cloud(self._depth, self.intrinsics.K, self.T_world_cam,
                                 ~self._masks[seen].any(0), pick.support_voxel)
            if pick.refine_shift > 0:
                pts, normals = self._dense_surface(oid)
                surface = (pts @ T_world[:3, :3].T + T_world[:3, 3], normals @ T_world[:3, :3].T)
        robot = self.robot if self.cfg.robot == "arm" else None
        if kind == 1:
            return self.task.plan(grasps, scores, cloud, robot, widths, target, surface,
                                  self.T_world_cam[:3, 3], self.effectors[0]), adds
        order = sorted(self.effectors, key=lambda e: -self.pickable_by_effector[e][oid])
        plan = None
        for effector in order:            # the effector that picks this object best first
            grasps, scores, widths = self.task.candidates(oid, T_world, effector)
            plan = self.task.plan(grasps, scores, cloud, robot, widths, target, surface,
                                  self.T_world_cam[:3, 3], effector)
            if plan.T_world_grasp is not None:
                break
        return plan, adds

    def plan(self, action):
        """The grasp a step with ``action`` would execute, planned from the observation and the
        action alone (no physics, no ground truth): a :class:`sim.grasp.task.Plan` whose
        ``T_world_grasp`` is None when the step would fail with ``no_valid_grasp``.  Lets an
        agent choose a target that it can grasp."""
        if self.task is None or self.task.state is None:
            raise gym.error.ResetNeeded("call reset() before plan()")
        oid, pose, _, kind = self._parse(action)
        if self._problem(oid, pose) is not None:
            from sim.grasp.task import Plan
            return Plan(None, {})
        return self._plan(oid, pose, kind)[0]

    def _copy_obs(self) -> dict:
        return {"rgb": self._rgb.copy(), "depth": np.asarray(self._depth, np.float32).copy(),
                "masks": self._masks.copy(), "ids": self._ids.copy(),
                "K": self.intrinsics.K.astype(np.float32),
                "camera_pose": self.T_world_cam.astype(np.float32)}

    def _dense_surface(self, oid: int) -> tuple[np.ndarray, np.ndarray]:
        if oid not in self._dense:
            pts, normals = sample_surface(self.specs[oid], self.cfg.pick.refine_surface_points)
            self._dense[oid] = (pts.astype(np.float64), normals.astype(np.float64))
        return self._dense[oid]

    def _surface(self, oid: int) -> np.ndarray:
        if oid not in self._points:
            self._points[oid] = sample_surface_points(self.specs[oid], self.cfg.surface_points).astype(np.float64)
        return self._points[oid]

