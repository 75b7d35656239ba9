"""Robots for the pick-from-clutter benchmark: the Franka Panda arm and a free-floating hand.

Both share one interface, all poses (4, 4) world-frame TCP poses in the grasp convention of
:mod:`sim.grasp.gripper` (+z approach, x closing, origin between the fingertip pads)::

    robot.move_tcp(T_world_tcp, max_steps, tol) -> bool   # straight-line motion, steps the sim
    robot.open(width) -> width;  robot.close(force) -> width;  robot.grasp_width()
    robot.tcp_pose() -> (4, 4);  robot.in_contact_with(body_id) -> bool

The arm (:class:`PandaArm`) is pybullet_data's ``franka_panda/panda.urdf`` on a fixed base,
driven by inverse kinematics with null-space rest poses and velocity-bounded joint position
control.  The floating hand (:class:`FloatingHand`, as in VGN) is the hand alone, moved by a
fixed constraint whose target follows the path: fast, and free of reachability questions.

``sim`` is a :class:`sim.scene.bullet.Bullet` (its clock advances with every step), a
``pybullet_utils`` ``BulletClient``, or a raw PyBullet client id.
"""
from __future__ import annotations

import functools
import tempfile
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from rede.core.transforms import invert_rigid
from sim.grasp.gripper import (
    MAX_WIDTH,
    PANDA_DIR,
    PandaFingers,
    flip_fingers,
    floating_hand_urdf,
    hand_T_tcp,
)
from sim.scene.bullet import connect, matrix_to_pose, pose_to_matrix
from sim.scene.quiet import import_pybullet

pybullet = import_pybullet()  # without its banner on stderr

PANDA_READY = (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)   # rad, the usual "ready" pose


class _ClientView:
    """A raw client id seen as a BulletClient: every pybullet function with the id bound."""

    def __init__(self, client_id: int):
        self._id = int(client_id)

    def __getattr__(self, name):
        attr = getattr(pybullet, name)
        return functools.partial(attr, physicsClientId=self._id) if callable(attr) else attr


def _client_and_step(sim):
    """(client, step function) for a Bullet, a BulletClient or a client id."""
    if hasattr(sim, "client") and hasattr(sim, "step"):          # sim.scene.bullet.Bullet
        return sim.client, (lambda: sim.step(1))
    client = _ClientView(sim) if isinstance(sim, int) else sim
    return client, client.stepSimulation


def interpolate_poses(T0: np.ndarray, T1: np.ndarray, n: int
                      ) -> tuple[np.ndarray, np.ndarray]:
    """Poses from T0 (excluded) to T1 (included) in ``n`` steps, linear in position and slerp
    in rotation: matrices (n, 4, 4) and quaternions x-y-z-w (n, 4)."""
    s = np.arange(1, n + 1) / n
    rot = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([T0[:3, :3], T1[:3, :3]])))(s)
    out = np.tile(np.eye(4), (n, 1, 1))
    out[:, :3, :3] = rot.as_matrix()
    out[:, :3, 3] = T0[:3, 3] + s[:, None] * (T1[:3, 3] - T0[:3, 3])
    return out, rot.as_quat()


def _matrix(client, pos, quat) -> np.ndarray:
    """(4, 4) from PyBullet's position and quaternion (PyBullet's own conversion: no scipy
    overhead in the control loops)."""
    T = np.eye(4)
    T[:3, :3] = np.reshape(client.getMatrixFromQuaternion(quat), (3, 3))
    T[:3, 3] = pos
    return T


def pose_error(T_a: np.ndarray, T_b: np.ndarray) -> tuple[float, float]:
    """(translation m, rotation rad) distance between two (4, 4) poses."""
    dt = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3]))
    c = (np.trace(T_a[:3, :3].T @ T_b[:3, :3]) - 1) / 2
    return dt, float(np.arccos(np.clip(c, -1.0, 1.0)))


def rotation_error(R_goal: np.ndarray, R: np.ndarray) -> np.ndarray:
    """(3,) rotation vector (axis * angle, world frame) taking ``R`` (3, 3) to ``R_goal``."""
    return Rotation.from_matrix(R_goal @ R.T).as_rotvec()


