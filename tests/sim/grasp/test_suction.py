"""The suction cup: the seal test, seal grasps from a mesh, the floating cup in simulation
(seal, hold, peel, no seal on an edge), its grasp sets and cache keys."""

import numpy as np
import pytest
import trimesh

from rede.core.config import ConfigError
from sim.grasp.grasps import (
    GraspConfig,
    GraspTrialWorld,
    diverse_order,
    grasp_cache_path,
    grasp_outcome,
    load_or_build_grasps,
)
from sim.grasp.suction import (
    SuctionConfig,
    SuctionGeometry,
    sample_suction_grasps,
    seal_holds,
    seat_on_observed,
)
from sim.scene.objects import ObjectSpec

R = 0.012


def disc(radius=0.03, n=4000, seed=0, z=lambda x, y: 0 * x):
    """Points (n, 3) of a surface patch z(x, y) over a disc, normals from its gradient,
    pointing back at a cup that looks along +z (outward normal -z on a flat patch)."""
    rng = np.random.default_rng(seed)
    r = radius * np.sqrt(rng.random(n))
    a = rng.random(n) * 2 * np.pi
    x, y = r * np.cos(a), r * np.sin(a)
    h = 1e-6
    zx = (z(x + h, y) - z(x - h, y)) / (2 * h)
    zy = (z(x, y + h) - z(x, y - h)) / (2 * h)
    P = np.column_stack([x, y, z(x, y)])
    N = np.column_stack([zx, zy, -np.ones(n)])
    return P, N / np.linalg.norm(N, axis=1, keepdims=True)


def seals(P, N, **kw):
    args = dict(radius=R, stroke=0.012, flatness=0.003, max_normal_angle=np.radians(20))
    args.update(kw)
    return seal_holds(P, N, **args)


# ----------------------------------------------------------------------- the seal test (pure)

def test_a_flat_patch_seals_and_a_gap_or_an_edge_does_not():
    P, N = disc()
    assert seals(P, N)
    assert seals(P + [0, 0, 0.008], N)                  # 8 mm ahead: within the stroke
    assert not seals(P + [0, 0, 0.02], N)               # out of reach
    assert not seals(P, -N)                             # the back of a thin wall
    # over an edge: the patch ends 5 mm from the cup's axis, half the rim hangs in the air
    keep = P[:, 0] < 0.005
    assert not seals(P[keep], N[keep])
    # a step of 6 mm under the rim: the bellows cannot take it
    step = np.where(P[:, 0] > 0.004, 0.006, 0.0)
    assert not seals(P + np.column_stack([0 * step, 0 * step, step]), N)


def test_tilt_and_curvature_limits():
    for deg, ok in ((10, True), (18, True), (30, False)):
        t = np.tan(np.radians(deg))
        P, N = disc(z=lambda x, y, t=t: t * x)
        assert seals(P, N) is ok, deg
    # a can's side (radius 3.3 cm) is flat enough over a 12 mm rim, a marker's (9 mm) is not
    for radius, ok in ((0.033, True), (0.009, False)):
        P, N = disc(radius=0.0085 if radius < 0.01 else 0.03,
                    z=lambda x, y, r=radius: r - np.sqrt(np.maximum(r ** 2 - x ** 2, 0)))
        assert seals(P, N) is ok, radius


def grid_face(x0=-0.04, x1=0.04, y0=-0.04, y1=0.04, step=0.002, z=0.0):
    """Observed points (N, 3) of a face z = ``z`` over a rectangle, on a 2 mm grid (the
    planner's target cloud spacing)."""
    x, y = np.meshgrid(np.arange(x0, x1 + 1e-9, step), np.arange(y0, y1 + 1e-9, step))
    return np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)])


def cup_at(origin, tilt_deg=0.0):
    """A cup pose (4, 4) at ``origin``, approaching along +z turned ``tilt_deg`` about x."""
    a = np.radians(tilt_deg)
    T = np.eye(4)
    T[:3, :3] = [[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]]
    T[:3, 3] = origin
    return T


def seat(T, P, **kw):
    args = dict(radius=R, flatness=0.003, max_normal_angle=np.radians(20))
    args.update(kw)
    return seat_on_observed(T, P, **args)


def test_seat_on_observed_moves_the_rim_onto_the_seen_face_and_squares_it():
    face = grid_face()
    # 5 mm short of the face and tilted 12 degrees: seated on it, axis along the normal
    out = seat(cup_at([0.003, -0.002, -0.005], 12.0), face)
    assert out is not None
    np.testing.assert_allclose(out[:3, 2], [0, 0, 1], atol=1e-6)
    assert abs(out[2, 3]) < 1e-6                          # the rim centre lies on the face
    np.testing.assert_allclose(out[:3, :3] @ out[:3, :3].T, np.eye(3), atol=1e-9)
    # the rim centre stays on the old axis when the patch there seals
    T = cup_at([0.003, -0.002, -0.005], 12.0)
    s = (0 - T[2, 3]) / T[2, 2]
    np.testing.assert_allclose(out[:3, 3], T[:3, 3] + s * T[:3, 2], atol=1e-6)


