"""A vacuum suction cup: its geometry, the seal test, mesh-based grasp candidates, and a
floating cup that the pick task drives like the floating Panda hand.

Frame.  A suction grasp is a (4, 4) TCP pose in the convention of :mod:`sim.grasp.gripper`:
+z is the approach (into the surface), the origin is the centre of the cup's rim, x is any
direction across the cup (a cup is symmetric about z).  The cup and its stem lie behind the
rim, at z < 0.

Seal.  A bellows cup seals on a surface patch when the whole rim lands on it: every sector of
the rim annulus finds surface facing the cup within the bellows' stroke, the rim's heights
depart from a plane by less than ``flatness`` (what the bellows absorb), and the patch's mean normal is
within ``max_normal_angle_deg`` of the cup's axis (:func:`seal_holds`, pure).  The same test
proposes grasps from the mesh (:func:`sample_suction_grasps`) and decides, in simulation,
whether the cup that touched an object holds it (:class:`FloatingSuctionCup`): there the
object's true surface is tested at the cup's simulated pose.

Holding.  A seal is a fixed constraint between cup and object whose force is bounded by the
vacuum (``vacuum_pressure`` x rim area) and, for an object held away from its centre of mass,
by the moment the rim can take (the force times the rim radius over the lever of the weight):
a heavy object held at its far end sags off the cup and counts as dropped.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from rede.core.config import ConfigError, require
from rede.core.transforms import invert_rigid
from sim.grasp.robot import _Robot
from sim.scene.bullet import matrix_to_pose, pose_to_matrix
from sim.scene.quiet import import_pybullet

pybullet = import_pybullet()  # without its banner on stderr

#: an unsealed cup touching nothing reports this "width" (the hand's API), a sealed one 1.0
OPEN, SEALED = 0.0, 1.0


#: SuctionConfig fields that only planning reads: they leave the grasp sets' cache keys alone
PLANNING_ONLY = ("observed_seal", "observed_window", "seat_shift", "seal_checks")


@dataclass
class SuctionConfig:
    """The cup, its seal and its vacuum."""
    radius: float = field(default=0.012, metadata={"help": "rim radius, m"})
    cup_height: float = field(default=0.02, metadata={"help": "cup length behind the rim, m"})
    stem_half: float = field(default=0.01, metadata={
        "help": "half width of the square stem behind the cup, m"})
    stem_length: float = field(default=0.15, metadata={"help": "stem length, m"})
    stroke: float = field(default=0.012, metadata={
        "help": "bellows stroke: the rim reaches surface up to this far ahead of it, m (the "
                "simulated cup stops on the object's convex collision parts, which stand up "
                "to about a centimetre proud of its concave surface)"})
    flatness: float = field(default=0.003, metadata={
        "help": "largest spread of the surface heights under the rim about their plane that "
                "still seals, m"})
    max_normal_angle_deg: float = field(default=20.0, metadata={
        "help": "largest angle between the patch's mean normal and the cup axis, degrees"})
    sectors: int = field(default=12, metadata={
        "help": "rim sectors that must each land on facing surface"})
    vacuum_pressure: float = field(default=60000.0, metadata={
        "help": "pressure difference across the sealed cup, Pa"})
    overtravel: float = field(default=0.01, metadata={
        "help": "an unsealed cup's approach goes this far past the grasp and stops at contact, m"})
    max_drift: float = field(default=0.01, metadata={
        "help": "an object that moves this far (m) from where it sealed has fallen off"})
    mass: float = field(default=0.3, metadata={"help": "cup and stem mass, kg"})
    max_simulated: int = field(default=48, metadata={
        "help": "most seal candidates verified by simulated lifts per object (spread over "
                "its faces)"})
    hold_safety: float = field(default=0.6, metadata={
        "help": "planning keeps the suction grasps whose weight moment about the rim (the "
                "object's mass from its model, the lever at the estimated pose) is at most "
                "this fraction of what the rim holds (force x radius)"})
    candidates: int = field(default=400, metadata={
        "help": "planning adds this many seal-tested (not simulated) grasps from the mesh to "
                "an object's verified ones, as the jaw's turned variants (0: off)"})
    candidate_margin: float = field(default=0.004, metadata={
        "help": "those added candidates must seal with a rim this much wider (m): room for "
                "the pose error the simulated lifts test the verified ones against"})
    collision_margin: float = field(default=0.005, metadata={
        "help": "extra clearance (m) the cup's path keeps from observed points, on top of "
                "the pick's: the simulated neighbours' convex parts stand proud of what the "
                "camera sees"})
    observed_seal: bool = field(default=True, metadata={
        "help": "planning re-seats suction grasps on the target's observed surface and runs "
                "first those whose observed patch passes the seal test (seat_on_observed); "
                "the others stay as a fallback"})
    observed_window: float = field(default=0.015, metadata={
        "help": "observed points this far (m) before or behind a grasp's rim plane take part "
                "in its observed seal test: room for the pose error along the approach"})
    seat_shift: float = field(default=0.008, metadata={
        "help": "the observed seal test may move a grasp's axis across the surface by up to "
                "this much (m) to find a patch that seals"})
    seal_checks: int = field(default=200, metadata={
        "help": "most ranked suction candidates tested on the observed surface per pick"})
    max_approach_angle_deg: float = field(default=50.0, metadata={
        "help": "largest angle between a suction approach and straight down, degrees"})
    lever_scale: float = field(default=0.05, metadata={
        "help": "planning ranks a suction grasp's score times exp(-lever / this), the lever "
                "being its horizontal distance from the estimated centre of mass, m"})

    def __post_init__(self):
        p = "suction "
        require(self, "positive", "radius", "cup_height", "stem_half", "stem_length", "stroke",
                "flatness", "vacuum_pressure", "max_drift", "mass", "lever_scale", prefix=p)
        require(self, "non_negative", "overtravel", "candidate_margin", "collision_margin",
                prefix=p)
        require(self, "count1", "max_simulated", prefix=p)
        require(self, "count", "candidates", prefix=p)
        require(self, "positive", "observed_window", prefix=p)
        require(self, "non_negative", "seat_shift", prefix=p)
        require(self, "count1", "seal_checks", prefix=p)
        require(self, "fraction", "hold_safety", prefix=p)
        if self.stem_half > self.radius:
            raise ConfigError(f"suction stem_half ({self.stem_half}) must not exceed the rim "
                              f"radius ({self.radius})")
        if not 0 < self.max_normal_angle_deg < 90:
            raise ConfigError(f"suction max_normal_angle_deg must be in (0, 90), got "
                              f"{self.max_normal_angle_deg!r}")
        if not 0 < self.max_approach_angle_deg <= 90:
            raise ConfigError(f"suction max_approach_angle_deg must be in (0, 90], got "
                              f"{self.max_approach_angle_deg!r}")
        if int(self.sectors) != self.sectors or self.sectors < 3:
            raise ConfigError(f"suction sectors must be an integer >= 3, got {self.sectors!r}")

    @property
    def max_force(self) -> float:
        """N: the vacuum's pull on the sealed rim area."""
        return float(self.vacuum_pressure * np.pi * self.radius ** 2)

    def max_lever(self, mass: float, gravity: float = 9.81) -> float:
        """m: the longest horizontal lever at which planning lets the cup hold ``mass`` kg
        (``hold_safety`` x force x radius / weight)."""
        if mass <= 0:
            return float("inf")
        return float(self.hold_safety * self.max_force * self.radius / (mass * gravity))


