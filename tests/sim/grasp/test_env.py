"""rede/PickClutter-v0: spaces and check_env, observations against the truth, oracle picks,
wrong poses, bad actions, async vector envs."""
import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim  # noqa: F401  (registers the env)
from sim.grasp.env import InvalidActionError, PickClutterEnv, check_pose
from sim.grasp.pose_sources import OraclePoseSource
from sim.grasp.runner import run_episode
from sim.grasp.task import FAILURES
from sim.scene.objects import sample_surface_points

NAMES = ("005_tomato_soup_can", "061_foam_brick", "011_banana")


def env_kwargs(ycb_dir, **over) -> dict:
    kw = dict(objects=str(ycb_dir), object_names=NAMES, objects_per_episode=(3, 3),
              width=200, height=150, min_visible_pixels=20, object_filter="graspable",
              robot="hand", grasp=dict(n_candidates=300, max_simulated=8, trials=2,
                                       suction=dict(max_simulated=8, candidates=200)))
    kw.update(over)
    return kw


@pytest.fixture(scope="module")
def env(ycb_dir, cache_dir):
    e = PickClutterEnv(**env_kwargs(ycb_dir))
    yield e
    e.close()


def test_registered_env_passes_check_env(ycb_dir, cache_dir):
    env = gym.make("rede/PickClutter-v0", render_mode="rgb_array", **env_kwargs(ycb_dir))
    try:
        check_env(env.unwrapped)
        frame = env.unwrapped.render()
        assert frame.shape == (150, 200, 3) and frame.dtype == np.uint8 and frame.std() > 5
    finally:
        env.close()


def test_observation_matches_the_truth(env):
    obs, info = env.reset(seed=3)
    assert obs in env.observation_space
    ids = [int(i) for i in obs["ids"] if i]
    assert ids and set(ids) <= set(info["true_poses"])
    K, T_wc = obs["K"].astype(float), obs["camera_pose"].astype(float)
    assert np.allclose(T_wc[:3, :3].T @ T_wc[:3, :3], np.eye(3), atol=1e-5)
    assert T_wc[2, 2] < -0.8                     # looking down at the tray
    for k, oid in enumerate(obs["ids"]):
        if not oid:
            assert not obs["masks"][k].any()
            continue
        mask = obs["masks"][k].astype(bool)
        T = info["true_poses"][int(oid)]
        pts = sample_surface_points(env.specs[int(oid)], 20000) @ T[:3, :3].T + T[:3, 3]
        uv = np.round(pts[:, :2] / pts[:, 2:] * (K[0, 0], K[1, 1]) + K[:2, 2]).astype(int)
        inside = (uv >= 0).all(1) & (uv[:, 0] < 200) & (uv[:, 1] < 150)
        uv = uv[inside]
        # visible mask pixels are covered by the projected model, and depth agrees there
        cover = np.zeros_like(mask)
        cover[uv[:, 1], uv[:, 0]] = True
        assert (mask & cover).sum() >= 0.8 * mask.sum()
        nearest = np.full(mask.shape, np.inf)
        np.minimum.at(nearest, (uv[:, 1], uv[:, 0]), pts[inside, 2])
        both = mask & np.isfinite(nearest)
        assert np.median(np.abs(obs["depth"][both] - nearest[both])) < 0.01


def test_oracle_picks_succeed_with_the_floating_hand(env):
    picks = []
    for seed in (0, 1, 2):
        ep, ps = run_episode(env, OraclePoseSource(), seed)
        picks += ps
        assert ep["cleared"] >= 2 / 3
    rate = np.mean([p["success"] for p in picks])
    assert rate >= 0.9, [(p["object"], p["outcome"]) for p in picks]
    assert all(p["adds"] < 1e-6 for p in picks)


def test_a_pose_five_centimetres_off_fails(env):
    obs, info = env.reset(seed=0)
    oid = int(obs["ids"][0])
    T = info["true_poses"][oid].copy()
    T[:3, 3] += 0.05 * np.array([1.0, 1.0, 0.0]) / np.sqrt(2)      # 5 cm sideways in the image
    obs, reward, term, trunc, info = env.step({"obj_id": oid, "pose": T})
    assert reward == 0.0 and not info["success"] and info["failure"] in FAILURES
    assert 0.01 < info["adds"] <= 0.05 + 1e-6          # ADD-S: at most the shift
    assert oid in info["true_poses"]                               # still in the tray