class PandaKinematics:
    """Forward and inverse kinematics of the Panda TCP in the robot's base frame.

    Works on a private kinematic copy of the robot in its own DIRECT client, so solving never
    disturbs the simulated arm.  IK is damped least squares on PyBullet's Jacobian with a
    null-space pull towards ``rest_pose`` and joint-limit clipping; warm-started from a seed
    it converges in a few iterations (PyBullet's own IK stalls millimetres from the target).
    """

    def __init__(self, rest_pose: tuple[float, ...] = PANDA_READY, damping: float = 0.01,
                 null_gain: float = 0.05):
        self.client = c = connect()
        self.body = c.loadURDF(str(PANDA_DIR / "panda.urdf"), useFixedBase=True)
        infos = [c.getJointInfo(self.body, j) for j in range(c.getNumJoints(self.body))]
        self.joints = [i[0] for i in infos if i[2] == pybullet.JOINT_REVOLUTE]
        self.n_dof = sum(i[2] != pybullet.JOINT_FIXED for i in infos)
        self.lower = np.array([infos[j][8] for j in self.joints])
        self.upper = np.array([infos[j][9] for j in self.joints])
        self.hand = next(i[0] for i in infos if i[12] == b"panda_hand")
        self.rest = np.asarray(rest_pose, float)
        self.damping, self.null_gain = float(damping), float(null_gain)
        self._T_hand_tcp = hand_T_tcp()

    def _set(self, q: np.ndarray) -> None:
        for j, qj in zip(self.joints, q):
            self.client.resetJointState(self.body, j, float(qj))

    def _tcp(self) -> tuple[np.ndarray, np.ndarray]:
        """(T_base_tcp (4, 4), hand link COM -> TCP offset (3,)) at the set joint state."""
        s = self.client.getLinkState(self.body, self.hand, computeForwardKinematics=1)
        T_tcp = _matrix(self.client, s[4], s[5]) @ self._T_hand_tcp
        T_com = _matrix(self.client, s[0], s[1])
        return T_tcp, (invert_rigid(T_com) @ T_tcp)[:3, 3]

    def forward(self, q: np.ndarray) -> np.ndarray:
        """(4, 4) T_base_tcp for the 7 joint positions ``q`` (rad)."""
        self._set(q)
        return self._tcp()[0]

    def inverse(self, T_base_tcp: np.ndarray, q_seed: np.ndarray, max_iterations: int = 100,
                tol: float = 2e-4) -> tuple[np.ndarray, float]:
        """Joint positions (7,) putting the TCP at ``T_base_tcp`` (4, 4), starting from
        ``q_seed`` (7,), and the remaining error (metres, plus radians x 0.1)."""
        T_goal = np.asarray(T_base_tcp, float)
        q = np.clip(np.asarray(q_seed, float), self.lower, self.upper)
        zeros = [0.0] * self.n_dof
        err = np.inf
        for _ in range(max_iterations):
            self._set(q)
            T, local = self._tcp()
            e = np.concatenate([T_goal[:3, 3] - T[:3, 3], rotation_error(T_goal[:3, :3], T[:3, :3])])
            err = float(np.linalg.norm(e[:3]) + 0.1 * np.linalg.norm(e[3:]))
            if err < tol:
                break
            full_q = list(q) + [0.0] * (self.n_dof - len(q))
            lin, ang = self.client.calculateJacobian(self.body, self.hand, local.tolist(),
                                                     full_q, zeros, zeros)
            J = np.vstack([np.asarray(lin)[:, :7], np.asarray(ang)[:, :7]])     # (6, 7)
            JJt = J @ J.T + self.damping ** 2 * np.eye(6)
            J_pinv = J.T @ np.linalg.inv(JJt)
            dq = J_pinv @ e + (np.eye(7) - J_pinv @ J) @ (self.null_gain * (self.rest - q))
            q = np.clip(q + dq, self.lower, self.upper)
        return q, err

    def close(self) -> None:
        if self.client is not None:
            self.client.disconnect()
            self.client = None


