"""The Franka Panda parallel-jaw hand: frames, box geometry, the two-finger controller.

Grasp frame (TCP) convention, shared by the arm, the floating hand, the grasp sets and the
environment: a (4, 4) ``T_world_grasp`` whose +z is the approach direction (the hand moves
along +z to reach the object), whose x is the closing direction of the fingers, and whose
origin is the centre between the fingertip pads (Franka's TCP, 10.34 cm from the flange).

The Panda hand's fingers slide along the hand's y axis, so ``T_hand_tcp`` is a translation
along the hand's z and a rotation of +90 degrees about it (TCP x = hand y).

:class:`PandaFingers` drives the two prismatic finger joints of a PyBullet body (the arm or
the floating hand): PyBullet ignores URDF ``<mimic>``, so the right finger is coupled to the
left one by a ``JOINT_GEAR`` constraint (gear ratio -1: equal joint positions, mirrored
axes), and only the left finger is motorised.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pybullet_data

from sim.scene.quiet import import_pybullet

pybullet = import_pybullet()  # without its banner on stderr

TCP_OFFSET = 0.1034          # m, flange (hand frame) to the centre of the fingertip pads
FINGER_JOINT_Z = 0.0584      # m, finger joint origin along the hand's z
MAX_WIDTH = 0.08             # m, full opening (two fingers x 0.04)
FINGER_MAX_FORCE = 70.0      # N, Franka's continuous grasp force
FINGER_SPEED = 0.1           # m/s per finger in simulation (the real hand: 0.05)

PANDA_DIR = Path(pybullet_data.getDataPath()) / "franka_panda"


def hand_T_tcp() -> np.ndarray:
    """(4, 4) T_hand_tcp: the TCP frame in the Panda hand (flange) frame."""
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]   # Rz(+90 deg)
    T[2, 3] = TCP_OFFSET
    return T


def flip_fingers(T: np.ndarray) -> np.ndarray:
    """The finger-swapped twin of grasp pose(s) ``T`` (..., 4, 4): turned half a turn about
    the approach axis z (x and y negated), the same grasp for a parallel-jaw hand."""
    out = np.array(T, float)
    out[..., :3, 0:2] *= -1
    return out


# ----------------------------------------------------------------------- geometry (pure)

@dataclass(frozen=True)
class GripperGeometry:
    """Boxes bounding the hand, in the TCP frame, for collision checks of grasp candidates.

    Measured from pybullet_data's ``franka_panda/meshes/collision`` hand and finger meshes.
    """
    palm_half: tuple[float, float, float] = (0.104, 0.0316, 0.046)   # half sizes, TCP axes
    palm_center_z: float = -0.0834          # palm box centre along z (its front face at -0.0374)
    finger_thickness: float = 0.02          # along x, outward from the pad face
    finger_half_y: float = 0.0105
    finger_z: tuple[float, float] = (-0.045, 0.0088)   # finger extent along z (tip at +0.0088)
    pad_half_y: float = 0.0088              # contact pad half width along y
    pad_z: tuple[float, float] = (-0.025, 0.0088)      # contact pad extent along z

    def boxes(self, width: float = MAX_WIDTH) -> tuple[np.ndarray, np.ndarray]:
        """Centres (3, 3) and half sizes (3, 3) of the palm, left and right finger boxes in
        the TCP frame with the finger pads ``width`` apart."""
        z0, z1 = self.finger_z
        hz, cz = (z1 - z0) / 2, (z1 + z0) / 2
        hx = self.finger_thickness / 2
        centers = np.array([[0.0, 0.0, self.palm_center_z],
                            [-(width / 2 + hx), 0.0, cz],
                            [+(width / 2 + hx), 0.0, cz]])
        halves = np.array([self.palm_half, (hx, self.finger_half_y, hz),
                           (hx, self.finger_half_y, hz)])
        return centers, halves

    def corners(self, width: float = MAX_WIDTH) -> np.ndarray:
        """(3, 8, 3) corners of the palm and finger boxes in the TCP frame."""
        centers, halves = self.boxes(width)
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, 8).T
        return centers[:, None] + signs[None] * halves[:, None]


def points_in_boxes(points: np.ndarray, centers: np.ndarray, halves: np.ndarray,
                    margin: float = 0.0) -> np.ndarray:
    """Which points fall in any of the axis-aligned boxes, grown by ``margin``.

    points (..., N, 3), centers (B, 3), halves (B, 3) -> (..., N) bool.
    """
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    inside = np.zeros(points.shape[:-1], bool)
    for (cx, cy, cz), (hx, hy, hz) in zip(centers, np.asarray(halves) + margin):
        inside |= (np.abs(x - cx) <= hx) & (np.abs(y - cy) <= hy) & (np.abs(z - cz) <= hz)
    return inside


# ----------------------------------------------------------------------- the floating hand URDF

def _link(name: str, mesh: str, mass: float, com: tuple[float, float, float],
          rpy: str = "0 0 0", contact: str = "") -> str:
    vis = PANDA_DIR / "meshes" / "visual" / mesh
    col = PANDA_DIR / "meshes" / "collision" / mesh
    x, y, z = com
    return f"""
  <link name="{name}">{contact}
    <inertial><origin xyz="{x} {y} {z}"/><mass value="{mass}"/>
      <inertia ixx="1e-3" ixy="0" ixz="0" iyy="1e-3" iyz="0" izz="1e-3"/></inertial>
    <visual><origin rpy="{rpy}"/><geometry><mesh filename="{vis}"/></geometry></visual>
    <collision><origin rpy="{rpy}"/><geometry><mesh filename="{col}"/></geometry></collision>
  </link>"""


@functools.lru_cache(maxsize=1)
def floating_hand_urdf() -> str:
    """URDF text of the Panda hand alone: the hand link (root) and two prismatic fingers,
    meshes taken from pybullet_data by absolute path."""
    finger_joints = "".join(f"""
  <joint name="finger_joint{i}" type="prismatic">
    <parent link="hand"/><child link="{side}finger"/>
    <origin xyz="0 0 {FINGER_JOINT_Z}"/><axis xyz="0 {sign}1 0"/>
    <limit effort="{FINGER_MAX_FORCE}" lower="0.0" upper="{MAX_WIDTH / 2}" velocity="0.2"/>
  </joint>""" for i, side, sign in ((1, "left", ""), (2, "right", "-")))
    return ("<?xml version=\"1.0\"?>\n<robot name=\"panda_hand\">"
            + _link("hand", "hand.obj", 0.81, (0, 0, 0.04))
            + _link("leftfinger", "finger.obj", 0.1, (0, 0.01, 0.02))
            + _link("rightfinger", "finger.obj", 0.1, (0, -0.01, 0.02), rpy="0 0 3.14159265359")
            + finger_joints + "\n</robot>\n")


# ----------------------------------------------------------------------- finger control

class PandaFingers:
    """The two finger joints of a Panda ``body`` in PyBullet ``client`` (a BulletClient-like
    object), coupled by a gear constraint, closed with a bounded force.

    ``step`` advances the simulation by one time step (so the owner's clock stays right).
    """

    def __init__(self, client, body: int, joints: tuple[int, int], step, time_step: float,
                 lateral_friction: float = 1.0, spinning_friction: float = 0.01,
                 gear_force: float = 1000.0):
        self.client, self.body, self.joints = client, body, tuple(joints)
        self._step, self.dt = step, float(time_step)
        c = client
        for j in self.joints:
            c.changeDynamics(body, j, lateralFriction=lateral_friction,
                             spinningFriction=spinning_friction, rollingFriction=0.0,
                             frictionAnchor=True, jointDamping=0.0)
        # the follower finger: no motor, moved by the gear constraint only
        c.setJointMotorControl2(body, self.joints[1], pybullet.VELOCITY_CONTROL, force=0.0)
        self.gear = c.createConstraint(body, self.joints[0], body, self.joints[1],
                                       jointType=pybullet.JOINT_GEAR, jointAxis=[1, 0, 0],
                                       parentFramePosition=[0, 0, 0], childFramePosition=[0, 0, 0])
        c.changeConstraint(self.gear, gearRatio=-1, erp=0.2, maxForce=gear_force)

    # ---- state
    def positions(self) -> np.ndarray:
        """(2,) finger joint positions, m (each pad's distance from the centre)."""
        return np.array([self.client.getJointState(self.body, j)[0] for j in self.joints])

    def width(self) -> float:
        """Opening, m: the sum of the two finger joint positions."""
        return float(self.positions().sum())

    def reset(self, width: float) -> None:
        """Teleport both fingers to ``width`` apart (no physics) and hold them there."""
        q = float(np.clip(width, 0.0, MAX_WIDTH)) / 2
        for j in self.joints:
            self.client.resetJointState(self.body, j, q, 0.0)
        self._drive_position(q)

    # ---- motion
    def _drive_position(self, q: float, force: float = FINGER_MAX_FORCE) -> None:
        self.client.setJointMotorControl2(self.body, self.joints[0], pybullet.POSITION_CONTROL,
                                          targetPosition=q, force=force, maxVelocity=FINGER_SPEED)

    def open(self, width: float = MAX_WIDTH, max_steps: int = 240, tol: float = 5e-4) -> float:
        """Move the fingers to ``width`` apart (clipped to [0, MAX_WIDTH]); final width, m."""
        q = float(np.clip(width, 0.0, MAX_WIDTH)) / 2
        self._drive_position(q)
        for _ in range(max_steps):
            self._step()
            if abs(self.width() - 2 * q) < tol:
                break
        return self.width()

    def close(self, force: float = 40.0, max_steps: int = 240, settle_steps: int = 12,
              speed_tol: float = 1e-3) -> float:
        """Close with at most ``force`` N until the fingers stop (on an object or fully closed);
        the motor keeps squeezing afterwards.  Returns the final width, m."""
        c = self.client
        c.setJointMotorControl2(self.body, self.joints[0], pybullet.VELOCITY_CONTROL,
                                targetVelocity=-FINGER_SPEED, force=float(force))
        still = 0
        for _ in range(max_steps):
            self._step()
            v = abs(c.getJointState(self.body, self.joints[0])[1])
            still = still + 1 if v < speed_tol else 0
            if still >= settle_steps:
                break
        return self.width()

    def contacts(self, other: int) -> tuple[bool, bool]:
        """Whether the (left, right) finger touches body ``other``."""
        return tuple(bool(self.client.getContactPoints(self.body, other, j, -1))
                     for j in self.joints)
