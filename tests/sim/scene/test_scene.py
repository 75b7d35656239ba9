"""Physics layer: Bullet wrapper, collision hulls, settled clutter scenes."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull
from scipy.spatial.transform import Rotation

from rede.core.config import ConfigError, from_dict, to_dict
from sim.scene.builder import (
    SUPPORTS,
    SceneConfig,
    SceneError,
    build_scene,
    generate_scene,
)
from sim.scene.bullet import Bullet, PhysicsConfig, urdf_visuals
from sim.scene.hulls import read_parts
from sim.scene.objects import ObjectSpec
from tests import REPO

NAMES = ["003_cracker_box", "004_sugar_box", "005_tomato_soup_can", "007_tuna_fish_can",
         "008_pudding_box", "009_gelatin_box", "010_potted_meat_can", "025_mug"]


def ycb_specs(ycb_dir: Path, names=NAMES) -> list[ObjectSpec]:
    meta = json.loads((ycb_dir / "objects.json").read_text())
    out = []
    for name in names:
        d = ycb_dir / name / "google_16k"
        out.append(ObjectSpec(name=name, obj_id=meta[name]["ycbv_obj_id"], mesh_path=d / "textured.obj",
                              collision_path=d / "textured_vhacd.stl", scale=1.0,
                              mass=meta[name]["mass_kg"]))
    return out


@pytest.fixture(scope="module")
def objects(ycb_dir, cache_dir):
    return ycb_specs(ycb_dir)


@pytest.fixture(scope="module")
def bullet():
    with Bullet() as b:
        yield b


@pytest.fixture(scope="module")
def settled(objects):
    """A 7-object tray scene, kept alive in its own client."""
    cfg = SceneConfig(objects_per_scene=(7, 7))
    with Bullet() as b:
        yield build_scene(b, objects, cfg, np.random.default_rng(0)), cfg, b


def random_pose(rng) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T[:3, 3] = rng.uniform(-0.3, 0.3, 3)
    return T


def transformed(T: np.ndarray, v: np.ndarray) -> np.ndarray:
    return v @ T[:3, :3].T + T[:3, 3]


# ------------------------------------------------------------------ Bullet wrapper

def test_get_mesh_pose_is_exact(objects):
    rng = np.random.default_rng(3)
    with Bullet() as b:
        for spec in objects[:3]:
            T = random_pose(rng)
            body = b.add_mesh_body(spec, T)
            assert np.abs(b.get_mesh_pose(body) - T).max() < 1e-6
            # the body (inertial frame) is at the centre of mass, not at the mesh origin
            com = transformed(T, b.hulls(spec).com[None])[0]
            assert np.allclose(b.get_body_pose(body)[:3, 3], com, atol=1e-9)
            T2 = random_pose(rng)
            b.set_mesh_pose(body, T2)
            assert np.abs(b.get_mesh_pose(body) - T2).max() < 1e-6
        with pytest.raises(KeyError):
            b.get_mesh_pose(b.load_urdf(Path(__import__("pybullet_data").getDataPath()) / "cube_small.urdf"))


def _top_z(eqs: list[np.ndarray], x: float, y: float) -> float | None:
    """Highest z on the vertical line (x, y) inside the union of hulls (facet equations)."""
    best = None
    for E in eqs:
        n, d = E[:, :3], E[:, 3]
        rhs = -d - n[:, 0] * x - n[:, 1] * y
        up, dn = n[:, 2] > 1e-9, n[:, 2] < -1e-9
        if np.any(~up & ~dn & (rhs < 0)):
            continue
        zmax, zmin = (rhs[up] / n[up, 2]).min(), (rhs[dn] / n[dn, 2]).max()
        if zmax >= zmin:
            best = zmax if best is None else max(best, zmax)
    return best


def test_collision_shape_sits_at_the_mesh_pose(objects):
    """Rays cast down onto the body hit the hulls placed by T_world_mesh (1 mm margin)."""
    spec = objects[-1]                                   # the mug: a compound of many hulls
    rng = np.random.default_rng(1)
    with Bullet() as b:
        T = random_pose(rng)
        body = b.add_mesh_body(spec, T, fixed=True)
        hulls = [transformed(T, h * spec.scale) for h in b.hulls(spec).hulls]
        assert len(hulls) > 1
        eqs = [ConvexHull(h).equations for h in hulls]
        allv = np.concatenate(hulls)
        lo, hi = allv.min(0), allv.max(0)
        diffs = []
        for x, y in rng.uniform(lo[:2] + 0.005, hi[:2] - 0.005, size=(60, 2)):
            hit = b.client.rayTest([x, y, hi[2] + 0.5], [x, y, lo[2] - 0.5])[0]
            z = _top_z(eqs, x, y)
            if hit[0] == body and z is not None:
                diffs.append(hit[3][2] - z)
        diffs = np.array(diffs)
        assert len(diffs) > 30
        assert np.median(np.abs(diffs)) < 0.0025
        assert np.percentile(diffs, 10) > -0.001          # never inside the hulls by more than 1 mm


def test_hulls_keep_concavity_and_merge_convex(objects, bullet):
    box, mug = bullet.hulls(objects[0]), bullet.hulls(objects[-1])
    assert box.n_parts > 20 and len(box.hulls) <= 4       # a box merges to (nearly) one hull
    assert len(mug.hulls) > 4                             # the mug keeps its cavity
    # the merged hulls still contain every vertex of the decomposition
    for spec, hs in ((objects[0], box), (objects[-1], mug)):
        eqs = [ConvexHull(h).equations for h in hs.hulls]
        v = np.concatenate(read_parts(spec.collision_path))
        inside = np.zeros(len(v), bool)
        for E in eqs:
            inside |= np.all(v @ E[:, :3].T + E[:, 3] <= 1e-6, axis=1)
        assert inside.all()


def test_urdf_visuals_tray():
    import pybullet_data
    vis = urdf_visuals(Path(pybullet_data.getDataPath()) / SUPPORTS["tray"].urdf)
    assert len(vis) == 1 and vis[0].mesh_path.name == "tray_textured.obj" and vis[0].mesh_path.is_file()
    assert vis[0].scale == (0.5, 0.5, 0.5)


# ------------------------------------------------------------------ settled scenes

def test_scene_settles_inside_tray_at_rest(settled):
    state, cfg, bullet = settled
    support = SUPPORTS["tray"]
    objs = state.objects
    assert len(objs) == 7 and len({o.spec.name for o in objs}) == 7
    assert [it.kind for it in state.items].count("support") == 1
    assert state.attempts >= 1
    bodies = [o.body_id for o in objs]
    pos = bullet.positions(bodies)
    assert np.all(np.abs(pos[:, :2]) < support.half_extent)
    assert np.all(pos[:, 2] > support.surface_z)
    lin, ang = bullet.velocities(bodies)
    assert np.linalg.norm(lin, axis=1).max() < cfg.max_linear_velocity
    assert np.linalg.norm(ang, axis=1).max() < cfg.max_angular_velocity
    for o in objs:                               # SceneItem.pose is the body's mesh pose now
        assert np.abs(bullet.get_mesh_pose(o.body_id) - o.pose).max() < 1e-9


def test_objects_rest_on_the_tray_floor(settled):
    """Collision vertices placed by SceneItem.pose: never more than 3 mm into the floor, and
    the objects touching the floor reach down to it (not floating)."""
    state, _, bullet = settled
    floor = SUPPORTS["tray"].surface_z
    tray = next(it.body_id for it in state.items if it.kind == "support")
    n_on_floor = 0
    for o in state.objects:
        v = transformed(o.pose, np.concatenate(read_parts(o.spec.collision_path)) * o.spec.scale)
        assert v[:, 2].min() > floor - 0.003, o.spec.name
        contacts = bullet.client.getContactPoints(bodyA=o.body_id, bodyB=tray)
        if any(c[6][2] < floor + 0.002 for c in contacts):        # touches the floor itself
            n_on_floor += 1
            assert v[:, 2].min() < floor + 0.008, o.spec.name
    assert n_on_floor >= 2


def test_scene_stays_put(bullet, objects):
    cfg = SceneConfig(objects_per_scene=(6, 6))
    state = build_scene(bullet, objects, cfg, np.random.default_rng(5))
    before = state.object_poses()
    bullet.step(int(0.5 / bullet.physics.time_step))
    after = np.stack([bullet.get_mesh_pose(o.body_id) for o in state.objects])
    assert np.abs(after[:, :3, 3] - before[:, :3, 3]).max() < 0.005


def test_generate_scene_is_deterministic(objects, bullet, tmp_path):
    cfg = SceneConfig(objects_per_scene=(6, 8), distractors=(1, 2))
    a = generate_scene(objects, cfg, 11)
    generate_scene(objects, SceneConfig(objects_per_scene=(6, 6)), 12)       # something in between
    b = generate_scene(objects, cfg, 11)
    c = build_scene(bullet, objects, cfg, np.random.default_rng(11))         # reused live client
    for other in (b, c):
        assert other.attempts == a.attempts
        assert [it.mesh_path for it in other.items] == [it.mesh_path for it in a.items]
        assert all(np.array_equal(x.pose, y.pose) for x, y in zip(a.items, other.items))
    # and in a fresh process
    out = tmp_path / "poses.npy"
    code = (
        "import sys, numpy as np; sys.path.insert(0, sys.argv[1]); "
        "from tests.sim.scene.test_scene import ycb_specs; from pathlib import Path; "
        "from sim.scene.builder import SceneConfig, generate_scene; "
        "s = generate_scene(ycb_specs(Path(sys.argv[2])), SceneConfig(objects_per_scene=(6, 8), distractors=(1, 2)), 11); "
        "np.save(sys.argv[3], np.stack([it.pose for it in s.items]))")
    subprocess.run([sys.executable, "-c", code, str(REPO), str(objects[0].mesh_path.parents[2]), str(out)],
                   check=True, env=dict(os.environ), cwd=REPO, timeout=120)
    assert np.array_equal(np.load(out), np.stack([it.pose for it in a.items]))
    assert not np.array_equal(a.object_poses()[:1], generate_scene(objects, cfg, 13).object_poses()[:1])


def test_distractors_and_table(objects):
    cfg = SceneConfig(objects_per_scene=(3, 3), distractors=(2, 2), support="table")
    state = generate_scene(objects, cfg, 4)
    dis = [it for it in state.items if it.kind == "distractor"]
    assert len(dis) == 2 and len(state.objects) == 3
    for it in dis:
        assert it.mesh_path.is_file() and it.mesh_path.suffix == ".obj" and it.rgba is not None
        assert it.scale[0] > 0 and it.body_id >= 0
        assert it.pose[2, 3] > SUPPORTS["table"].surface_z - 0.05
    sup = [it for it in state.items if it.kind == "support"]
    assert sup and all(it.mesh_path.is_file() for it in sup)
    assert np.all(state.object_poses()[:, 2, 3] > SUPPORTS["table"].surface_z - 0.05)


def test_few_and_zero_objects(objects):
    state = generate_scene(objects[:3], SceneConfig(objects_per_scene=(6, 10)), 0)
    assert sorted(o.spec.name for o in state.objects) == sorted(s.name for s in objects[:3])
    with pytest.raises(SceneError, match="empty"):
        generate_scene([], SceneConfig(), 0)


def test_gives_up_after_max_attempts(objects):
    cfg = SceneConfig(objects_per_scene=(3, 3), settle_seconds=0.05, max_attempts=2)
    with pytest.raises(SceneError, match="max_attempts=2"):
        generate_scene(objects, cfg, 0)


@pytest.mark.parametrize("kwargs", [
    dict(objects_per_scene=(5, 3)), dict(objects_per_scene=(0, 3)), dict(objects_per_scene=(2,)),
    dict(distractors=(-1, 2)), dict(distractors=(3, 1)), dict(support="shelf"),
    dict(drop_extent=(0.1,)), dict(settle_seconds=0), dict(max_attempts=0), dict(drop_height=-1.0),
    dict(physics=PhysicsConfig(time_step=0.0)),
])
def test_invalid_config_raises(kwargs):
    with pytest.raises(ConfigError):
        SceneConfig(**kwargs)


def test_config_from_yaml_dict():
    cfg = from_dict(SceneConfig, {"objects_per_scene": [2, 4], "support": "table",
                                  "physics": {"time_step": 0.005}})
    assert cfg.objects_per_scene == (2, 4) and cfg.physics.time_step == 0.005
    assert from_dict(SceneConfig, to_dict(cfg)) == cfg
    with pytest.raises(ConfigError, match="objects_per_scene"):
        from_dict(SceneConfig, {"objects_per_scene": [4, 2]}, "scene.yaml")


def test_a_partial_section_keeps_the_parents_own_defaults():
    """datagen settles with 20 solver iterations, the grasp env drops over a smaller area:
    giving one other scene field in YAML must not reset those to SceneConfig's defaults."""
    from datagen.generate import DATAGEN_SOLVER_ITERATIONS, DatagenConfig
    from sim.grasp.env import PickClutterConfig

    assert DatagenConfig().scene.physics.solver_iterations == DATAGEN_SOLVER_ITERATIONS != \
        PhysicsConfig().solver_iterations
    d = from_dict(DatagenConfig, {"scene": {"objects_per_scene": [2, 3]}})
    assert d.scene.objects_per_scene == (2, 3)
    assert d.scene.physics.solver_iterations == DATAGEN_SOLVER_ITERATIONS
    d = from_dict(DatagenConfig, {"scene": {"physics": {"time_step": 0.005}}})
    assert d.scene.physics == PhysicsConfig(time_step=0.005,
                                            solver_iterations=DATAGEN_SOLVER_ITERATIONS)
    e = from_dict(PickClutterConfig, {"scene": {"objects_per_scene": [3, 3]}})
    assert e.scene.drop_extent == PickClutterConfig().scene.drop_extent != SceneConfig().drop_extent
    assert e.scene.physics.solver_iterations == PhysicsConfig().solver_iterations
    with pytest.raises(ConfigError, match="wobble"):
        from_dict(DatagenConfig, {"scene": {"wobble": 1}})
