"""rede.overlay: projected silhouettes against analytic areas, non-convex shapes, drawing."""
import numpy as np
import pytest
import trimesh

from rede.overlay import (
    EST_COLOUR,
    TRUE_COLOUR,
    legend,
    pose_overlay,
    project,
    silhouette,
)

K = np.array([[500.0, 0.0, 159.5], [0.0, 500.0, 119.5], [0.0, 0.0, 1.0]])
SHAPE = (240, 320)


def pose(x=0.0, y=0.0, z=1.0):
    T = np.eye(4)
    T[:3, 3] = x, y, z
    return T


def cube(side=0.1):
    m = trimesh.creation.box((side, side, side))
    return np.asarray(m.vertices), np.asarray(m.faces)


def test_project_matches_the_pinhole_model():
    uv, z = project(np.array([[0.0, 0.0, 0.0], [0.1, -0.05, 0.0]]), pose(z=2.0), K)
    assert z == pytest.approx([2.0, 2.0])
    assert uv[0] == pytest.approx([159.5, 119.5])
    assert uv[1] == pytest.approx([159.5 + 500 * 0.1 / 2, 119.5 - 500 * 0.05 / 2])


def test_cube_silhouette_is_its_front_face():
    v, f = cube(0.1)
    mask = silhouette(v, f, pose(z=1.0), K, SHAPE)
    side = 500 * 0.1 / 0.95                      # the front face is 5 cm nearer than the centre
    assert side ** 2 <= mask.sum() <= (side + 2) ** 2   # fillConvexPoly includes edge pixels
    ys, xs = np.nonzero(mask)
    assert xs.mean() == pytest.approx(159.5, abs=0.6) and ys.mean() == pytest.approx(119.5, abs=0.6)
    assert not silhouette(v, f, pose(z=-1.0), K, SHAPE).any()      # behind the camera


def test_non_convex_silhouette_keeps_its_notch():
    a = trimesh.creation.box((0.2, 0.05, 0.05))
    a.apply_translation((0.0, -0.075, 0.0))
    b = trimesh.creation.box((0.05, 0.2, 0.05))
    b.apply_translation((-0.075, 0.0, 0.0))
    L = trimesh.util.concatenate([a, b])         # an L: the corner at +x, +y is empty
    mask = silhouette(L.vertices, L.faces, pose(z=1.0), K, SHAPE)
    u, v = project(np.array([[0.06, 0.06, 0.0], [-0.075, 0.08, 0.0], [0.08, -0.075, 0.0]]),
                   pose(z=1.0), K)[0].round().astype(int).T
    assert not mask[v[0], u[0]]                  # the notch
    assert mask[v[1], u[1]] and mask[v[2], u[2]]  # the two arms


def test_overlay_draws_truth_green_and_estimate_red_and_nothing_else():
    rng = np.random.default_rng(0)
    rgb = rng.integers(60, 200, (*SHAPE, 3), dtype=np.uint8)
    v, f = cube(0.08)
    out = pose_overlay(rgb, K, {3: (v, f)}, {3: pose(-0.05)}, {3: pose(0.05)}, {3: "cube"})
    assert out.shape == rgb.shape and out.dtype == np.uint8
    assert (rgb == pose_overlay(rgb, K, {3: (v, f)}, {}, {})).all()   # no objects: unchanged

    def near(colour):
        return (np.abs(out.astype(int) - colour).max(-1) < 30)
    green, red = near(TRUE_COLOUR), near(EST_COLOUR)
    assert green.sum() > 100 and red.sum() > 100
    cols_g, cols_r = np.nonzero(green)[1], np.nonzero(red)[1]
    assert cols_g.mean() < 159.5 < cols_r.mean()       # the truth at -5 cm, the estimate at +5 cm
    changed = (out != rgb).any(-1)
    assert not changed[:, :40].any() and not changed[:, -40:].any()  # far from the cubes
    missing = pose_overlay(rgb, K, {3: (v, f)}, {3: pose(-0.05)}, {})  # no estimate: truth only
    assert not (np.abs(missing.astype(int) - EST_COLOUR).max(-1) < 30).any()
    key = legend(rgb.copy())
    assert (key != rgb).any() and (key[60:] == rgb[60:]).all()
