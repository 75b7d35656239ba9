"""Where the poses that ``rede/PickClutter-v0`` acts on come from.

One small interface, taken by the environment's users and by ``rede grasp``::

    source.estimate(obs, info) -> {obj_id: (T (4, 4) camera frame, score float)}
    source.kind                # "pose": T is T_cam_model; "grasp": T is a TCP grasp pose

Sources (:func:`make_pose_source` builds them by name):

- ``oracle``: the true pose of every visible object (``info["true_poses"]``, the
  environment's documented ground truth, as SceneReplica's oracle);
- ``noisy``: the true pose rotated by ``rotation_deg`` about a random axis through the
  object's centre and shifted by ``translation`` metres in a random direction (fixed sizes,
  random directions), so that success can be read against a known error;
- ``rede``: a REDE checkpoint (:class:`rede.api.PoseEstimator`, imported only when this source
  is made) on the observed RGB-D frame and visible masks; ``model_frame="ycbv"`` maps a model
  trained in the YCB-Video model frame back to the mesh frame;
- ``centroid``: model-free, no pose at all: a top-down grasp at the centroid of the mask's
  depth points, closing across the points' principal (longest) horizontal axis.

:func:`choose_target` picks the object to act on (highest score, then topmost), optionally
only among those a planner can grasp; :func:`make_action` builds the environment's action.
"""
from __future__ import annotations

from typing import Callable, Protocol

import numpy as np

from rede.core.errors import UserError
from rede.core.transforms import backproject_depth, invert_rigid

SOURCES = ("oracle", "noisy", "rede", "centroid")
POLICIES = ("score", "topmost")


class PoseSourceError(UserError):
    """A pose source cannot be made from the given options; the message names them."""


class PoseSource(Protocol):
    name: str
    kind: str

    def estimate(self, obs: dict, info: dict) -> dict[int, tuple[np.ndarray, float]]:
        ...


def visible_ids(obs: dict) -> list[int]:
    """obj_ids of the visible objects of an observation (padding dropped)."""
    return [int(i) for i in np.asarray(obs["ids"]).reshape(-1) if i > 0]


def visible_masks(obs: dict) -> dict[int, np.ndarray]:
    """{obj_id: (H, W) bool} visible masks of an observation."""
    ids = np.asarray(obs["ids"]).reshape(-1)
    return {int(i): np.asarray(obs["masks"][k], bool) for k, i in enumerate(ids) if i > 0}


# ----------------------------------------------------------------------- oracle sources

class OraclePoseSource:
    """The true poses of the visible objects (score 1)."""
    name, kind = "oracle", "pose"

    def estimate(self, obs: dict, info: dict) -> dict[int, tuple[np.ndarray, float]]:
        truth = info.get("true_poses")
        if truth is None:
            raise PoseSourceError("the oracle pose source needs info['true_poses'] from "
                                  "rede/PickClutter-v0")
        return {i: (np.asarray(truth[i], float).copy(), 1.0) for i in visible_ids(obs) if i in truth}


def perturb_pose(T: np.ndarray, center: np.ndarray, translation: float, rotation: float,
                 rng: np.random.Generator) -> np.ndarray:
    """(4, 4) pose ``T`` rotated by exactly ``rotation`` rad about a uniformly random axis
    through the model point ``center`` (3,), then shifted by exactly ``translation`` m in a
    uniformly random direction."""
    from scipy.spatial.transform import Rotation
    axis, shift = rng.normal(size=3), rng.normal(size=3)
    R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * rotation).as_matrix()
    c = T[:3, :3] @ center + T[:3, 3]
    J = np.eye(4)
    J[:3, :3] = R
    J[:3, 3] = c - R @ c + translation * shift / np.linalg.norm(shift)
    return J @ T


class NoisyOraclePoseSource:
    """True poses with a translation (m) and rotation (degrees) error of fixed size.

    ``centers`` {obj_id: (3,)} model-frame points rotated about (default: the origin);
    :func:`make_pose_source` passes the mesh centroids.
    """
    name, kind = "noisy", "pose"

    def __init__(self, translation: float = 0.01, rotation_deg: float = 5.0, seed: int = 0,
                 centers: dict[int, np.ndarray] | None = None):
        if translation < 0 or rotation_deg < 0:
            raise PoseSourceError(f"noise sizes must be >= 0, got translation={translation}, "
                                  f"rotation_deg={rotation_deg}")
        self.translation, self.rotation = float(translation), np.radians(rotation_deg)
        self.rng = np.random.default_rng(seed)
        self.centers = centers or {}

    def estimate(self, obs: dict, info: dict) -> dict[int, tuple[np.ndarray, float]]:
        out = {}
        for i, (T, _) in OraclePoseSource().estimate(obs, info).items():
            c = np.asarray(self.centers.get(i, np.zeros(3)), float)
            out[i] = (perturb_pose(T, c, self.translation, self.rotation, self.rng), 1.0)
        return out


