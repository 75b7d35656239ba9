import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from sim.scene.symmetry import bop_symmetries


def _pose(mesh: trimesh.Trimesh, seed: int) -> tuple[trimesh.Trimesh, np.ndarray]:
    """The mesh under a random rigid motion (mm), and that (4, 4) motion."""
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = np.random.default_rng(seed).uniform(-50, 50, 3)
    return mesh.copy().apply_transform(T), T


def _keeps_surface(mesh: trimesh.Trimesh, T: np.ndarray, tol: float) -> bool:
    pts, _ = trimesh.sample.sample_surface(mesh, 3000, seed=1)
    ref, _ = trimesh.sample.sample_surface(mesh, 30000, seed=2)
    d, _ = cKDTree(ref).query(pts @ T[:3, :3].T + T[:3, 3])
    return np.percentile(d, 95) < tol


def _rotations(entry: dict) -> list[np.ndarray]:
    return [np.asarray(m, float).reshape(4, 4) for m in entry.get("symmetries_discrete", [])]


def test_not_symmetric_gives_empty():
    box = trimesh.creation.box((20, 30, 40))
    assert bop_symmetries(box.vertices, False, faces=box.faces) == {}


@pytest.mark.parametrize("with_faces", [True, False])
def test_cylinder_is_continuous_about_its_axis(with_faces):
    cyl = trimesh.creation.cylinder(radius=30, height=100, sections=64)
    if not with_faces:                                  # vertices only: a dense mesh
        cyl = cyl.subdivide_to_size(4.0)
    cyl, T = _pose(cyl, seed=0)
    out = bop_symmetries(cyl.vertices, True, faces=cyl.faces if with_faces else None)
    (entry,) = out["symmetries_continuous"]
    axis_true, center_true = T[:3, 2], T[:3, 3]
    assert abs(np.dot(entry["axis"], axis_true)) > np.cos(np.deg2rad(1))
    off = np.asarray(entry["offset"]) - center_true
    assert np.linalg.norm(off - off @ axis_true * axis_true) < 1.0      # offset on the axis
    # a closed cylinder also flips end over end
    (flip,) = _rotations(out)
    assert _keeps_surface(cyl, flip, 1.5)
    assert np.allclose(flip[3], [0, 0, 0, 1])


def test_box_has_three_half_turns():
    box, T = _pose(trimesh.creation.box((20, 30, 40)), seed=1)
    out = bop_symmetries(box.vertices, True, faces=box.faces)
    assert "symmetries_continuous" not in out
    rots = _rotations(out)
    assert len(rots) == 3
    for S in rots:
        R = S[:3, :3]
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.isclose(np.linalg.det(R), 1)
        assert np.isclose(np.trace(R), -1, atol=1e-3)                   # 180 degrees
        assert _keeps_surface(box, S, 0.5)
    axes = [Rotation.from_matrix(S[:3, :3]).as_rotvec() / np.pi for S in rots]
    box_axes = T[:3, :3].T                                              # rows: box axes
    assert np.allclose(np.sort(np.abs(np.array(axes) @ box_axes.T).max(1)), 1, atol=1e-3)


def test_square_prism_and_cube_give_their_rotation_groups():
    prism = trimesh.creation.box((30, 30, 70))
    assert len(_rotations(bop_symmetries(prism.vertices, True, faces=prism.faces))) == 7
    cube, _ = _pose(trimesh.creation.box((40, 40, 40)), seed=2)
    rots = _rotations(bop_symmetries(cube.vertices, True, faces=cube.faces))
    assert len(rots) == 23                                  # the rotation group of a cube
    assert all(_keeps_surface(cube, S, 0.6) for S in rots)


def test_asymmetric_shape_gives_nothing():
    base = trimesh.creation.box((120, 50, 40))
    post = trimesh.creation.box((40, 50, 80)).apply_translation([40, 0, 60])
    knob = trimesh.creation.icosphere(radius=12).apply_translation([-50, 20, 25])
    shape = trimesh.util.concatenate([base, post, knob])
    assert bop_symmetries(shape.vertices, True, faces=shape.faces) == {}


def test_tolerance_is_respected():
    # a box 40 x 46 x 80: the quarter turn about the long axis is off by 3 mm
    box = trimesh.creation.box((40, 46, 80))
    loose = _rotations(bop_symmetries(box.vertices, True, tol_mm=5.0, faces=box.faces,
                                      relax=(1.0,)))
    tight = _rotations(bop_symmetries(box.vertices, True, tol_mm=1.5, faces=box.faces,
                                      relax=(1.0,)))
    assert len(loose) == 7 and len(tight) == 3


def test_ycb_symmetric_objects(ycb_dir, cache_dir):
    from sim.scene.objects import load_mesh, load_objects
    specs = {s.name: s for s in load_objects(ycb_dir, cache_dir=cache_dir) if s.symmetric}
    found = {}
    for name, spec in specs.items():
        mesh = load_mesh(spec)
        found[name] = bop_symmetries(mesh.vertices * 1000, True)
    (bowl,) = found["024_bowl"]["symmetries_continuous"]
    assert abs(bowl["axis"][2]) > np.cos(np.deg2rad(2))
    for name in ("036_wood_block", "061_foam_brick", "051_large_clamp", "052_extra_large_clamp"):
        rots = _rotations(found[name])
        assert "symmetries_continuous" not in found[name] and rots, name
        assert any(np.isclose(np.trace(S[:3, :3]), -1, atol=1e-3) for S in rots), name
    assert len(_rotations(found["051_large_clamp"])) == 1