def test_seat_on_observed_refuses_what_would_not_seal_and_shifts_off_an_edge():
    face = grid_face()
    # a rim half over the face's edge (x = 0.04): no seal where it is ...
    T = cup_at([0.035, 0.0, 0.0])
    assert seat(T, face) is None
    # ... unless it may move across the face: then it moves inwards, by less than the
    # whole overhang, to where the seal test on the true (dense) face holds
    out = seat(T, face, max_shift=0.008)
    assert out is not None
    moved = out[:3, 3] - T[:3, 3]
    assert 0.002 <= -moved[0] <= 0.007 and abs(moved[1]) < 1e-9 and abs(moved[2]) < 1e-9
    dense = grid_face(step=0.0005)
    normals = np.tile([0.0, 0.0, -1.0], (len(dense), 1))
    assert not seals((dense - T[:3, 3]) @ T[:3, :3], normals)
    assert seals((dense - out[:3, 3]) @ out[:3, :3], normals @ out[:3, :3])
    # a step of 6 mm under the rim, a steep face, too few points, a window that misses it
    step = face.copy()
    step[step[:, 0] > 0, 2] += 0.006
    assert seat(cup_at([0.0, 0.0, 0.0]), step) is None
    assert seat(cup_at([0.0, 0.0, 0.0], 30.0), face) is None
    assert seat(cup_at([0.0, 0.0, 0.0]), face[::40]) is None
    assert seat(cup_at([0.0, 0.0, -0.03]), face) is None
    # depth noise of 0.5 mm is not a step
    rng = np.random.default_rng(0)
    noisy = face + np.column_stack([np.zeros((len(face), 2)), rng.normal(0, 5e-4, len(face))])
    assert seat(cup_at([0.0, 0.0, 0.0]), noisy) is not None


def test_seal_grasps_on_a_box_face_its_faces_away_from_the_edges():
    half = np.array([0.03, 0.05, 0.08])
    mesh = trimesh.creation.box(extents=2 * half)
    T, w = sample_suction_grasps(mesh, 500, np.random.default_rng(0), SuctionConfig())
    assert len(T) > 100 and np.allclose(w, 2 * R)
    assert np.allclose(np.linalg.det(T[:, :3, :3]), 1.0)
    c, z = T[:, :3, 3], T[:, :3, 2]
    axis = np.argmax(np.abs(c) / half, 1)
    rows = np.arange(len(T))
    # on a face, approaching it head-on (z against the face's outward normal)
    assert np.allclose(np.abs(c[rows, axis]), half[axis], atol=1e-6)
    assert np.allclose(z[rows, axis], -np.sign(c[rows, axis]), atol=1e-6)
    # the whole rim on the face: the centre at least ~ a rim radius from the face's edges
    others = np.abs(c) * (np.arange(3)[None] != axis[:, None])
    margin = np.where(np.arange(3)[None] != axis[:, None], half[None] - others, np.inf).min(1)
    assert margin.min() > 0.7 * R


def test_suction_geometry_leaves_the_sealed_face_clear():
    from sim.grasp.antipodal import filter_collision
    mesh = trimesh.creation.box(extents=(0.06, 0.1, 0.16))
    T, _ = sample_suction_grasps(mesh, 200, np.random.default_rng(1), SuctionConfig())
    free = filter_collision(T, mesh, SuctionGeometry(), approach=0.1, margin=0.002)
    assert free.mean() > 0.9                            # a box's own face is no obstacle
    inside = T.copy()
    inside[:, :3, 3] += 0.02 * T[:, :3, 2]              # the cup 2 cm into the box: a hit
    assert not filter_collision(inside, mesh, SuctionGeometry(), approach=0.1).any()


def test_diverse_order_spreads_the_first_picks_over_the_faces():
    mesh = trimesh.creation.box(extents=(0.06, 0.1, 0.16))
    T, _ = sample_suction_grasps(mesh, 600, np.random.default_rng(2), SuctionConfig())
    order, n = diverse_order(T, 6, np.random.default_rng(0))
    assert n == 6 and sorted(order) == list(range(len(T)))
    faces = {tuple(np.round(z).astype(int)) for z in T[order[:6], :3, 2]}
    assert len(faces) == 6                              # one grasp on each face of the box


def test_config_errors_name_the_field():
    with pytest.raises(ConfigError, match="radius"):
        SuctionConfig(radius=0.0)
    with pytest.raises(ConfigError, match="stem_half"):
        SuctionConfig(radius=0.005, stem_half=0.01)
    with pytest.raises(ConfigError, match="effector"):
        GraspConfig(effector="magnet")
    assert SuctionConfig().max_lever(0.0) == np.inf
    assert SuctionConfig(hold_safety=0.5).max_lever(1.0) == pytest.approx(
        SuctionConfig(hold_safety=1.0).max_lever(2.0))