class _Robot:
    """What the arm and the hand share: the path, the fingers, the contact queries."""

    body: int
    fingers: PandaFingers

    def __init__(self, sim, speed: float, angular_speed: float):
        self.client, self._step = _client_and_step(sim)
        self.dt = float(self.client.getPhysicsEngineParameters()["fixedTimeStep"])
        self.speed, self.angular_speed = float(speed), float(angular_speed)

    def tcp_pose(self) -> np.ndarray:
        raise NotImplementedError

    def _command(self, T_world_tcp: np.ndarray, quat: np.ndarray) -> None:
        """Set the controllers' targets for one waypoint: (4, 4) pose and its quaternion."""
        raise NotImplementedError

    def _pose(self, pos, quat) -> np.ndarray:
        return _matrix(self.client, pos, quat)

    def move_tcp(self, T_world_tcp: np.ndarray, max_steps: int = 1000, tol: float = 0.002,
                 rot_tol: float = np.radians(2.0)) -> bool:
        """Move the TCP along a straight line (slerp in rotation) to ``T_world_tcp``
        (4, 4) at the robot's speed, stepping the simulation; then wait until within ``tol``
        m / ``rot_tol`` rad.  False when not there within ``max_steps`` steps (blocked, out
        of reach, or a path longer than ``max_steps`` steps at that speed)."""
        T_goal = np.asarray(T_world_tcp, float)
        steps, _, q_goal = self.follow_line(T_goal, max_steps)
        while steps < max_steps:
            e_t, e_r = pose_error(self.tcp_pose(), T_goal)
            if e_t <= tol and e_r <= rot_tol:
                return True
            self._command(T_goal, q_goal)
            self._step()
            steps += 1
        e_t, e_r = pose_error(self.tcp_pose(), T_goal)
        return e_t <= tol and e_r <= rot_tol

    def follow_line(self, T_goal: np.ndarray, max_steps: int, stop=None) -> tuple[int, bool, np.ndarray]:
        """Command the straight-line path (slerp in rotation) from the TCP to ``T_goal``
        (4, 4) at the robot's speed, one waypoint per simulation step, for at most
        ``max_steps`` steps; ``stop()`` is asked after each step and ends the motion when True.
        -> (steps taken, whether ``stop`` ended it, the goal's quaternion x-y-z-w)."""
        T0 = self.tcp_pose()
        dt, dr = pose_error(T0, T_goal)
        n = max(1, int(np.ceil(max(dt / (self.speed * self.dt), dr / (self.angular_speed * self.dt)))))
        path, quats = interpolate_poses(T0, T_goal, n)
        steps = 0
        for T, q in zip(path[:max_steps], quats[:max_steps]):
            self._command(T, q)
            self._step()
            steps += 1
            if stop is not None and stop():
                return steps, True, quats[-1]
        return steps, False, quats[-1]

    def open(self, width: float = MAX_WIDTH) -> float:
        """Open the fingers to ``width`` apart (m); the width reached."""
        return self.fingers.open(width)

    def close(self, force: float = 40.0) -> float:
        """Close with at most ``force`` N until the fingers stop; the final width (m)."""
        return self.fingers.close(force)

    def grasp_width(self) -> float:
        """Opening of the fingers, m: the sum of the two finger joint positions (PyBullet's
        contact surfaces of the pads sit about 1 mm inside it on each side)."""
        return self.fingers.width()

    def in_contact_with(self, body_id: int) -> bool:
        """Whether any link of the robot touches ``body_id``."""
        return bool(self.client.getContactPoints(self.body, body_id))

    def fingers_in_contact_with(self, body_id: int) -> tuple[bool, bool]:
        """Whether the (left, right) finger touches ``body_id``."""
        return self.fingers.contacts(body_id)


