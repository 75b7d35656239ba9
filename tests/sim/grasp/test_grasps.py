"""Grasp sets: antipodal sampling, the hand-box collision filter, simulated lifts, the cache."""
import json

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from sim.grasp.antipodal import filter_collision, sample_antipodal_grasps
from sim.grasp.grasp_plots import draw_grasps
from sim.grasp.grasps import (
    GraspConfig,
    GraspTrialWorld,
    grasp_cache_path,
    load_or_build_grasps,
    simulate_grasp,
)
from sim.scene.objects import ObjectSpec, load_mesh

FAST = dict(n_candidates=400, max_simulated=6, trials=2)


def ycb_spec(ycb_dir, name) -> ObjectSpec:
    meta = json.loads((ycb_dir / "objects.json").read_text())[name]
    sub = ycb_dir / name / "google_16k"
    return ObjectSpec(name=name, obj_id=int(meta["ycbv_obj_id"]), mesh_path=sub / "textured.obj",
                      collision_path=sub / "textured_vhacd.stl", mass=float(meta["mass_kg"]))


def top_down(center, height) -> np.ndarray:
    """A grasp approaching straight down (grasp +z = -z), closing along x, at ``center``."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (center[0], center[1], height)
    return T


# ----------------------------------------------------------------------- sampling (pure)

def test_antipodal_grasps_on_a_box_touch_opposite_faces():
    half = np.array([0.02, 0.03, 0.06])                     # 4 x 6 x 12 cm
    mesh = trimesh.creation.box(extents=2 * half)
    T, w = sample_antipodal_grasps(mesh, 300, np.random.default_rng(0), max_width=0.08,
                                   friction_coef=0.5, n_approaches=4)
    assert len(T) > 100 and len(T) == len(w)
    assert np.all(w <= 0.08) and np.all(w > 0)
    assert np.allclose(np.linalg.det(T[:, :3, :3]), 1.0)
    x = T[:, :3, 0]
    contacts = T[:, None, :3, 3] + np.stack([-w, w], 1)[..., None] / 2 * x[:, None]   # (G, 2, 3)
    # each contact lies on a face: one coordinate at +-half, the others inside
    on_face = np.isclose(np.abs(contacts), half, atol=1e-5).any(-1)
    inside = np.all(np.abs(contacts) <= half + 1e-5, -1)
    assert on_face.all() and inside.all()
    # the two contacts are on opposite faces and the closing axis is in both friction cones
    face_axis = np.argmax(np.abs(contacts[:, 0]) / half, -1)
    assert np.all(np.sign(contacts[np.arange(len(T)), 0, face_axis])
                  == -np.sign(contacts[np.arange(len(T)), 1, face_axis]))
    cos_to_normal = np.abs(x[np.arange(len(T)), face_axis])
    assert np.all(cos_to_normal >= np.cos(np.arctan(0.5)) - 1e-6)
    # 12 cm is too wide for the hand: no grasp closes along the long axis
    assert not np.any(face_axis == 2)
    # approach directions are perpendicular to the closing axis
    assert np.allclose(np.sum(T[:, :3, 2] * x, -1), 0, atol=1e-9)


def test_antipodal_grasps_on_a_ycb_mesh_touch_its_surface(ycb_dir):
    spec = ycb_spec(ycb_dir, "005_tomato_soup_can")
    mesh = load_mesh(spec)
    T, w = sample_antipodal_grasps(mesh, 200, np.random.default_rng(1))
    assert len(T) > 0 and np.all(w <= 0.08)
    surface, _ = trimesh.sample.sample_surface(mesh, 300_000, seed=0)
    tree = cKDTree(surface)
    outward = np.concatenate([-T[:, :3, 0], T[:, :3, 0]])   # contact -> away from the grasp
    contacts = np.concatenate([T[:, :3, 3]] * 2) + np.concatenate([w, w])[:, None] / 2 * outward
    dist, _ = tree.query(contacts)
    assert np.percentile(dist, 99) < 1.5e-3 and dist.max() < 3e-3
    # the same points 5 mm further out are not "on" the surface by that measure
    assert np.median(tree.query(contacts + 0.005 * outward)[0]) > 3.5e-3


def test_collision_filter_rejects_palm_hits():
    tall = trimesh.creation.box(extents=(0.04, 0.04, 0.12))   # top 6 cm above the centre
    flat = trimesh.creation.box(extents=(0.04, 0.04, 0.04))   # top 2 cm above the centre
    grasp = top_down((0, 0), 0.0)[None]                        # TCP at the centre, from above
    # the palm's front face is 3.7 cm behind the TCP: it clears the small cube only
    assert filter_collision(grasp, flat).tolist() == [True]
    assert filter_collision(grasp, tall).tolist() == [False]
    # a grasp near the tall box's top edge fits; one across its 4 cm width along the
    # wrong axis with an 8 cm-wide cube between the fingers does not
    assert filter_collision(top_down((0, 0), 0.05)[None], tall).tolist() == [True]
    wide = trimesh.creation.box(extents=(0.09, 0.04, 0.04))
    assert filter_collision(grasp, wide).tolist() == [False]


# ----------------------------------------------------------------------- simulation

@pytest.fixture(scope="module")
def meat_can(ycb_dir, cache_dir):
    spec = ycb_spec(ycb_dir, "010_potted_meat_can")
    cfg = GraspConfig(**FAST)
    grasps = load_or_build_grasps(spec, cfg, cache_dir)
    return spec, cfg, grasps


def test_grasp_set_is_built_cached_and_reloaded(meat_can, cache_dir):
    spec, cfg, grasps = meat_can
    assert 1 <= len(grasps) <= cfg.max_simulated
    assert grasps.T_obj_grasp.shape == (len(grasps), 4, 4)
    assert np.all(grasps.scores >= cfg.min_success)
    assert np.all((grasps.widths > 0) & (grasps.widths <= cfg.max_width))
    assert grasps.stats["simulated"] <= cfg.max_simulated
    path = grasp_cache_path(spec, cache_dir, cfg)
    assert path.is_file()
    again = load_or_build_grasps(spec, cfg, cache_dir)
    assert np.array_equal(again.T_obj_grasp, grasps.T_obj_grasp)
    assert again.stats == grasps.stats                        # read back, not rebuilt
    other = GraspConfig(**{**FAST, "trials": 3})
    assert grasp_cache_path(spec, cache_dir, other) != path
    assert not list(path.parent.glob(".*"))                   # no temporary files left


def test_floating_hand_lifts_the_can_and_misses_with_a_shifted_grasp(meat_can):
    spec, cfg, grasps = meat_can
    with GraspTrialWorld(spec, cfg) as world:
        b, hand, body = world.bullet, world.hand, world.body
        T_obj_grasp = grasps.T_obj_grasp[int(np.argmax(grasps.scores))]
        rest = world.best_rest_pose(T_obj_grasp)
        assert rest is not None
        T_obj = world.rest_poses[rest]
        b.set_mesh_pose(body, T_obj)
        z0 = b.positions([body])[0, 2]
        assert simulate_grasp(b, hand, body, T_obj @ T_obj_grasp, cfg, support=world.plane)
        # the can hangs between the fingers, 20 cm up
        assert b.positions([body])[0, 2] - z0 == pytest.approx(cfg.lift_height, abs=0.02)
        assert hand.fingers_in_contact_with(body) == (True, True)
        # the same grasp 5 cm to the side along its closing axis: one finger lands on the can
        shifted = T_obj @ T_obj_grasp
        shifted[:3, 3] += 0.05 * shifted[:3, 0]
        b.set_mesh_pose(body, T_obj)
        assert not simulate_grasp(b, hand, body, shifted, cfg, support=world.plane)
        assert b.positions([body])[0, 2] - z0 < 0.05


def test_draw_grasps_writes_a_png(meat_can, tmp_path):
    from PIL import Image
    spec, _, grasps = meat_can
    out = draw_grasps(load_mesh(spec), grasps, tmp_path / "grasps.png")
    img = np.asarray(Image.open(out).convert("L"))
    assert img.shape[0] > 300 and img.std() > 5              # something drawn, not blank