def test_noisy_floor_points_do_not_block_a_low_grasp(env):
    """Observed points on the tray floor (with depth noise) are not obstacles: the hand's floor
    clearance already keeps it off the floor; an object's points just above the band are."""
    env.reset(seed=0)
    task = env.task
    floor = task.support.surface_z
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])                      # straight down, closing along x
    T[:3, 3] = (0.0, 0.0, floor + 0.003 + task.gripper.finger_z[1])   # fingertips 3 mm up
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.1, 0.1, (4000, 2))
    noisy_floor = np.column_stack([xy, floor + rng.uniform(-0.004, 0.004, len(xy))])
    assert task.plan(T[None], np.ones(1), noisy_floor).T_world_grasp is not None
    beside_finger = np.array([[0.08 / 2 + 0.01, 0.0, floor + 0.02]])  # an object at the finger
    assert task.plan(T[None], np.ones(1), np.vstack([noisy_floor, beside_finger])).T_world_grasp is None


def test_points_between_pads_counts_only_the_closing_region():
    from sim.grasp.gripper import GripperGeometry
    from sim.grasp.hand_checks import points_between_pads
    g = GripperGeometry()
    T = np.eye(4)
    T[:3, 3] = (0.1, 0.2, 0.3)
    inside = np.array([[0.0, 0.0, 0.0], [0.019, 0.008, -0.024], [0.0, 0.0, 0.008]])
    outside = np.array([[0.021, 0.0, 0.0], [0.0, 0.01, 0.0], [0.0, 0.0, -0.03], [0.0, 0.0, 0.01]])
    pts = np.vstack([inside, outside]) + T[:3, 3]
    assert points_between_pads(T[None], pts, g, 0.04).tolist() == [3]
    R = T.copy()
    R[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]          # turned 90 degrees about the approach
    # now the pads face along world y: the 1 cm y offset is between them, the 19 mm x one not
    assert points_between_pads(R[None], pts, g, 0.04).tolist() == [3]
    assert points_between_pads(R[None], pts[[0, 2, 4]], g, 0.04).tolist() == [3]


def _wall(thickness=0.0026, n=40):
    """Both faces of a thin wall (a mug's rim) across the pads of a grasp at the origin:
    points (M, 3) and outward normals (M, 3), the faces at x = +-thickness / 2."""
    y, z = np.meshgrid(np.linspace(-0.02, 0.02, n), np.linspace(-0.03, 0.01, n))
    face = np.stack([np.zeros(y.size), y.ravel(), z.ravel()], 1)
    front, back = face + (thickness / 2, 0, 0), face - (thickness / 2, 0, 0)
    normals = np.repeat([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]], len(face), axis=0)
    return np.vstack([front, back]), normals