# ----------------------------------------------------------------------- REDE

class RedePoseSource:
    """A REDE checkpoint on the observed frame; ``model_frame`` is the frame it was trained
    in: "mesh" (datagen's default) or "ycbv" (then ``objects`` must give ``T_to_ycbv``)."""
    name, kind = "rede", "pose"

    def __init__(self, ckpt, objects=None, model_frame: str = "mesh", device: str = "cpu",
                 icp: bool = False, multi_start: bool = False,
                 multi_start_options: dict | None = None):
        from rede.api import PoseEstimator  # lazily: the env never needs rede
        self.estimator = PoseEstimator.from_checkpoint(ckpt, device=device, icp=icp,
                                                       multi_start=multi_start,
                                                       multi_start_options=multi_start_options)
        if model_frame not in ("mesh", "ycbv"):
            raise PoseSourceError(f"model_frame must be 'mesh' or 'ycbv', got {model_frame!r}")
        self.T_model_mesh: dict[int, np.ndarray] = {}
        if model_frame == "ycbv":
            for spec in objects or []:
                T = spec.transform_to_ycbv()
                if T is None:
                    raise PoseSourceError(f"model_frame 'ycbv' needs T_g16k_to_ycbv for "
                                          f"{spec.name} in objects.json")
                self.T_model_mesh[spec.obj_id] = T

    def estimate(self, obs: dict, info: dict) -> dict[int, tuple[np.ndarray, float]]:
        import warnings
        masks = {i: m for i, m in visible_masks(obs).items() if i in self.estimator.obj_ids}
        if not masks:
            return {}
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")          # objects it cannot estimate are left out
            res = self.estimator.estimate(np.asarray(obs["rgb"]), np.asarray(obs["depth"]),
                                          np.asarray(obs["K"], float), masks)
        out = {}
        for i, (R, t, score) in res.items():
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = R, t
            out[int(i)] = (T @ self.T_model_mesh.get(int(i), np.eye(4)), float(score))
        return out


# ----------------------------------------------------------------------- model-free baseline

def centroid_grasp(points_world: np.ndarray, floor_z: float, grasp_depth: float = 0.02,
                   tip_clearance: float = 0.012) -> np.ndarray | None:
    """A top-down grasp (4, 4) world TCP pose on an object's visible points (N, 3) world:
    at their centroid, ``grasp_depth`` below it (but the fingertips ``tip_clearance`` above
    ``floor_z``), closing across the principal horizontal axis.  None with < 10 points."""
    pts = np.asarray(points_world, float)
    if len(pts) < 10:
        return None
    c = pts.mean(0)
    xy = pts[:, :2] - c[:2]
    w, v = np.linalg.eigh(xy.T @ xy / len(xy))
    major = np.append(v[:, np.argmax(w)], 0.0)
    x = np.cross([0.0, 0.0, 1.0], major)                 # closing: across the major axis
    x /= np.linalg.norm(x)
    z = np.array([0.0, 0.0, -1.0])
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = x, np.cross(z, x), z
    T[:3, 3] = c[0], c[1], max(c[2] - grasp_depth, floor_z + tip_clearance)
    return T


class CentroidGraspSource:
    """The model-free baseline: :func:`centroid_grasp` on each visible mask (score 1).
    The floor is taken as the 2nd percentile height of the whole depth cloud."""
    name, kind = "centroid", "grasp"

    def __init__(self, grasp_depth: float = 0.02):
        self.grasp_depth = float(grasp_depth)

    def estimate(self, obs: dict, info: dict) -> dict[int, tuple[np.ndarray, float]]:
        K = np.asarray(obs["K"], float)
        T_wc = np.asarray(obs["camera_pose"], float)
        depth = np.asarray(obs["depth"], np.float32)

        def world(mask=None):
            p = backproject_depth(depth, K, mask)
            return p @ T_wc[:3, :3].T + T_wc[:3, 3]
        everything = world()
        if not len(everything):
            return {}
        floor = float(np.percentile(everything[:, 2], 2))
        T_cw = invert_rigid(T_wc)
        out = {}
        for i, m in visible_masks(obs).items():
            T = centroid_grasp(world(m), floor, self.grasp_depth)
            if T is not None:
                out[i] = (T_cw @ T, 1.0)
        return out


