"""The Panda arm and the floating hand: finger coupling, IK reach, straight-line motion."""
import numpy as np
import pybullet
import pybullet_data
import pytest

from sim.grasp.gripper import (
    MAX_WIDTH,
    GripperGeometry,
    flip_fingers,
    hand_T_tcp,
    points_in_boxes,
)
from sim.grasp.robot import (
    PANDA_READY,
    FloatingHand,
    PandaArm,
    PandaKinematics,
    pose_error,
)
from sim.scene.bullet import Bullet


def top_down(x: float, y: float, z: float, yaw: float = 0.0) -> np.ndarray:
    """A TCP pose approaching straight down (+z of the grasp frame = world -z)."""
    c, s = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = (x, y, z)
    return T


@pytest.fixture
def sim():
    with Bullet() as b:
        b.load_urdf(f"{pybullet_data.getDataPath()}/plane.urdf", fixed=True)
        yield b


def _box(sim, half, pos, mass=0.1):
    c = sim.client
    shape = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=list(half))
    body = c.createMultiBody(mass, shape, -1, list(pos))
    c.changeDynamics(body, -1, lateralFriction=0.8)
    return body


def _close_tracking_asymmetry(robot, sim, steps=150, force=40.0):
    """Close with the motor for ``steps`` steps; the largest |q_left - q_right| seen, m."""
    c = sim.client
    c.setJointMotorControl2(robot.body, robot.fingers.joints[0], pybullet.VELOCITY_CONTROL,
                            targetVelocity=-0.1, force=force)
    worst = 0.0
    for _ in range(steps):
        sim.step()
        q = robot.fingers.positions()
        worst = max(worst, abs(q[0] - q[1]))
    return worst


def test_gear_keeps_floating_hand_fingers_symmetric_on_offset_object(sim):
    # a free box resting 15 mm off the hand's centre line: the first finger to touch pushes it
    # towards the centre and the other follows through the gear constraint
    box = _box(sim, (0.02, 0.02, 0.02), (0.015, 0.0, 0.02))
    sim.step(60)
    hand = FloatingHand(sim, top_down(0.0, 0.0, 0.3))
    assert hand.move_tcp(top_down(0.0, 0.0, 0.02), max_steps=600)
    worst = _close_tracking_asymmetry(hand, sim)
    assert worst < 1e-3
    assert hand.fingers_in_contact_with(box) == (True, True)
    assert abs(sim.positions([box])[0, 0]) < 3e-3           # centred between the fingers
    assert 0.038 < hand.grasp_width() < 0.046                 # the box is 40 mm wide


def test_gear_keeps_arm_fingers_symmetric(sim):
    arm = PandaArm(sim)
    T = arm.tcp_pose()
    # a fixed box touching only the left finger's side: the gear stops both fingers at once
    box = _box(sim, (0.015, 0.015, 0.015), T[:3, 3] + 0.012 * T[:3, 0], mass=0.0)
    worst = _close_tracking_asymmetry(arm, sim)
    assert worst < 1e-3
    assert arm.in_contact_with(box)
    assert sum(arm.fingers_in_contact_with(box)) == 1
    assert arm.grasp_width() == pytest.approx(2 * (0.012 + 0.015), abs=4e-3)


@pytest.mark.parametrize("target", [(0.05, 0.1, 0.15), (-0.15, -0.2, 0.06), (0.1, 0.05, 0.3)])
def test_arm_reaches_ik_target(sim, target):
    arm = PandaArm(sim)
    T = top_down(*target, yaw=0.4)
    assert arm.move_tcp(T, max_steps=1500, tol=0.01)
    sim.step(60)
    dt, dr = pose_error(arm.tcp_pose(), T)
    assert dt < 0.01 and dr < np.radians(3)


def test_arm_takes_the_finger_swapped_twin_when_allowed(sim):
    arm = PandaArm(sim)
    T = top_down(0.0, 0.2, 0.04, yaw=2.5)     # the flange would need ~3.3 rad on joint 7
    assert arm.can_reach(T) and not arm.can_reach(T, allow_flip=False, tol=1e-3)
    assert arm.move_tcp(T, max_steps=1500, tol=0.005, allow_flip=True)
    reached = arm.tcp_pose()
    assert min(pose_error(reached, T)[1], pose_error(reached, flip_fingers(T))[1]) < np.radians(3)
    assert np.allclose(reached[:3, 2], T[:3, 2], atol=0.05)        # same approach axis
    far = top_down(0.9, 0.0, 0.04)
    assert not arm.can_reach(far)