def test_local_grasp_refinement_moves_the_grasp_onto_the_observed_wall():
    """The observed wall is 1.5 mm behind where the estimate put it, more than half its
    thickness: only the camera-facing model surface pairs with the observed (front) points,
    so the grasp moves the full 1.5 mm, not 1.1 mm the other way onto the back face."""
    from sim.grasp.hand_checks import refine_grasp_offset
    model, normals = _wall()
    camera = np.array([0.5, 0.0, -0.3])
    true_shift = np.array([-0.0015, 0.0, 0.0])
    observed = model[:len(model) // 2][::3] + true_shift + (0, 0.0003, 0.0002)   # other samples
    delta = refine_grasp_offset(np.eye(4), observed, model, normals, camera, width=0.033)
    assert np.allclose(delta, true_shift, atol=3e-4)
    # capped, and nothing to go on gives no move
    capped = refine_grasp_offset(np.eye(4), observed, model, normals, camera, width=0.033,
                                 max_shift=0.001)
    assert np.linalg.norm(capped) == pytest.approx(0.001, abs=1e-9)
    assert not refine_grasp_offset(np.eye(4), observed[:5], model, normals, camera,
                                   width=0.033).any()
    far = observed + (0.0, 0.0, 0.2)            # nowhere near the pads
    assert not refine_grasp_offset(np.eye(4), far, model, normals, camera, width=0.033).any()


def test_refinement_in_the_env_undoes_a_pose_error_at_the_grasp(env):
    """With the true pose the chosen grasp hardly moves; with the pose 3 mm off along that
    grasp's closing axis, the same grasp is refined back to within 1 mm of it."""
    from sim.grasp.pose_sources import make_action
    obs, info = env.reset(seed=3)
    truth = OraclePoseSource().estimate(obs, info)
    oid = next(i for i in truth if env.plan(make_action(i, *truth[i])).T_world_grasp is not None)
    T, _ = truth[oid]
    plan = env.plan(make_action(oid, T, 1.0))
    assert plan.counts["refined_mm"] < 0.5
    G = plan.T_world_grasp
    wrong = T.copy()
    wrong[:3, 3] += env.T_world_cam[:3, :3].T @ (0.003 * G[:3, 0])   # world shift -> camera
    moved = env.plan(make_action(oid, wrong, 1.0))
    assert np.allclose(moved.T_world_grasp[:3, :3], G[:3, :3])        # the same grasp
    assert moved.counts["refined_mm"] > 1.5
    assert abs((moved.T_world_grasp[:3, 3] - G[:3, 3]) @ G[:3, 0]) < 0.001


def test_a_grasp_where_the_target_is_not_seen_is_not_run(env):
    """A pose turned so that the target's grasps land where none of its observed points are
    (a mug turned about its axis puts its handle grasps in the air) gives no valid grasp;
    the same grasp with the target's points between its pads is run."""
    env.reset(seed=0)
    task = env.task
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (0.0, 0.0, task.support.surface_z + 0.05)
    between = T[:3, 3] + np.array([[0.0, 0.0, 0.0], [0.005, 0.0, 0.002], [-0.005, 0.003, 0.01]])
    assert task.plan(T[None], np.ones(1), np.zeros((0, 3)), target_cloud=between).T_world_grasp is not None
    far = between + (0.1, 0.0, 0.0)
    plan = task.plan(T[None], np.ones(1), np.zeros((0, 3)), target_cloud=far)
    assert plan.T_world_grasp is None and plan.counts["supported"] == 0
    assert task.plan(T[None], np.ones(1), np.zeros((0, 3))).T_world_grasp is not None   # no check


def test_a_suction_grasp_is_reseated_on_the_observed_face(env):
    """A cup grasp that the estimate put 4 mm above a face, tilted 10 degrees and with its
    rim 5 mm over the face's edge is run squared to the face as observed, its rim on it; a
    grasp whose target is seen nowhere near stays as it was (the fallback)."""
    env.reset(seed=0)
    task = env.task
    top = task.support.surface_z + 0.05
    x, y = np.meshgrid(np.arange(-0.03, 0.03 + 1e-9, 0.002), np.arange(-0.03, 0.03 + 1e-9, 0.002))
    face = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, top)])
    a = np.radians(10.0)
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0]) @ np.array(
        [[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    T[:3, 3] = (0.03 - 0.012 + 0.005, 0.0, top + 0.004)
    plan = task.plan(T[None], np.ones(1), np.zeros((0, 3)), target_cloud=face,
                     effector="suction")
    G = plan.T_world_grasp
    assert plan.counts["observed_seal"] == 1 and G is not None
    np.testing.assert_allclose(G[:3, 2], [0.0, 0.0, -1.0], atol=1e-6)
    assert abs(G[2, 3] - top) < 1e-6 and G[0, 3] < T[0, 3] - 0.001
    # a 6 mm step under the rim wherever it may move: not re-seated, run as it was
    step = face.copy()
    step[step[:, 0] > 0, 2] -= 0.006
    T2 = T.copy()
    T2[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T2[:3, 3] = (0.0, 0.0, top)
    kept = task.plan(T2[None], np.ones(1), np.zeros((0, 3)), target_cloud=step,
                     effector="suction")
    assert kept.counts["observed_seal"] == 0
    np.testing.assert_allclose(kept.T_world_grasp, T2)


def test_bad_actions_fail_cleanly(env):
    obs, info = env.reset(seed=1)
    oid = int(obs["ids"][0])
    T = info["true_poses"][oid]
    absent = next(i for i in range(1, 100) if i not in env.specs)
    nan = T.copy()
    nan[0, 3] = np.nan
    skew = T.copy()
    skew[:3, :3] *= 1.3
    for action, why in (({"obj_id": absent, "pose": T}, "not an object"),
                        ({"obj_id": oid, "pose": nan}, "non-finite"),
                        ({"obj_id": oid, "pose": skew}, "orthonormal")):
        obs2, reward, term, trunc, info2 = env.step(action)
        assert reward == 0.0 and info2["failure"] == "no_valid_grasp"
        assert why in info2["invalid_action"]
        assert np.array_equal(obs2["ids"], obs["ids"])            # nothing moved
    with pytest.raises(InvalidActionError, match="4 x 4"):
        env.step({"obj_id": oid, "pose": np.eye(3)})
    with pytest.raises(InvalidActionError, match="obj_id"):
        env.step({"pose": T})
    # the simulation is intact: a proper oracle pick still works
    env.reset(seed=1)
    assert run_episode(env, OraclePoseSource(), 1)[0]["picked"] >= 2


def test_check_pose():
    assert check_pose(np.eye(4)) is None
    assert "last row" in check_pose(np.ones((4, 4)))
    assert "orthonormal" in check_pose(np.diag([1.0, 1.0, -1.0, 1.0]))


def test_episode_ends_after_two_failures_in_a_row(env):
    obs, info = env.reset(seed=2)
    far = np.eye(4)
    far[:3, 3] = (0, 0, 3.0)
    for k in range(2):
        obs, r, term, trunc, info = env.step({"obj_id": int(obs["ids"][0]), "pose": far})
        assert r == 0.0 and not term
    assert trunc and env.failures_in_row == 2


@pytest.mark.parametrize("robot", ["hand", "auto"])
def test_async_vector_env_one_client_per_worker(ycb_dir, cache_dir, robot):
    venv = gym.make_vec("rede/PickClutter-v0", num_envs=2, vectorization_mode="async",
                        vector_kwargs={"context": "spawn"}, **env_kwargs(ycb_dir, robot=robot))
    try:
        obs, info = venv.reset(seed=[5, 6])
        assert obs["rgb"].shape == (2, 150, 200, 3)
        assert not np.array_equal(obs["depth"][0], obs["depth"][1])
        oid = obs["ids"][:, 0]
        poses = np.stack([info["true_poses"][int(i)][k] for k, i in enumerate(oid)])
        obs, reward, term, trunc, info = venv.step(
            {"obj_id": oid, "pose": poses.astype(np.float32), "score": np.ones(2, np.float32),
             "kind": np.zeros(2, np.int64)})
        assert reward.shape == (2,) and set(info["outcome"]) <= {"success", *FAILURES}
        assert reward.sum() >= 1
    finally:
        venv.close()


# ----------------------------------------------------------------------- suction and auto

BOXES = ("004_sugar_box", "009_gelatin_box")
MIXED = ("002_master_chef_can", "011_banana", "040_large_marker")   # cup only, jaw, neither


def test_suction_env_passes_check_env_and_labels_its_failures(ycb_dir, cache_dir):
    env = gym.make("rede/PickClutter-v0", **env_kwargs(ycb_dir, object_names=BOXES,
                                                        objects_per_episode=(2, 2),
                                                        robot="suction"))
    try:
        check_env(env.unwrapped)
        base = env.unwrapped
        assert base.effectors == ("suction",) and set(base.target_ids) == {
            s.obj_id for s in base.objects}
        ep, picks = run_episode(env, OraclePoseSource(), seed=4)
        assert ep["cleared"] == 1.0, [(p["object"], p["outcome"]) for p in picks]
        assert {p["effector"] for p in picks} == {"suction"}
        obs, info = env.reset(seed=5)
        oid = int(obs["ids"][0])
        T = info["true_poses"][oid].copy()
        T[:3, 3] += 0.05 * np.array([1.0, 1.0, 0.0]) / np.sqrt(2)
        # without the re-seating on the observed surface, which can move a grasp that the
        # wrong pose put near the box's face onto it
        base.task.suction.observed_seal = False
        obs, reward, term, trunc, info = env.step({"obj_id": oid, "pose": T})
        assert reward == 0.0 and info["failure"] in FAILURES
        assert info["failure"] not in ("missed", "slipped")      # the cup's own labels
    finally:
        env.close()


def test_auto_env_piles_clutter_and_picks_targets_with_the_fitting_effector(ycb_dir, cache_dir):
    env = PickClutterEnv(**env_kwargs(ycb_dir, object_names=MIXED, robot="auto",
                                      object_filter="pickable", min_pickable=0.5))
    try:
        check_env(env)
        ids = {s.name: s.obj_id for s in env.objects}
        assert set(ids) == set(MIXED)                        # the pile draws from all three
        assert ids["040_large_marker"] not in env.target_ids  # no grasp fits: clutter
        assert env.pickable_by_effector["jaw"][ids["002_master_chef_can"]] == 0.0
        assert env.pickable_by_effector["suction"][ids["002_master_chef_can"]] > 0.5
        obs, info = env.reset(seed=0)
        assert set(info["true_poses"]) == set(ids.values())
        assert ids["040_large_marker"] not in info["targets"]
        T = info["true_poses"][ids["040_large_marker"]]
        obs, r, term, trunc, info = env.step({"obj_id": ids["040_large_marker"], "pose": T})
        assert r == 0.0 and "clutter" in info["invalid_action"]
        used, ends = set(), []
        for seed in (1, 2):
            ep, picks = run_episode(env, OraclePoseSource(), seed)
            used |= {p["effector"] for p in picks if p["success"]}
            ends.append(ep)
            assert ep["objects"] == 2 and ep["clutter"] == ["040_large_marker"]
        assert used == {"jaw", "suction"}, ends
        assert any(e["end"] == "cleared" for e in ends)       # the marker stays behind
        assert ids["040_large_marker"] in env.task.object_ids
    finally:
        env.close()


def test_without_clutter_piles_hold_targets_only(ycb_dir, cache_dir):
    env = PickClutterEnv(**env_kwargs(ycb_dir, object_names=MIXED, robot="hand",
                                      objects_per_episode=(2, 2), object_filter="graspable",
                                      clutter=False))
    try:
        names = {s.name for s in env.objects}
        assert {s.obj_id for s in env.objects} == set(env.target_ids)
        assert "011_banana" in names and "002_master_chef_can" not in names   # no jaw grasp
        obs, info = env.reset(seed=0)
        assert set(info["true_poses"]) <= set(env.target_ids)
    finally:
        env.close()