class FloatingHand(_Robot):
    """A Panda hand without an arm, held by a fixed constraint that follows the commanded TCP.

    ``max_force`` (N) bounds the constraint (it carries the hand, the object and what they
    push); ``speed`` (m/s) and ``angular_speed`` (rad/s) pace :meth:`move_tcp`.
    """

    def __init__(self, sim, T_world_tcp: np.ndarray | None = None, speed: float = 0.3,
                 angular_speed: float = 1.5, max_force: float = 300.0):
        super().__init__(sim, speed, angular_speed)
        c = self.client
        with tempfile.TemporaryDirectory(prefix="rede_hand_") as tmp:
            urdf = Path(tmp) / "panda_hand.urdf"
            urdf.write_text(floating_hand_urdf())
            self.body = c.loadURDF(str(urdf), [0, 0, 1], [0, 0, 0, 1])
        joints = {c.getJointInfo(self.body, j)[1].decode(): j for j in range(c.getNumJoints(self.body))}
        info = c.getDynamicsInfo(self.body, -1)
        T_link_com = pose_to_matrix(info[3], info[4])       # PyBullet's base frame is the COM
        self._T_com_tcp = invert_rigid(T_link_com) @ hand_T_tcp()
        self._T_tcp_com = invert_rigid(self._T_com_tcp)
        self._tcp_com = matrix_to_pose(self._T_tcp_com)
        self.max_force = float(max_force)
        self.fingers = PandaFingers(c, self.body, (joints["finger_joint1"], joints["finger_joint2"]),
                                    self._step, self.dt)
        self.constraint = c.createConstraint(self.body, -1, -1, -1, pybullet.JOINT_FIXED,
                                             [0, 0, 0], [0, 0, 0], [0, 0, 1])
        self.reset(np.eye(4) if T_world_tcp is None else T_world_tcp)

    def reset(self, T_world_tcp: np.ndarray, width: float = MAX_WIDTH) -> None:
        """Teleport the hand to ``T_world_tcp`` (4, 4) with the fingers ``width`` apart, at rest."""
        pos, quat = matrix_to_pose(np.asarray(T_world_tcp, float) @ self._T_tcp_com)
        self.client.resetBasePositionAndOrientation(self.body, pos, quat)
        self.client.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0])
        self.fingers.reset(width)
        self.client.changeConstraint(self.constraint, pos, quat, maxForce=self.max_force)

    def _command(self, T_world_tcp: np.ndarray, quat: np.ndarray) -> None:
        pos, quat = self.client.multiplyTransforms(T_world_tcp[:3, 3], quat, *self._tcp_com)
        self.client.changeConstraint(self.constraint, pos, quat, maxForce=self.max_force)

    def tcp_pose(self) -> np.ndarray:
        """(4, 4) T_world_tcp of the hand as simulated."""
        return self._pose(*self.client.getBasePositionAndOrientation(self.body)) @ self._T_com_tcp


