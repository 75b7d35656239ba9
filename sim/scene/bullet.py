"""A thin PyBullet wrapper: one :class:`Bullet` owns one physics client, no global state.

In the spirit of panda-gym's ``PyBullet`` class: every call goes through this object's own
client (DIRECT by default, GUI optional), :meth:`Bullet.reset` brings the world back to a
deterministic empty state, and bodies are added from :class:`~sim.scene.objects.ObjectSpec` or URDF.

Frames. PyBullet reports a body's pose as the pose of its *inertial* frame (centre of mass,
principal axes). A mesh body made by :meth:`Bullet.add_mesh_body` is placed so that its
inertial frame sits at the mesh's centre of mass along its principal axes of inertia, so the
dynamics are right; the body keeps the rigid offset ``T_body_mesh`` and
:meth:`Bullet.get_mesh_pose` returns the exact ``T_world_mesh`` (mesh frame after ``scale`` ->
world), the pose the renderer and the BOP writer need.

Collision meshes. PyBullet turns an STL (or a one-part OBJ) into a single convex hull, which
would fill a bowl or a mug, and a compound of 70 V-HACD parts per object makes a pile ten
times slower to simulate than single hulls. The decomposition is therefore read as convex
parts, merged where that changes the shape by less than ``PhysicsConfig.hull_tolerance``
(:mod:`sim.scene.hulls`, cached on disk) and handed to PyBullet as a multi-part OBJ (one ``o`` per
hull: a compound of convex hulls), written once per client into a temporary folder that
:meth:`Bullet.close` removes.
"""
from __future__ import annotations

import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from rede.core.transforms import invert_rigid
from sim.scene.quiet import import_pybullet, quiet_fds

pybullet = import_pybullet()  # first, without its banner on stderr

from pybullet_utils.bullet_client import BulletClient  # noqa: E402  (imports pybullet)

from sim.scene.hulls import HullSet, load_hulls  # noqa: E402
from sim.scene.objects import ObjectSetError, ObjectSpec  # noqa: E402


@dataclass(frozen=True)
class PhysicsConfig:
    """Simulation and contact settings shared by every body a :class:`Bullet` creates."""
    time_step: float = field(default=1.0 / 240.0, metadata={"help": "physics step, seconds"})
    solver_iterations: int = field(default=50, metadata={"help": "constraint solver iterations per step"})
    gravity: float = field(default=-9.81, metadata={"help": "gravity along world z, m/s^2"})
    lateral_friction: float = field(default=0.8, metadata={"help": "Coulomb friction coefficient"})
    rolling_friction: float = field(default=0.002, metadata={"help": "rolling friction (m), stops cans rolling forever"})
    spinning_friction: float = field(default=0.002, metadata={"help": "torsional friction about the contact normal (m)"})
    restitution: float = field(default=0.0, metadata={"help": "bounciness in [0, 1]"})
    linear_damping: float = field(default=0.04, metadata={"help": "linear velocity damping"})
    angular_damping: float = field(default=0.04, metadata={"help": "angular velocity damping"})
    hull_tolerance: float = field(default=0.006, metadata={
        "help": "m a merged collision hull may reach outside the object (0: the decomposition as given)"})


# ---------------------------------------------------------------- pose helpers (pure)

def connect(gui: bool = False) -> BulletClient:
    """A new PyBullet client (DIRECT, or GUI), without the "argv[0]=" line PyBullet prints."""
    with quiet_fds(1):
        return BulletClient(connection_mode=pybullet.GUI if gui else pybullet.DIRECT)


def pose_to_matrix(pos, quat_xyzw) -> np.ndarray:
    """Position (3,) and quaternion (4,) x-y-z-w -> (4, 4) float64 rigid transform."""
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(np.asarray(quat_xyzw, float)).as_matrix()
    T[:3, 3] = pos
    return T


def matrix_to_pose(T: np.ndarray) -> tuple[list[float], list[float]]:
    """(4, 4) rigid transform -> (position [3], quaternion x-y-z-w [4]) as PyBullet takes them."""
    T = np.asarray(T, float)
    return T[:3, 3].tolist(), Rotation.from_matrix(T[:3, :3]).as_quat().tolist()


# ---------------------------------------------------------------- URDF visuals (pure)

@dataclass(frozen=True)
class UrdfVisual:
    """One ``<visual>`` mesh of a URDF's root link."""
    mesh_path: Path
    scale: tuple[float, float, float]
    T_link_visual: np.ndarray                      # (4, 4) visual origin in the link frame
    rgba: tuple[float, float, float, float] | None


def _origin(elem) -> np.ndarray:
    T = np.eye(4)
    o = elem.find("origin") if elem is not None else None
    if o is not None:
        T[:3, 3] = [float(x) for x in o.get("xyz", "0 0 0").split()]
        T[:3, :3] = Rotation.from_euler("xyz", [float(x) for x in o.get("rpy", "0 0 0").split()]).as_matrix()
    return T