# ----------------------------------------------------------------------- geometry (pure)

@dataclass(frozen=True)
class SuctionGeometry:
    """Boxes bounding the cup and its stem in the TCP frame, in the interface of
    :class:`sim.grasp.gripper.GripperGeometry` (``boxes``, ``corners``, the "pad" region),
    so the planner's collision, floor and support checks apply to the cup unchanged.

    The cup box stops ``face_gap`` short of the rim so that the surface it seals on is not a
    collision; the "pads" are the rim disc, the region whose observed points support a grasp.
    """
    radius: float = 0.012
    cup_height: float = 0.02
    stem_half: float = 0.01
    stem_length: float = 0.15
    face_gap: float = 0.004

    @classmethod
    def from_config(cls, cfg: SuctionConfig) -> "SuctionGeometry":
        return cls(cfg.radius, cfg.cup_height, cfg.stem_half, cfg.stem_length)

    @property
    def pad_half_y(self) -> float:
        return self.radius

    @property
    def pad_z(self) -> tuple[float, float]:
        return (-0.004, 0.004)

    @property
    def width(self) -> float:
        """The "opening" a suction grasp records: the rim's diameter."""
        return 2 * self.radius

    def boxes(self, width: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Centres (2, 3) and half sizes (2, 3) of the cup and stem boxes (``width`` ignored)."""
        cup_lo, cup_hi = -self.cup_height, -self.face_gap
        stem_lo, stem_hi = -self.cup_height - self.stem_length, -self.cup_height
        centers = np.array([[0.0, 0.0, (cup_lo + cup_hi) / 2], [0.0, 0.0, (stem_lo + stem_hi) / 2]])
        halves = np.array([[self.radius, self.radius, (cup_hi - cup_lo) / 2],
                           [self.stem_half, self.stem_half, (stem_hi - stem_lo) / 2]])
        return centers, halves

    def corners(self, width: float | None = None) -> np.ndarray:
        """(2, 8, 3) corners of the cup and stem boxes; the rim's lowest point is the cup
        box's front face plus ``face_gap`` (the floor check keeps it above the floor too)."""
        centers, halves = self.boxes()
        halves = halves.copy()
        centers = centers.copy()
        centers[0, 2] += self.face_gap / 2           # the floor check sees the whole cup
        halves[0, 2] += self.face_gap / 2
        signs = np.array(np.meshgrid([-1, 1], [-1, 1], [-1, 1], indexing="ij")).reshape(3, 8).T
        return centers[:, None] + signs[None] * halves[:, None]


def _rim_sectors(P: np.ndarray, sectors: int) -> np.ndarray:
    """(N,) int: which of ``sectors`` equal angular sectors about the z axis each of the
    points ``P`` (N, 3) falls in."""
    k = ((np.arctan2(P[:, 1], P[:, 0]) + np.pi) / (2 * np.pi) * sectors).astype(int)
    return np.minimum(k, sectors - 1)


def seal_holds(points: np.ndarray, normals: np.ndarray, radius: float, stroke: float,
               flatness: float, max_normal_angle: float, sectors: int = 12,
               behind: float = 0.004) -> bool:
    """Whether a cup at the origin, axis +z, rim ``radius``, seals on the surface given by
    ``points`` (N, 3) and their outward ``normals`` (N, 3) in the TCP frame (metres).

    The rim annulus (0.8 to 1.0 x ``radius`` from the axis) must find surface facing the cup
    (normal within 60 degrees of -z) between ``behind`` m behind the rim and ``stroke`` m ahead of it in
    every one of ``sectors`` angular sectors; the first such surface in each sector (the
    nearest point) must lie within ``flatness`` of the plane through all of them (the bellows
    take up a tilt, not a step or a curve); and the mean normal of the facing points under
    the whole rim disc must be within ``max_normal_angle`` (rad) of -z.
    """
    P = np.asarray(points, float).reshape(-1, 3)
    N = np.asarray(normals, float).reshape(-1, 3)
    rho = np.hypot(P[:, 0], P[:, 1])
    window = (P[:, 2] >= -behind) & (P[:, 2] <= stroke)
    facing = N[:, 2] < -0.5                # within 60 degrees of facing the cup
    disc = window & facing & (rho <= radius)
    if not disc.any():
        return False
    mean = N[disc].mean(0)
    norm = np.linalg.norm(mean)
    if norm == 0 or -mean[2] / norm < np.cos(max_normal_angle):
        return False
    rim = disc & (rho >= 0.8 * radius)
    sector = _rim_sectors(P[rim], sectors)
    heights = np.full(sectors, np.inf)
    np.minimum.at(heights, sector, P[rim, 2])
    if not np.all(np.isfinite(heights)):
        return False
    # the nearest rim point of each sector; their heights about the plane through them
    Q = P[rim]
    first = np.array([np.flatnonzero((sector == k) & (Q[:, 2] == heights[k]))[0]
                      for k in range(sectors)])
    A = np.column_stack([np.ones(sectors), Q[first, 0], Q[first, 1]])
    coef, *_ = np.linalg.lstsq(A, heights, rcond=None)
    resid = heights - A @ coef
    return float(resid.max() - resid.min()) <= flatness


def _observed_patch(P: np.ndarray, radius: float, flatness: float, max_normal_angle: float,
                    sectors: int, min_points: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The plane (centroid (3,), unit normal (3,) facing -z) of the observed points ``P``
    (N, 3, TCP frame, already within the window) under a rim of ``radius`` on the z axis, or
    None when they would not seal (see :func:`seat_on_observed`)."""
    P = P[np.hypot(P[:, 0], P[:, 1]) <= radius]
    if len(P) < max(min_points, 3):
        return None
    rim = P[np.hypot(P[:, 0], P[:, 1]) >= 0.8 * radius]       # the rim, as in seal_holds
    if len(np.unique(_rim_sectors(rim, sectors))) < sectors:
        return None
    c = P.mean(0)
    n = np.linalg.svd(P - c, full_matrices=False)[2][2]
    if n[2] > 0:
        n = -n                                    # the normal that faces the cup (-z side)
    lo, hi = np.percentile((P - c) @ n, [5, 95])
    if hi - lo > flatness or -n[2] < np.cos(max_normal_angle):
        return None
    return c, n


def seat_on_observed(T_world_grasp: np.ndarray, observed: np.ndarray, radius: float,
                     flatness: float, max_normal_angle: float, sectors: int = 12,
                     window: float = 0.015, min_points: int = 12, max_shift: float = 0.0,
                     shift_step: float = 0.002) -> np.ndarray | None:
    """One suction grasp (4, 4) re-seated on the target's *observed* surface, or None when
    no observed patch near it would seal.

    A grasp placed by an estimated pose lands a few millimetres off, which puts the rim over
    a face's edge or tilts it against the face: the bellows take up neither.  The camera sees
    the true surface, so the patch is tested there, as Dex-Net-style planners test suction on
    the point cloud.  The ``observed`` points (N, 3, world, the target's own mask) within
    ``radius`` of the grasp's axis and ``window`` m of its rim plane must number at least
    ``min_points``, cover every one of ``sectors`` sectors of the rim (0.8 to 1.0 x
    ``radius``, as :func:`seal_holds`), depart
    from their least-squares plane by at most ``flatness`` (5th to 95th percentile, so that
    depth noise is not a step) and face the cup within ``max_normal_angle`` (rad).  When the
    patch on the grasp's own axis fails, axes moved across it by up to ``max_shift`` (a grid
    of ``shift_step``, nearest first) are tried.  The grasp returned has +z against the
    passing plane's normal, the rim's centre where the (moved) axis meets that plane, and x
    the old x made orthogonal to the new axis (metres, radians)."""
    T = np.asarray(T_world_grasp, float)
    P = (np.asarray(observed, float).reshape(-1, 3) - T[:3, 3]) @ T[:3, :3]   # TCP frame
    P = P[(np.hypot(P[:, 0], P[:, 1]) <= radius + max_shift) & (np.abs(P[:, 2]) <= window)]
    k = int(np.floor(max_shift / shift_step + 1e-9)) if max_shift > 0 and shift_step > 0 else 0
    grid = np.arange(-k, k + 1) * shift_step
    shifts = np.array([(x, y, 0.0) for x in grid for y in grid if np.hypot(x, y) <= max_shift + 1e-12])
    for d in shifts[np.argsort(np.linalg.norm(shifts, axis=1), kind="stable")]:
        plane = _observed_patch(P - d, radius, flatness, max_normal_angle, sectors, min_points)
        if plane is None:
            continue
        c, n = plane
        z = -n
        x = np.array([1.0, 0.0, 0.0]) - z[0] * z
        x /= np.linalg.norm(x)
        origin = d + np.array([0.0, 0.0, float(c @ n) / n[2]])   # the axis meets the plane
        out = np.eye(4)
        out[:3, :3] = T[:3, :3] @ np.column_stack([x, np.cross(z, x), z])
        out[:3, 3] = T[:3, :3] @ origin + T[:3, 3]
        return out
    return None


def _frames_against(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """TCP frames (N, 4, 4) at ``points`` (N, 3) whose +z is against the unit outward
    ``normals`` (N, 3) (approaching the surface head-on)."""
    z = -np.asarray(normals, float)
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    ref = np.where(np.abs(z[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    x = np.cross(z, ref)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    y = np.cross(z, x)
    T = np.tile(np.eye(4), (len(z), 1, 1))
    T[:, :3, 0], T[:, :3, 1], T[:, :3, 2], T[:, :3, 3] = x, y, z, points
    return T


def surface_density_points(mesh, per_square_mm: float = 1.5, max_points: int = 250000,
                           seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Area-uniform surface points (N, 3) and their face normals (N, 3) of ``mesh`` (metres),
    about ``per_square_mm`` per mm^2 (at most ``max_points``): dense enough for the rim test."""
    import trimesh
    n = int(np.clip(mesh.area * 1e6 * per_square_mm, 2000, max_points))
    pts, face = trimesh.sample.sample_surface(mesh, n, seed=seed)
    return np.asarray(pts, float), np.asarray(mesh.face_normals[face], float)


def sample_suction_grasps(mesh, n_candidates: int, rng: np.random.Generator,
                          cfg: SuctionConfig | None = None,
                          surface: tuple[np.ndarray, np.ndarray] | None = None
                          ) -> tuple[np.ndarray, np.ndarray]:
    """Suction grasps on ``mesh`` (trimesh, metres): poses (G, 4, 4) and "widths" (G,) (the
    rim diameter).  ``n_candidates`` area-uniform surface points, each approached head-on
    against its face normal, kept when :func:`seal_holds` on the mesh surface (``surface``:
    points and normals, default :func:`surface_density_points`)."""
    from scipy.spatial import cKDTree
    cfg = cfg or SuctionConfig()
    pts, nrm = surface if surface is not None else surface_density_points(
        mesh, seed=int(rng.integers(2**31)))
    idx = rng.choice(len(pts), size=min(int(n_candidates), len(pts)), replace=False)
    T = _frames_against(pts[idx], nrm[idx])
    tree = cKDTree(pts)
    reach = float(np.hypot(cfg.radius, max(cfg.stroke, 0.004)))
    keep = np.zeros(len(T), bool)
    for i, near in enumerate(tree.query_ball_point(pts[idx], reach)):
        near = np.asarray(near, int)
        R, t = T[i, :3, :3], T[i, :3, 3]
        keep[i] = seal_holds((pts[near] - t) @ R, nrm[near] @ R, cfg.radius, cfg.stroke,
                             cfg.flatness, np.radians(cfg.max_normal_angle_deg), cfg.sectors)
    return T[keep], np.full(int(keep.sum()), 2 * cfg.radius)


# ----------------------------------------------------------------------- the floating cup

class FloatingSuctionCup(_Robot):
    """A suction cup on a stem, without an arm, held by a fixed constraint that follows the
    commanded TCP (like :class:`sim.grasp.robot.FloatingHand`), with the hand's interface:
    ``open`` releases the vacuum, ``close`` tries to seal on what the rim touches.

    The cup seals only on bodies whose surface it knows (:meth:`register`: points and normals
    in the body's mesh frame, with that frame's pose in the body frame).  While unsealed,
    :meth:`move_tcp` goes up to ``overtravel`` past its goal along the approach and stops at
    the first contact, as a guarded move does.
    """

    #: the pick task's failure names for a cup
    failure_names = {"missed": "no_seal", "slipped": "dropped"}

    def __init__(self, sim, T_world_tcp: np.ndarray | None = None,
                 cfg: SuctionConfig | None = None, speed: float = 0.3,
                 angular_speed: float = 1.5, max_force: float = 300.0):
        super().__init__(sim, speed, angular_speed)
        self.cfg = cfg or SuctionConfig()
        self.geometry = SuctionGeometry.from_config(self.cfg)
        c, g = self.client, self.geometry
        (cup_c, stem_c), (cup_h, stem_h) = g.boxes()
        cup_z = -g.cup_height / 2                       # the physical cup reaches the rim
        col = c.createCollisionShapeArray(
            [pybullet.GEOM_CYLINDER, pybullet.GEOM_BOX], radii=[g.radius, 0.0],
            lengths=[g.cup_height, 0.0], halfExtents=[[0, 0, 0], stem_h.tolist()],
            collisionFramePositions=[[0, 0, cup_z], stem_c.tolist()])
        vis = c.createVisualShapeArray(
            [pybullet.GEOM_CYLINDER, pybullet.GEOM_BOX], radii=[g.radius, 0.0],
            lengths=[g.cup_height, 0.0], halfExtents=[[0, 0, 0], stem_h.tolist()],
            visualFramePositions=[[0, 0, cup_z], stem_c.tolist()],
            rgbaColors=[[0.2, 0.5, 0.9, 1.0], [0.6, 0.6, 0.6, 1.0]])
        T = np.eye(4) if T_world_tcp is None else np.asarray(T_world_tcp, float)
        pos, quat = matrix_to_pose(T)
        # the base frame is the TCP; PyBullet puts the inertial frame there too
        self.body = c.createMultiBody(baseMass=self.cfg.mass, baseCollisionShapeIndex=col,
                                      baseVisualShapeIndex=vis, basePosition=pos,
                                      baseOrientation=quat)
        c.changeDynamics(self.body, -1, lateralFriction=1.0)
        self.max_force = float(max_force)
        self.constraint = c.createConstraint(self.body, -1, -1, -1, pybullet.JOINT_FIXED,
                                             [0, 0, 0], [0, 0, 0], [0, 0, 1])
        self.surfaces: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}
        self.sealed: int | None = None
        self._seal = None
        self._T_cup_obj: np.ndarray | None = None
        self.last_seal: str | None = None          # why the last close did or did not seal
        self.reset(T)

    # ---- surfaces the cup can seal on
    def register(self, body: int, points_mesh: np.ndarray, normals_mesh: np.ndarray,
                 T_body_mesh: np.ndarray) -> None:
        """Let the cup seal on ``body``: its surface points (N, 3) and outward normals (N, 3)
        in its mesh frame, and ``T_body_mesh`` (4, 4) the mesh frame in the body frame."""
        T = np.asarray(T_body_mesh, float)
        self.surfaces[int(body)] = (np.asarray(points_mesh, float) @ T[:3, :3].T + T[:3, 3],
                                    np.asarray(normals_mesh, float) @ T[:3, :3].T, T)

    def forget(self, body: int) -> None:
        """Stop tracking ``body`` (it was removed); a seal on it is released."""
        if self.sealed == body:
            self.release()
        self.surfaces.pop(int(body), None)

    # ---- pose
    def reset(self, T_world_tcp: np.ndarray, width: float | None = None) -> None:
        """Teleport the cup to ``T_world_tcp`` (4, 4), at rest, vacuum off."""
        self.release()
        pos, quat = matrix_to_pose(np.asarray(T_world_tcp, float))
        self.client.resetBasePositionAndOrientation(self.body, pos, quat)
        self.client.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0])
        self.client.changeConstraint(self.constraint, pos, quat, maxForce=self.max_force)

    def _command(self, T_world_tcp: np.ndarray, quat: np.ndarray) -> None:
        self.client.changeConstraint(self.constraint, list(T_world_tcp[:3, 3]), list(quat),
                                     maxForce=self.max_force)

    def tcp_pose(self) -> np.ndarray:
        """(4, 4) T_world_tcp of the cup as simulated."""
        return self._pose(*self.client.getBasePositionAndOrientation(self.body))

    @property
    def approach_slack(self) -> float:
        """m: how far short of its grasp the cup may stop (on the object's collision parts)
        and still seal: the bellows' stroke."""
        return float(self.cfg.stroke)

    def _touching_anything(self) -> bool:
        return any(p[2] != self.body for p in self.client.getContactPoints(self.body))

    def move_tcp(self, T_world_tcp: np.ndarray, max_steps: int = 1000, tol: float = 0.002,
                 rot_tol: float = np.radians(2.0)) -> bool:
        """Straight-line motion to ``T_world_tcp`` (4, 4).  Sealed: as the hand's.  Unsealed:
        a guarded approach up to ``overtravel`` past the goal along its +z that stops at the
        first contact; True when it stopped within ``overtravel`` + ``tol`` of the goal."""
        if self.sealed is not None or self.cfg.overtravel <= 0:
            return super().move_tcp(T_world_tcp, max_steps, tol, rot_tol)
        from sim.grasp.robot import pose_error
        goal = np.asarray(T_world_tcp, float)
        past = goal.copy()
        past[:3, 3] += goal[:3, 2] * self.cfg.overtravel
        _, touched, _ = self.follow_line(past, max_steps, stop=self._touching_anything)
        if touched:                                  # hold the cup where it met the surface
            pos, quat = matrix_to_pose(self.tcp_pose())
            self.client.changeConstraint(self.constraint, pos, quat, maxForce=self.max_force)
        e_t, e_r = pose_error(self.tcp_pose(), goal)
        return e_t <= self.cfg.overtravel + tol and e_r <= max(rot_tol, np.radians(5.0))

    # ---- vacuum
    def open(self, width: float | None = None) -> float:
        """Vacuum off: release what is held."""
        self.release()
        return OPEN

    def release(self) -> None:
        if self._seal is not None:
            self.client.removeConstraint(self._seal)
        self._seal, self.sealed, self._T_cup_obj = None, None, None

    def _poses(self, body: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(T_world_cup, T_world_body, T_cup_body) (4, 4) each, as simulated now."""
        T_cup = self.tcp_pose()
        T_obj = pose_to_matrix(*self.client.getBasePositionAndOrientation(body))
        return T_cup, T_obj, invert_rigid(T_cup) @ T_obj

    def _seal_on(self, body: int) -> bool:
        pts, nrm, _ = self.surfaces[body]
        T = self._poses(body)[2]                                # object body in the cup frame
        local, local_n = pts @ T[:3, :3].T + T[:3, 3], nrm @ T[:3, :3].T
        reach = np.hypot(self.cfg.radius, self.cfg.stroke) + 1e-3
        near = np.einsum("ij,ij->i", local, local) <= reach ** 2
        return seal_holds(local[near], local_n[near], self.cfg.radius, self.cfg.stroke,
                          self.cfg.flatness, np.radians(self.cfg.max_normal_angle_deg),
                          self.cfg.sectors)

    def close(self, force: float | None = None) -> float:
        """Vacuum on: seal on the first registered body the rim touches and passes
        :func:`seal_holds` on; :data:`SEALED` then, else :data:`OPEN` (``force`` ignored: the
        vacuum sets the hold).  ``last_seal`` says what happened ("sealed", "no_contact",
        "no_seal")."""
        self.release()
        c = self.client
        touched = [b for b in self.surfaces
                   if c.getClosestPoints(self.body, b, self.cfg.stroke + 1e-3)]
        if not touched:
            self.last_seal = "no_contact"
            return OPEN
        for body in touched:
            if self._seal_on(body):
                self._attach(body)
                self.last_seal = "sealed"
                return SEALED
        self.last_seal = "no_seal"
        return OPEN

    def _attach(self, body: int) -> None:
        c = self.client
        T_cup, T_obj, T = self._poses(body)
        pos, quat = matrix_to_pose(T)
        self._seal = c.createConstraint(self.body, -1, body, -1, pybullet.JOINT_FIXED, [0, 0, 0],
                                        pos, [0, 0, 0], quat, [0, 0, 0, 1])
        # the rim holds the weight, or less when the weight pulls at a lever (peeling)
        mass = float(c.getDynamicsInfo(body, -1)[0])
        lever = float(np.linalg.norm((T_obj[:3, 3] - T_cup[:3, 3])[:2]))
        limit = self.cfg.max_force
        if lever > self.cfg.radius and mass > 0:
            limit = min(limit, self.cfg.max_force * self.cfg.radius / lever)
        c.changeConstraint(self._seal, maxForce=float(limit))
        self.sealed, self._T_cup_obj = body, T

    def _still_held(self) -> bool:
        """Whether the sealed object sits where it sealed (within ``max_drift``); releases the
        seal when it does not (it fell off)."""
        if self.sealed is None:
            return False
        drift = self._poses(self.sealed)[2]
        if np.linalg.norm(drift[:3, 3] - self._T_cup_obj[:3, 3]) > self.cfg.max_drift:
            self.release()
            return False
        return True

    def grasp_width(self) -> float:
        return SEALED if self.sealed is not None else OPEN

    def in_contact_with(self, body_id: int) -> bool:
        """Whether the cup holds ``body_id`` (sealed, not fallen off) or touches it."""
        if self.sealed == body_id:
            return self._still_held()
        return bool(self.client.getContactPoints(self.body, body_id))

    def fingers_in_contact_with(self, body_id: int) -> tuple[bool, bool]:
        """The hand's two-finger query, for a cup: (held, held)."""
        held = self.sealed == body_id and self._still_held()
        return held, held