def test_arm_picks_a_box_from_the_plane(sim):
    box = _box(sim, (0.025, 0.05, 0.04), (0.1, 0.05, 0.04), mass=0.4)
    sim.step(60)
    arm = PandaArm(sim)
    assert arm.move_tcp(top_down(0.1, 0.05, 0.2), max_steps=1500, allow_flip=True)
    assert arm.move_tcp(top_down(0.1, 0.05, 0.05), max_steps=600, allow_flip=True)
    assert arm.close(40.0) == pytest.approx(0.05, abs=4e-3)          # the box is 5 cm across
    assert arm.move_tcp(top_down(0.1, 0.05, 0.25), max_steps=1500, allow_flip=True)
    sim.step(120)
    assert sim.positions([box])[0, 2] == pytest.approx(0.24, abs=0.01)
    assert arm.fingers_in_contact_with(box) == (True, True)


def test_kinematics_round_trip():
    kin = PandaKinematics()
    q_goal = np.array(PANDA_READY) + np.array([0.3, 0.2, -0.2, 0.3, 0.1, -0.2, 0.4])
    T = kin.forward(q_goal)
    q, err = kin.inverse(T, np.array(PANDA_READY))
    assert err < 1e-3
    dt, dr = pose_error(kin.forward(q), T)
    assert dt < 1e-3 and dr < 1e-2
    kin.close()


def test_floating_hand_follows_straight_line(sim):
    path = []

    class Recording:                     # a Bullet look-alike that records the TCP per step
        client = sim.client

        def step(self, n=1):
            sim.step(n)
            path.append(hand.tcp_pose()[:3, 3])

    hand = FloatingHand(Recording(), top_down(0.0, 0.0, 0.3))
    goal = top_down(0.1, -0.05, 0.2, yaw=0.8)
    start = hand.tcp_pose()[:3, 3]
    assert hand.move_tcp(goal, max_steps=600, tol=1e-3)
    line = (goal[:3, 3] - start) / np.linalg.norm(goal[:3, 3] - start)
    off_line = np.linalg.norm(np.cross(np.array(path) - start, line), axis=1)
    assert len(path) > 20 and off_line.max() < 3e-3
    dt, dr = pose_error(hand.tcp_pose(), goal)
    assert dt < 1e-3 and dr < np.radians(2)


def test_robots_accept_a_raw_client_id():
    cid = pybullet.connect(pybullet.DIRECT)
    try:
        pybullet.setGravity(0, 0, -9.81, physicsClientId=cid)
        hand = FloatingHand(cid, top_down(0.0, 0.0, 0.3))
        assert hand.open(0.05) == pytest.approx(0.05, abs=1e-3)
        assert hand.move_tcp(top_down(0.0, 0.0, 0.25), max_steps=300)
    finally:
        pybullet.disconnect(cid)


def test_tcp_sits_between_the_fingertip_pads(sim):
    hand = FloatingHand(sim, top_down(0.0, 0.0, 0.3))
    hand.open(0.06)
    T = hand.tcp_pose()
    to_world = lambda p: (T[:3, :3] @ np.asarray(p, float).T).T + T[:3, 3]   # noqa: E731
    # rays from the TCP outwards along +-x hit the pad faces 30 mm away
    out = sim.client.rayTestBatch(to_world([[0, 0, 0]] * 2).tolist(),
                                  to_world([[0.06, 0, 0], [-0.06, 0, 0]]).tolist())
    for (body, link, frac, *_), j in zip(out, hand.fingers.joints):    # left finger on +x
        assert (body, link) == (hand.body, j)
        assert 0.06 * frac == pytest.approx(0.03, abs=2e-3)
    # a ray along -z (back towards the hand) beside the pad meets the fingertip ~9 mm ahead
    out = sim.client.rayTestBatch(to_world([[0.035, 0, 0.05]]).tolist(),
                                  to_world([[0.035, 0, -0.05]]).tolist())
    assert out[0][0] == hand.body
    assert 0.05 - 0.1 * out[0][2] == pytest.approx(0.0088, abs=2e-3)
    assert np.allclose(hand_T_tcp()[:3, 0], (0, 1, 0))   # closing axis = the hand's y


def test_gripper_boxes_bound_the_open_fingers():
    g = GripperGeometry()
    centers, halves = g.boxes(MAX_WIDTH)
    inner = np.array([[MAX_WIDTH / 2 - 1e-3, 0, 0], [-MAX_WIDTH / 2 + 1e-3, 0, 0]])
    outer = np.array([[MAX_WIDTH / 2 + 0.01, 0, 0], [-MAX_WIDTH / 2 - 0.01, 0, 0],
                      [0, 0, -0.06]])
    assert not points_in_boxes(inner, centers, halves).any()
    assert points_in_boxes(outer, centers, halves).all()