def urdf_visuals(urdf_path: str | Path, global_scale: float = 1.0) -> list[UrdfVisual]:
    """The mesh visuals of the first link of a URDF (non-mesh visuals are skipped).

    Mesh file names are resolved against the URDF's folder; ``global_scale`` is the
    ``globalScaling`` the URDF is loaded with (it scales the origins and the meshes).
    """
    urdf_path = Path(urdf_path)
    try:
        root = ET.parse(urdf_path).getroot()
    except (OSError, ET.ParseError) as e:
        raise ObjectSetError(f"cannot read URDF {urdf_path}: {e}") from None
    link = root.find("link")
    materials = {m.get("name"): m for m in root.findall("material")}
    out = []
    for vis in ([] if link is None else link.findall("visual")):
        mesh = vis.find("geometry/mesh")
        if mesh is None:
            continue
        scale = [float(s) * global_scale for s in mesh.get("scale", "1 1 1").split()]
        scale = tuple(scale * 3 if len(scale) == 1 else scale)
        T = _origin(vis)
        T[:3, 3] *= global_scale
        rgba = None
        mat = vis.find("material")
        if mat is not None:
            color = mat.find("color")
            if color is None and mat.get("name") in materials:
                color = materials[mat.get("name")].find("color")
            if color is not None:
                rgba = tuple(float(c) for c in color.get("rgba").split())
        out.append(UrdfVisual(urdf_path.parent / mesh.get("filename"), scale, T, rgba))
    return out


# ---------------------------------------------------------------- the client wrapper

