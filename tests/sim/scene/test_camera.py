import numpy as np
import pytest

from rede.core.errors import UserError
from rede.core.transforms import project
from sim.scene.camera import (
    CameraConfig,
    CameraIntrinsics,
    look_at,
    opencv_to_opengl,
    sample_camera_poses,
)


def _is_rotation(R):
    return np.allclose(R @ np.swapaxes(R, -1, -2), np.eye(3), atol=1e-9) and \
        np.allclose(np.linalg.det(R), 1.0)


def test_intrinsics_default_is_ycb_video():
    K = CameraIntrinsics().K
    assert K.shape == (3, 3)
    assert np.allclose(K, [[1066.778, 0, 312.9869], [0, 1067.487, 241.3109], [0, 0, 1]])


def test_scaled_intrinsics_keep_the_same_rays():
    intr = CameraIntrinsics()
    half = intr.scaled(320, 240)
    assert (half.width, half.height) == (320, 240)
    pts = np.random.default_rng(0).uniform([-0.2, -0.2, 0.5], [0.2, 0.2, 1.5], (50, 3))
    uv, uv_half = project(pts, intr.K), project(pts, half.K)
    # pixel centres at integers: a point at pixel u lands at (u + 0.5) * s - 0.5
    assert np.allclose(uv_half, (uv + 0.5) * 0.5 - 0.5)
    back = half.scaled(640, 480)
    assert np.allclose(back.K, intr.K)


def test_look_at_points_the_optical_axis_at_the_target():
    eye, target = np.array([0.5, -0.4, 0.7]), np.array([0.05, 0.02, 0.03])
    T = look_at(eye, target)
    assert _is_rotation(T[:3, :3])
    assert np.allclose(T[:3, 3], eye)
    assert np.allclose(T[:3, 2], (target - eye) / np.linalg.norm(target - eye))
    # OpenCV: image y points down, i.e. away from the world up direction
    assert T[:3, 1] @ np.array([0, 0, 1.0]) < 0
    p_cam = np.linalg.inv(T) @ np.append(target, 1.0)
    assert np.allclose(project(p_cam[:3], CameraIntrinsics().K), [312.9869, 241.3109])


def test_look_at_straight_down_and_batched():
    T = look_at(np.array([[0, 0, 1.0], [1.0, 0, 0]]), np.zeros(3))
    assert T.shape == (2, 4, 4)
    assert _is_rotation(T[:, :3, :3])
    assert np.allclose(T[0, :3, 2], [0, 0, -1])
    assert np.allclose(T[1, :3, 2], [-1, 0, 0])


@pytest.mark.parametrize("roll", [0.0, 15.0])
def test_sampled_poses_look_at_the_target_within_ranges(roll):
    cfg = CameraConfig(distance_range=(0.6, 1.1), elevation_range=(35, 85),
                       azimuth_range=(-90, 90), lookat_jitter=0.0, roll_jitter=roll)
    target = np.array([0.02, -0.03, 0.05])
    T = sample_camera_poses(np.random.default_rng(1), 200, target, cfg)
    assert T.shape == (200, 4, 4)
    assert _is_rotation(T[:, :3, :3])
    K = CameraIntrinsics().K
    p_cam = np.einsum("nij,j->ni", np.linalg.inv(T), np.append(target, 1.0))[:, :3]
    assert np.all(p_cam[:, 2] > 0)
    assert np.allclose(project(p_cam, K), K[:2, 2], atol=1e-6)
    offset = T[:, :3, 3] - target
    dist = np.linalg.norm(offset, axis=1)
    elev = np.degrees(np.arcsin(offset[:, 2] / dist))
    azim = np.degrees(np.arctan2(offset[:, 1], offset[:, 0]))
    assert dist.min() >= 0.6 - 1e-9 and dist.max() <= 1.1 + 1e-9
    assert elev.min() >= 35 - 1e-6 and elev.max() <= 85 + 1e-6
    assert azim.min() >= -90 - 1e-6 and azim.max() <= 90 + 1e-6
    assert dist.max() - dist.min() > 0.3 and elev.max() - elev.min() > 30   # really spread
    # roll turns the image about the optical axis: x no longer horizontal
    tilt = np.abs(T[:, 2, 0])
    assert (tilt.max() > 0.05) == (roll > 0)


def test_lookat_jitter_moves_the_target_off_centre_but_keeps_it_in_view():
    cfg = CameraConfig(lookat_jitter=0.02, roll_jitter=0.0)
    T = sample_camera_poses(np.random.default_rng(2), 100, np.zeros(3), cfg)
    K = CameraIntrinsics().K
    uv = project(np.linalg.inv(T)[:, :3, 3], K)          # the target (origin) in each image
    off = np.linalg.norm(uv - K[:2, 2], axis=1)
    assert off.max() > 1.0
    assert off.max() < 200


def test_sampling_is_deterministic():
    a = sample_camera_poses(np.random.default_rng(5), 4, np.zeros(3))
    b = sample_camera_poses(np.random.default_rng(5), 4, np.zeros(3))
    assert np.array_equal(a, b)


def test_opencv_to_opengl_flips_y_and_z():
    T = look_at(np.array([0.3, 0.2, 0.9]), np.zeros(3))
    G = opencv_to_opengl(T)
    assert np.allclose(G[:3, 0], T[:3, 0]) and np.allclose(G[:3, 3], T[:3, 3])
    assert np.allclose(G[:3, 1], -T[:3, 1]) and np.allclose(G[:3, 2], -T[:3, 2])
    assert np.allclose(opencv_to_opengl(G), T)


@pytest.mark.parametrize("kwargs", [dict(distance_range=(1.0, 0.5)), dict(distance_range=(0, 1)),
                                    dict(elevation_range=(10, 95)), dict(lookat_jitter=-1)])
def test_bad_camera_config_is_a_user_error(kwargs):
    with pytest.raises(UserError):
        CameraConfig(**kwargs)