# ----------------------------------------------------------------------- choosing and acting

def make_action(obj_id: int, T: np.ndarray, score: float = 1.0, kind: str = "pose") -> dict:
    """The environment action for an estimate (``kind`` "pose" or "grasp")."""
    return {"obj_id": int(obj_id), "pose": np.asarray(T, np.float32),
            "score": np.float32(score), "kind": 0 if kind == "pose" else 1}


def choose_target(estimates: dict[int, tuple[np.ndarray, float]], obs: dict,
                  policy: str = "score", feasible: Callable[[int], bool] | None = None,
                  avoid=()) -> int | None:
    """The obj_id to act on: by ``policy`` "score" (highest score, ties: topmost) or
    "topmost" (highest in the world), the first that ``feasible`` accepts (when given; the
    best overall when none is).  The obj_ids in ``avoid`` (say, the one whose pick just
    failed) come last, so another object is tried first.  None without estimates."""
    if policy not in POLICIES:
        raise PoseSourceError(f"target policy must be one of {POLICIES}, got {policy!r}")
    if not estimates:
        return None
    T_wc = np.asarray(obs["camera_pose"], float)
    height = {i: float((T_wc @ T)[2, 3]) for i, (T, _) in estimates.items()}
    if policy == "score":
        order = sorted(estimates, key=lambda i: (-round(estimates[i][1], 3), -height[i]))
    else:
        order = sorted(estimates, key=lambda i: -height[i])
    avoid = set(avoid)
    order = [i for i in order if i not in avoid] + [i for i in order if i in avoid]
    if feasible is not None:
        for i in order:
            if feasible(i):
                return i
    return order[0]


def check_checkpoint_objects(estimator, objects, tolerance: float = 0.15) -> None:
    """PoseSourceError when an env object and the checkpoint's object of the same id differ
    in size by more than ``tolerance`` (relative diameter): a checkpoint trained on other
    objects (YCB ids on the procedural set, say) would estimate poses of the wrong models."""
    from rede.core.bop import mesh_diameter
    from sim.scene.objects import load_mesh

    bad = []
    for spec in objects or []:
        if spec.obj_id not in estimator.obj_ids:
            continue
        d_env = mesh_diameter(load_mesh(spec).vertices)
        d_ckpt = float(estimator.objects[spec.obj_id].diameter)
        if abs(d_env - d_ckpt) > tolerance * d_ckpt:
            bad.append(f"{spec.name} (id {spec.obj_id}): {100 * d_env:.1f} cm here, "
                       f"{100 * d_ckpt:.1f} cm in the checkpoint")
    if bad:
        raise PoseSourceError(f"the checkpoint's objects do not match the environment's "
                              f"({'; '.join(bad[:3])}{'; ...' if len(bad) > 3 else ''}): pass "
                              f"the objects it was trained on (--objects DIR or $REDE_YCB_DIR)")


def make_pose_source(name: str, objects=None, ckpt=None, translation: float = 0.01,
                     rotation_deg: float = 5.0, seed: int = 0, model_frame: str = "mesh",
                     device: str = "cpu", icp: bool = False,
                     multi_start: bool = False,
                     multi_start_options: dict | None = None) -> PoseSource:
    """A pose source by name (one of :data:`SOURCES`); ``objects`` the env's ObjectSpecs;
    ``icp``: the rede source finishes each pose with ICP on the observed depth;
    ``multi_start``: with multi-start ICP and pose verification (:mod:`rede.multistart`),
    ``multi_start_options`` its MultiStartConfig fields over the defaults."""
    if name == "oracle":
        return OraclePoseSource()
    if name == "noisy":
        centers = {}
        if objects:
            from sim.scene.objects import sample_surface_points
            centers = {s.obj_id: sample_surface_points(s, 2000).mean(0) for s in objects}
        return NoisyOraclePoseSource(translation, rotation_deg, seed, centers)
    if name == "rede":
        if ckpt is None:
            raise PoseSourceError("the rede pose source needs a checkpoint (--ckpt)")
        source = RedePoseSource(ckpt, objects, model_frame, device, icp, multi_start,
                                multi_start_options)
        check_checkpoint_objects(source.estimator, objects)
        return source
    if name == "centroid":
        return CentroidGraspSource()
    raise PoseSourceError(f"unknown pose source {name!r}; choose one of {', '.join(SOURCES)}")