class PandaArm(_Robot):
    """The Franka Panda arm from pybullet_data on a fixed base at ``base_pose`` (4, 4).

    The default base stands 0.5 m behind the world origin (the tray centre), facing +x:
    top-down grasps reach the whole 0.4 x 0.4 m middle of the tray.  Every waypoint of the
    straight-line path is solved by :class:`PandaKinematics` (warm-started from the previous
    solution, at most ``ik_iterations`` per control step, null space pulled to
    ``rest_pose``); the 7 joints are position-controlled within their URDF velocity and
    effort limits.
    """

    def __init__(self, sim, base_pose: np.ndarray | None = None,
                 rest_pose: tuple[float, ...] = PANDA_READY, speed: float = 0.25,
                 angular_speed: float = 1.0, ik_iterations: int = 10):
        super().__init__(sim, speed, angular_speed)
        c = self.client
        if base_pose is None:
            base_pose = np.eye(4)
            base_pose[0, 3] = -0.5
        self.base_pose = np.asarray(base_pose, float)
        self._T_base_world = invert_rigid(self.base_pose)
        pos, quat = matrix_to_pose(self.base_pose)
        self.body = c.loadURDF(str(PANDA_DIR / "panda.urdf"), pos, quat, useFixedBase=True)
        infos = [c.getJointInfo(self.body, j) for j in range(c.getNumJoints(self.body))]
        self.arm_joints = [i[0] for i in infos if i[2] == pybullet.JOINT_REVOLUTE]
        self._max_force = {i[0]: i[10] for i in infos}
        self._max_vel = {i[0]: i[11] for i in infos}
        self._hand = next(i[0] for i in infos if i[12] == b"panda_hand")
        self._T_hand_tcp = hand_T_tcp()
        self.kinematics = PandaKinematics(rest_pose)
        self.rest_pose = tuple(rest_pose)
        finger_joints = tuple(i[0] for i in infos if i[2] == pybullet.JOINT_PRISMATIC)
        self.fingers = PandaFingers(c, self.body, finger_joints, self._step, self.dt)
        self.ik_iterations = int(ik_iterations)
        self._q_cmd = np.asarray(rest_pose, float)
        self.reset(self.rest_pose)

    def reset(self, joint_positions=PANDA_READY, width: float = MAX_WIDTH) -> None:
        """Teleport the 7 arm joints to ``joint_positions`` (rad) and the fingers to ``width``;
        the controllers hold that state."""
        q = np.asarray(joint_positions, float)
        for j, qj in zip(self.arm_joints, q):
            self.client.resetJointState(self.body, j, qj, 0.0)
        self.fingers.reset(width)
        self._drive(q)

    def joint_positions(self) -> np.ndarray:
        """(7,) arm joint positions, rad."""
        return np.array([self.client.getJointState(self.body, j)[0] for j in self.arm_joints])

    def tcp_pose(self) -> np.ndarray:
        """(4, 4) T_world_tcp from forward kinematics of the current joint state."""
        s = self.client.getLinkState(self.body, self._hand, computeForwardKinematics=1)
        return self._pose(s[4], s[5]) @ self._T_hand_tcp

    def inverse_kinematics(self, T_world_tcp: np.ndarray, q_seed: np.ndarray | None = None,
                           max_iterations: int = 100) -> tuple[np.ndarray, float]:
        """(7,) joint positions putting the TCP at ``T_world_tcp`` (4, 4), and the residual
        (m, plus 0.1 m per rad); seeded with ``q_seed`` (default: the current joint state)."""
        seed = self.joint_positions() if q_seed is None else q_seed
        return self.kinematics.inverse(self._T_base_world @ np.asarray(T_world_tcp, float), seed,
                                       max_iterations=max_iterations)

    def solve(self, T_world_tcp: np.ndarray, allow_flip: bool = True
              ) -> tuple[np.ndarray, np.ndarray, float]:
        """The goal the arm would move to for ``T_world_tcp``: (T_goal (4, 4), joint positions
        (7,), IK residual).  With ``allow_flip`` the finger-swapped twin of the pose (turned
        half a turn about the approach axis, the same grasp for a parallel-jaw hand) is
        taken when IK fits it better or needs less joint motion."""
        T = np.asarray(T_world_tcp, float)
        q_now = self.joint_positions()
        best = None
        for goal in ((T, flip_fingers(T)) if allow_flip else (T,)):
            q, err = self.inverse_kinematics(goal, q_now)
            key = (round(err, 3), float(np.abs(q - q_now).sum()))
            if best is None or key < best[0]:
                best = (key, goal, q, err)
        return best[1], best[2], best[3]

    def can_reach(self, T_world_tcp: np.ndarray, tol: float = 0.005,
                  allow_flip: bool = True) -> bool:
        """Whether IK puts the TCP within ``tol`` of ``T_world_tcp`` (or its twin)."""
        return self.solve(T_world_tcp, allow_flip)[2] <= tol

    def _drive(self, q: np.ndarray) -> None:
        self._q_cmd = np.asarray(q, float)
        for j, qj in zip(self.arm_joints, q):
            self.client.setJointMotorControl2(self.body, j, pybullet.POSITION_CONTROL,
                                              targetPosition=float(qj), force=self._max_force[j],
                                              maxVelocity=self._max_vel[j])

    def move_tcp(self, T_world_tcp: np.ndarray, max_steps: int = 1000, tol: float = 0.002,
                 rot_tol: float = np.radians(2.0), allow_flip: bool = False) -> bool:
        """Move the TCP along a straight line (slerp in rotation) to ``T_world_tcp``
        (4, 4) at the arm's speed, stepping the simulation; then wait until within ``tol``
        m / ``rot_tol`` rad.  False when not there within ``max_steps`` steps.  With
        ``allow_flip`` the goal may be the finger-swapped twin (see :meth:`solve`)."""
        goal = self.solve(T_world_tcp, True)[0] if allow_flip else T_world_tcp
        self._q_cmd = self.joint_positions()
        return super().move_tcp(goal, max_steps, tol, rot_tol)

    def _command(self, T_world_tcp: np.ndarray, quat: np.ndarray) -> None:
        self._drive(self.inverse_kinematics(T_world_tcp, self._q_cmd, self.ik_iterations)[0])