class Bullet:
    """One PyBullet physics client and the bodies in it.

    >>> with Bullet() as sim:
    ...     body = sim.add_mesh_body(spec, T_world_mesh)
    ...     sim.step(240)
    ...     T = sim.get_mesh_pose(body)
    """

    def __init__(self, physics: PhysicsConfig | None = None, gui: bool = False):
        self.physics = physics or PhysicsConfig()
        self.gui = gui
        self.client = connect(gui)
        self._tmp = tempfile.TemporaryDirectory(prefix="rede_bullet_")
        self._hull_files: dict[tuple, Path] = {}
        self._T_body_mesh: dict[int, np.ndarray] = {}
        self.time = 0.0
        self.reset()

    # ---- life cycle
    def reset(self) -> None:
        """Remove every body and restore gravity, time step and solver settings."""
        c, ph = self.client, self.physics
        c.resetSimulation()
        c.setGravity(0.0, 0.0, ph.gravity)
        c.setPhysicsEngineParameter(fixedTimeStep=ph.time_step, numSolverIterations=ph.solver_iterations,
                                    numSubSteps=0, deterministicOverlappingPairs=1)
        if self.gui:
            c.configureDebugVisualizer(pybullet.COV_ENABLE_GUI, 0)
        self._T_body_mesh.clear()
        self.time = 0.0

    def close(self) -> None:
        """Disconnect the client and delete the temporary hull files (idempotent)."""
        if self.client is not None:
            try:
                self.client.disconnect()
            except pybullet.error:
                pass
            self.client = None
        self._tmp.cleanup()

    def __enter__(self) -> "Bullet":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- bodies
    def _apply_contact(self, body_id: int) -> None:
        ph = self.physics
        self.client.changeDynamics(body_id, -1, lateralFriction=ph.lateral_friction,
                                   rollingFriction=ph.rolling_friction,
                                   spinningFriction=ph.spinning_friction,
                                   restitution=ph.restitution, linearDamping=ph.linear_damping,
                                   angularDamping=ph.angular_damping)

    def load_urdf(self, path: str | Path, pose: np.ndarray | None = None, scale: float = 1.0,
                  fixed: bool = False, contact: bool = True) -> int:
        """Load a URDF with its root link frame at ``pose`` (4, 4) (identity if None).

        ``contact`` applies this client's friction/restitution settings to the root link.
        """
        path = Path(path)
        if not path.is_file():
            raise ObjectSetError(f"URDF not found: {path}")
        pos, quat = matrix_to_pose(np.eye(4) if pose is None else pose)
        body = self.client.loadURDF(str(path), pos, quat, useFixedBase=fixed, globalScaling=scale)
        if contact:
            self._apply_contact(body)
        return body

    def hulls(self, spec: ObjectSpec) -> HullSet:
        """The convex parts (mesh units) this client simulates for ``spec``: its decomposition
        merged within ``physics.hull_tolerance`` (see :mod:`sim.scene.hulls`), cached on disk."""
        max_depth = self.physics.hull_tolerance / float(spec.scale)
        return load_hulls(Path(spec.collision_path), Path(spec.mesh_path), max_depth)

    def _hull_file(self, spec: ObjectSpec) -> Path:
        """A multi-part OBJ of the hulls, which PyBullet turns into a compound of convex hulls."""
        key = (Path(spec.collision_path), Path(spec.mesh_path), float(spec.scale))
        if key not in self._hull_files:
            out = Path(self._tmp.name) / f"hulls_{len(self._hull_files)}.obj"
            out.write_text(self.hulls(spec).to_obj())
            self._hull_files[key] = out
        return self._hull_files[key]

    def mesh_body_frame(self, spec: ObjectSpec) -> np.ndarray:
        """(4, 4) T_mesh_body: the body's inertial frame (centre of mass, principal axes of
        inertia) in the mesh frame, metres."""
        h = self.hulls(spec)
        T = np.eye(4)
        T[:3, :3] = h.axes
        T[:3, 3] = h.com * spec.scale
        return T

    def add_mesh_body(self, spec: ObjectSpec, T_world_mesh: np.ndarray, fixed: bool = False,
                      visual: bool | None = None) -> int:
        """Create a rigid body from ``spec`` with its mesh frame at ``T_world_mesh`` (4, 4).

        Collision: the convex parts of :meth:`hulls` scaled by ``spec.scale``; mass
        ``spec.mass`` (0 when ``fixed``) with the inertia of the parts at uniform density.
        ``visual`` (default: only with a GUI) also attaches ``spec.mesh_path`` for display.
        """
        c, s = self.client, float(spec.scale)
        T_mesh_body = self.mesh_body_frame(spec)
        T_body_mesh = invert_rigid(T_mesh_body)
        frame_pos, frame_quat = matrix_to_pose(T_body_mesh)
        col = c.createCollisionShape(pybullet.GEOM_MESH, fileName=str(self._hull_file(spec)),
                                     meshScale=[s, s, s], collisionFramePosition=frame_pos,
                                     collisionFrameOrientation=frame_quat)
        if col < 0:
            raise ObjectSetError(f"PyBullet cannot make a collision shape from {spec.collision_path}")
        vis = -1
        if visual if visual is not None else self.gui:
            vis = c.createVisualShape(pybullet.GEOM_MESH, fileName=str(spec.mesh_path), meshScale=[s, s, s],
                                      visualFramePosition=frame_pos, visualFrameOrientation=frame_quat)
        pos, quat = matrix_to_pose(np.asarray(T_world_mesh, float) @ T_mesh_body)
        mass = 0.0 if fixed else float(spec.mass)
        body = c.createMultiBody(baseMass=mass, baseCollisionShapeIndex=col, baseVisualShapeIndex=vis,
                                 basePosition=pos, baseOrientation=quat)
        if not fixed:
            c.changeDynamics(body, -1, localInertiaDiagonal=(mass * s * s * self.hulls(spec).inertia).tolist())
        self._apply_contact(body)
        self._T_body_mesh[body] = T_body_mesh
        return body

    def remove_body(self, body_id: int) -> None:
        self.client.removeBody(body_id)
        self._T_body_mesh.pop(body_id, None)

    # ---- state
    def get_body_pose(self, body_id: int) -> np.ndarray:
        """(4, 4) T_world_body of the body's inertial frame (what PyBullet reports)."""
        pos, quat = self.client.getBasePositionAndOrientation(body_id)
        return pose_to_matrix(pos, quat)

    def get_link_pose(self, body_id: int) -> np.ndarray:
        """(4, 4) pose of a URDF body's root link frame (inertial frame minus its URDF offset)."""
        info = self.client.getDynamicsInfo(body_id, -1)
        T_link_inertial = pose_to_matrix(info[3], info[4])
        return self.get_body_pose(body_id) @ invert_rigid(T_link_inertial)

    def get_mesh_pose(self, body_id: int) -> np.ndarray:
        """(4, 4) T_world_mesh of a body made by :meth:`add_mesh_body` (mesh frame in metres)."""
        try:
            T_body_mesh = self._T_body_mesh[body_id]
        except KeyError:
            raise KeyError(f"body {body_id} was not created by add_mesh_body") from None
        return self.get_body_pose(body_id) @ T_body_mesh

    def set_mesh_pose(self, body_id: int, T_world_mesh: np.ndarray) -> None:
        """Teleport a mesh body so that its mesh frame is at ``T_world_mesh``; zero velocity."""
        pos, quat = matrix_to_pose(np.asarray(T_world_mesh, float) @ invert_rigid(self._T_body_mesh[body_id]))
        self.client.resetBasePositionAndOrientation(body_id, pos, quat)
        self.client.resetBaseVelocity(body_id, [0, 0, 0], [0, 0, 0])

    def velocities(self, body_ids) -> tuple[np.ndarray, np.ndarray]:
        """Linear (n, 3) m/s and angular (n, 3) rad/s velocities of the bodies' inertial frames."""
        vel = [self.client.getBaseVelocity(b) for b in body_ids]
        lin = np.array([v[0] for v in vel], float).reshape(-1, 3)
        ang = np.array([v[1] for v in vel], float).reshape(-1, 3)
        return lin, ang

    def positions(self, body_ids) -> np.ndarray:
        """(n, 3) world positions of the bodies' inertial frames (centres of mass)."""
        return np.array([self.client.getBasePositionAndOrientation(b)[0] for b in body_ids],
                        float).reshape(-1, 3)

    def step(self, n: int = 1) -> None:
        """Advance the simulation by ``n`` fixed time steps."""
        step = self.client.stepSimulation
        for _ in range(n):
            step()
        self.time += n * self.physics.time_step