# ----------------------------------------------------------------------- the cup in simulation

@pytest.fixture(scope="module")
def box(tmp_path_factory):
    """A 6 x 10 x 16 cm, 0.4 kg box as an object spec (mesh and collision: the box itself)."""
    d = tmp_path_factory.mktemp("box")
    trimesh.creation.box(extents=(0.06, 0.1, 0.16)).export(d / "box.obj")
    return ObjectSpec(name="test_box", obj_id=1, mesh_path=d / "box.obj",
                      collision_path=d / "box.obj", mass=0.4)


FAST = dict(effector="suction", n_candidates=300, trials=2, suction=dict(max_simulated=6))


def test_the_cup_lifts_a_box_by_its_top_and_not_by_its_edge(box):
    cfg = GraspConfig(**FAST)
    with GraspTrialWorld(box, cfg) as world:
        b, cup, body = world.bullet, world.hand, world.body
        rest = 0
        T_obj = world.rest_poses[rest]
        b.set_mesh_pose(body, T_obj)
        corners = trimesh.creation.box(extents=(0.06, 0.1, 0.16)).vertices @ T_obj[:3, :3].T \
            + T_obj[:3, 3]
        top_z, (cx, cy) = corners[:, 2].max(), corners[:, :2].mean(0)
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])           # approach straight down
        T[:3, 3] = (cx, cy, top_z)
        z0 = b.positions([body])[0, 2]
        assert grasp_outcome(b, cup, body, T, cfg, support=world.plane) == "lifted"
        assert cup.sealed == body and cup.fingers_in_contact_with(body) == (True, True)
        assert b.positions([body])[0, 2] - z0 == pytest.approx(cfg.lift_height, abs=0.02)
        cup.open()
        assert cup.sealed is None
        # the rim centred on the top face's corner: most of it over the air, no seal
        b.set_mesh_pose(body, T_obj)
        edge = T.copy()
        edge[:2, 3] = corners[np.argmax(corners[:, 2] + corners[:, 0] + corners[:, 1]), :2]
        assert grasp_outcome(b, cup, body, edge, cfg, support=world.plane) == "missed"
        assert cup.last_seal in ("no_seal", "no_contact") and cup.sealed is None


def test_a_heavy_box_held_far_from_its_centre_peels_off(box, tmp_path):
    from dataclasses import replace
    heavy = replace(box, name="heavy_box", mass=3.0)
    cfg = GraspConfig(**FAST)
    with GraspTrialWorld(heavy, cfg) as world:
        b, cup, body = world.bullet, world.hand, world.body
        T_obj = world.rest_poses[0]
        b.set_mesh_pose(body, T_obj)
        corners = trimesh.creation.box(extents=(0.06, 0.1, 0.16)).vertices @ T_obj[:3, :3].T \
            + T_obj[:3, 3]
        top = corners[np.isclose(corners[:, 2], corners[:, 2].max(), atol=1e-4)]
        centre = top.mean(0)
        far_dir = top[0] - centre
        T = np.eye(4)
        T[:3, :3] = np.diag([1.0, -1.0, -1.0])
        T[:3, 3] = centre + far_dir * (1 - 1.5 * R / np.linalg.norm(far_dir[:2]))
        assert np.linalg.norm((T[:3, 3] - centre)[:2]) > 0.03
        assert cfg.suction.max_lever(3.0) < 0.03          # planning would not try this
        assert grasp_outcome(b, cup, body, T, cfg, support=world.plane) in (
            "dropped_in_lift", "dropped_in_hold")


def test_suction_grasp_set_is_built_cached_and_keyed_apart_from_the_jaws(box, cache_dir):
    cfg = GraspConfig(**FAST)
    gs = load_or_build_grasps(box, cfg, cache_dir)
    assert 1 <= len(gs) <= 6 and np.allclose(gs.widths, 2 * R)
    assert gs.stats["simulated"] <= 6
    path = grasp_cache_path(box, cache_dir, cfg)
    assert path.is_file() and "-suction-" in path.name
    # the jaw's key ignores the suction settings (jaw sets cached before suction stay valid)
    jaw = GraspConfig(n_candidates=300)
    assert grasp_cache_path(box, cache_dir, jaw) == grasp_cache_path(
        box, cache_dir, GraspConfig(n_candidates=300, suction=dict(radius=0.02)))
    assert grasp_cache_path(box, cache_dir, GraspConfig(**{**FAST, "suction": dict(
        max_simulated=6, radius=0.015)})) != path
    # how planning re-seats a set's grasps is not part of its key
    suction = dict(FAST["suction"], observed_seal=False, seat_shift=0.002)
    assert grasp_cache_path(box, cache_dir, GraspConfig(**{**FAST, "suction": suction})) == path
