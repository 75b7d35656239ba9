"""Pictures of grasp sets: the hand's (or cup's) outline at each grasp over the mesh, for
``rede assets grasps --draw`` and the benchmark's reports."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rede.core.atomic import save_figure
from sim.grasp.grasps import GraspSet
from sim.grasp.gripper import MAX_WIDTH, GripperGeometry


def gripper_outline(T: np.ndarray, width: float, gripper: GripperGeometry | None = None
                    ) -> np.ndarray:
    """Line segments (5, 2, 3) sketching the open hand at grasp pose ``T`` (4, 4): the two
    fingers, the bar joining them, and the stem back along the approach."""
    g = gripper or GripperGeometry()
    z0, z1 = g.finger_z
    h = width / 2
    zb = g.palm_center_z + g.palm_half[2]                      # the palm's front face
    local = np.array([[[-h, 0, z1], [-h, 0, zb]], [[h, 0, z1], [h, 0, zb]],
                      [[-h, 0, zb], [h, 0, zb]], [[0, 0, zb], [0, 0, zb - 0.04]],
                      [[-h, 0, 0], [h, 0, 0]]])
    return local @ T[:3, :3].T + T[:3, 3]


def suction_outline(T: np.ndarray, radius: float) -> np.ndarray:
    """Line segments (3, 2, 3) sketching a suction cup at grasp pose ``T`` (4, 4): two rim
    diameters and the stem back along the approach."""
    local = np.array([[[-radius, 0, 0], [radius, 0, 0]], [[0, -radius, 0], [0, radius, 0]],
                      [[0, 0, 0], [0, 0, -0.05]]])
    return local @ T[:3, :3].T + T[:3, 3]


def draw_grasps(mesh, grasps, out_png: str | Path, widths: np.ndarray | None = None,
                max_grasps: int = 40, n_points: int = 3000, title: str | None = None,
                effector: str = "jaw") -> Path:
    """Save a 3-D matplotlib picture of surface points of ``mesh`` and the outlines of (up to
    ``max_grasps`` of) ``grasps`` ((G, 4, 4) or a :class:`GraspSet`), the open hand's or
    (``effector`` "suction") the cup's; returns the PNG path."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import trimesh
    if isinstance(grasps, GraspSet):
        widths = grasps.widths if widths is None else widths
        grasps = grasps.T_obj_grasp
    grasps = np.asarray(grasps, float).reshape(-1, 4, 4)[:max_grasps]
    widths = np.full(len(grasps), MAX_WIDTH) if widths is None else np.asarray(widths)[:max_grasps]
    pts, _ = trimesh.sample.sample_surface(mesh, n_points, seed=0)
    fig = plt.figure(figsize=(6, 6), dpi=120)
    ax = fig.add_subplot(projection="3d")
    ax.scatter(*pts.T, s=1, c="0.6", alpha=0.5, depthshade=False)
    colours = plt.cm.viridis(np.linspace(0, 1, max(len(grasps), 1)))
    for T, w, col in zip(grasps, widths, colours):
        segments = suction_outline(T, float(w) / 2) if effector == "suction" else \
            gripper_outline(T, max(float(w), 0.01) + 0.01)
        for seg in segments:
            ax.plot(*seg.T, color=col, lw=1.2)
    lo, hi = pts.min(0) - 0.08, pts.max(0) + 0.08
    mid, half = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(mid[0] - half, mid[0] + half)
    ax.set_ylim(mid[1] - half, mid[1] + half)
    ax.set_zlim(mid[2] - half, mid[2] + half)
    ax.set_box_aspect((1, 1, 1))
    ax.set_title(title or f"{len(grasps)} grasps")
    return save_figure(fig, out_png, close=True)
