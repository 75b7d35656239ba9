"""Pose sources: oracle, fixed-size noise, the model-free centroid grasp, REDE, target choice."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from sim.grasp.pose_sources import (
    CentroidGraspSource,
    NoisyOraclePoseSource,
    OraclePoseSource,
    PoseSourceError,
    RedePoseSource,
    centroid_grasp,
    choose_target,
    make_action,
    make_pose_source,
    perturb_pose,
)


def fake_obs(ids, shape=(40, 60)):
    n = 4
    masks = np.zeros((n,) + shape, np.uint8)
    padded = np.zeros(n, np.int64)
    padded[:len(ids)] = ids
    return {"ids": padded, "masks": masks, "camera_pose": np.eye(4, dtype=np.float32)}


def pose(t, rotvec=(0, 0, 0)):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(rotvec).as_matrix()
    T[:3, 3] = t
    return T


def test_oracle_returns_the_true_poses_of_visible_objects_only():
    truth = {3: pose((0, 0, 1)), 5: pose((0.1, 0, 1)), 7: pose((0, 0.1, 1))}
    est = OraclePoseSource().estimate(fake_obs([3, 7]), {"true_poses": truth})
    assert sorted(est) == [3, 7]
    assert np.array_equal(est[7][0], truth[7]) and est[7][1] == 1.0
    with pytest.raises(PoseSourceError, match="true_poses"):
        OraclePoseSource().estimate(fake_obs([3]), {})


def test_noise_has_exactly_the_given_size():
    rng = np.random.default_rng(0)
    center = np.array([0.01, -0.02, 0.05])
    for _ in range(20):
        T = pose(rng.normal(size=3), rng.normal(size=3))
        N = perturb_pose(T, center, 0.02, np.radians(10.0), rng)
        c, c_n = T[:3, :3] @ center + T[:3, 3], N[:3, :3] @ center + N[:3, 3]
        assert np.linalg.norm(c_n - c) == pytest.approx(0.02)
        angle = np.degrees(Rotation.from_matrix(N[:3, :3] @ T[:3, :3].T).magnitude())
        assert angle == pytest.approx(10.0)
    src = NoisyOraclePoseSource(0.01, 5.0, seed=1, centers={3: center})
    truth = {3: pose((0, 0, 1))}
    a = src.estimate(fake_obs([3]), {"true_poses": truth})[3][0]
    b = src.estimate(fake_obs([3]), {"true_poses": truth})[3][0]
    assert not np.allclose(a, b)                                # fresh directions per call
    with pytest.raises(PoseSourceError):
        NoisyOraclePoseSource(-1.0)


def test_centroid_grasp_closes_across_the_long_axis():
    rng = np.random.default_rng(0)
    # the top of a 16 x 4 cm bar lying along world y, 5 cm high, on a floor at z = 0
    pts = np.column_stack([rng.uniform(-0.02, 0.02, 500) + 0.1, rng.uniform(-0.08, 0.08, 500),
                           np.full(500, 0.05)])
    T = centroid_grasp(pts, floor_z=0.0, grasp_depth=0.02)
    assert np.allclose(T[:3, 2], (0, 0, -1))                     # straight down
    assert abs(T[1, 0]) < 0.05                                   # closing along x, across
    assert np.allclose(np.linalg.det(T[:3, :3]), 1.0)
    assert T[:3, 3] == pytest.approx((0.1, 0.0, 0.03), abs=0.005)
    low = centroid_grasp(pts * (1, 1, 0.2), floor_z=0.0)          # a flat object: keep off the floor
    assert low[2, 3] == pytest.approx(0.012)
    assert centroid_grasp(pts[:5], 0.0) is None


def test_centroid_source_on_a_depth_image():
    K = np.array([[100.0, 0, 30], [0, 100.0, 20], [0, 0, 1]])
    depth = np.full((40, 60), 1.0, np.float32)                   # floor 1 m below the camera
    depth[15:25, 10:50] = 0.95                                   # a bar 5 cm high, along u
    obs = fake_obs([4])
    obs["masks"][0, 15:25, 10:50] = 1
    obs.update(depth=depth, K=K.astype(np.float32))
    T_wc = np.diag([1.0, -1.0, -1.0, 1.0])                       # camera looking down at z=0
    T_wc[2, 3] = 1.0
    obs["camera_pose"] = T_wc.astype(np.float32)
    src = CentroidGraspSource()
    assert src.kind == "grasp"
    T = T_wc @ src.estimate(obs, {})[4][0]
    assert np.allclose(T[:3, 2], (0, 0, -1), atol=1e-6)
    assert abs(T[0, 0]) < 0.1                                    # closes across the bar (along y)
    assert T[2, 3] == pytest.approx(0.03, abs=0.002)


def test_choose_target_by_score_then_height_and_feasibility():
    est = {1: (pose((0, 0, 1.0)), 0.5), 2: (pose((0, 0, 0.9)), 0.9), 3: (pose((0, 0, 0.8)), 0.9)}
    obs = fake_obs([1, 2, 3])
    obs["camera_pose"] = np.diag([1.0, -1.0, -1.0, 1.0]).astype(np.float32)   # world z = -cam z
    assert choose_target(est, obs, "score") == 3                 # tie on score: higher up wins
    assert choose_target(est, obs, "topmost") == 3
    assert choose_target(est, obs, "score", feasible=lambda i: i == 1) == 1
    assert choose_target(est, obs, "score", feasible=lambda i: False) == 3
    assert choose_target(est, obs, "score", avoid=[3]) == 2      # the one that just failed: last
    assert choose_target(est, obs, "score", feasible=lambda i: i == 3, avoid=[3]) == 3  # unless alone
    assert choose_target({}, obs) is None
    with pytest.raises(PoseSourceError):
        choose_target(est, obs, "random")
    a = make_action(3, est[3][0], 0.9, "grasp")
    assert a["kind"] == 1 and a["pose"].dtype == np.float32


def test_make_pose_source_errors():
    with pytest.raises(PoseSourceError, match="ckpt"):
        make_pose_source("rede")
    with pytest.raises(PoseSourceError, match="unknown"):
        make_pose_source("magic")


def test_rede_source_maps_the_ycbv_frame_back_to_the_mesh_frame(tmp_path):
    from sim.scene.objects import ObjectSpec
    from tests.fixtures import rede as fixtures_rede
    root = fixtures_rede.build(tmp_path / "bop", n_scenes=1)
    ckpt = fixtures_rede.untrained_checkpoint(root, tmp_path / "tiny.pt")
    mesh_src = RedePoseSource(ckpt)
    oid = mesh_src.estimator.obj_ids[0]
    T_m = pose((0.01, 0.02, -0.03), (0.1, 0.2, 0.3))
    spec = ObjectSpec(name="x", obj_id=oid, mesh_path=tmp_path / "x.obj",
                      collision_path=tmp_path / "x.obj", T_to_ycbv=tuple(T_m.ravel()))
    ycbv_src = RedePoseSource(ckpt, [spec], model_frame="ycbv")
    K = np.array([[200.0, 0, 32], [0, 200.0, 24], [0, 0, 1]], np.float32)
    depth = np.full((48, 64), 0.8, np.float32)
    depth[12:36, 16:48] = 0.7 + 0.01 * np.random.default_rng(0).random((24, 32))
    rgb = np.random.default_rng(1).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    masks = np.zeros((2, 48, 64), np.uint8)
    masks[0, 12:36, 16:48] = 1
    obs = {"rgb": rgb, "depth": depth, "K": K, "ids": np.array([oid, 0]), "masks": masks}
    a, b = mesh_src.estimate(obs, {}), ycbv_src.estimate(obs, {})
    assert list(a) == [oid] and 0 <= a[oid][1] <= 1
    R = a[oid][0][:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-5)
    assert np.allclose(b[oid][0], a[oid][0] @ T_m, atol=1e-6)
    icp_src = make_pose_source("rede", ckpt=ckpt, icp=True)          # rede grasp --icp
    assert icp_src.estimator.settings.icp and not mesh_src.estimator.settings.icp
    c = icp_src.estimate(obs, {})
    assert list(c) == [oid] and not np.allclose(c[oid][0], a[oid][0], atol=1e-4)  # ICP moved it
    assert np.allclose(c[oid][0][:3, :3].T @ c[oid][0][:3, :3], np.eye(3), atol=1e-5)
    with pytest.raises(PoseSourceError, match="T_g16k_to_ycbv"):
        RedePoseSource(ckpt, [ObjectSpec("y", oid, tmp_path, tmp_path)], model_frame="ycbv")


def test_rede_source_refuses_a_checkpoint_of_other_objects(tmp_path):
    """YCB ids on the procedural set (the same ids, other shapes) must not pass silently."""
    import trimesh

    from sim.scene.objects import ObjectSpec
    from tests.fixtures import rede as fixtures_rede
    from tests.fixtures.bop import BOX_ID
    root = fixtures_rede.build(tmp_path / "bop", n_scenes=1)
    ckpt = fixtures_rede.untrained_checkpoint(root, tmp_path / "tiny.pt")

    def spec(extents, name):
        path = tmp_path / f"{name}.obj"
        trimesh.creation.box(extents=extents).export(path)
        return ObjectSpec(name=name, obj_id=BOX_ID, mesh_path=path, collision_path=path)

    same = spec((0.06, 0.04, 0.09), "same_box")             # the fixture's box
    make_pose_source("rede", [same], ckpt=ckpt)
    with pytest.raises(PoseSourceError, match="big_box.*--objects"):
        make_pose_source("rede", [spec((0.3, 0.2, 0.1), "big_box")], ckpt=ckpt)
