import numpy as np
import pytest

from isptrack import rotations as rot
from isptrack.body import SEGMENTS, BodyModel, CalibrationError, Geometry, calibrate_npose
from isptrack.sim.motion import ArmWall, make_motion
from isptrack.sim.sensors import random_mounts

I15 = np.repeat(np.eye(3)[None], 15, axis=0)


def test_npose_is_identity_everywhere():
    m = BodyModel()
    p = m.pose(I15)
    assert len(m.joints) == 14 and np.allclose(p.joint_angle, 0) and not p.joint_limit.any()
    i = m.index
    # the feet touch the floor, the head's top is at body height
    assert np.isclose(p.p_dist[i["foot_l"], 2], 0.0, atol=1e-9)
    assert np.isclose(p.p_dist[i["head"], 2], 1.75, atol=1e-9)
    assert p.p_prox[i["upper_arm_r"], 0] > 0 > p.p_prox[i["upper_arm_l"], 0]


def test_elbow_bent_90_degrees():
    m = BodyModel()
    R = I15.copy()
    R[m.index["lower_arm_r"]] = rot.rot_axis_angle(np.array([1.0, 0, 0]), np.pi / 2)   # forearm forward
    R[m.index["hand_r"]] = R[m.index["lower_arm_r"]]
    p = m.pose(R)
    j = m.joints.index("elbow_r")
    assert np.isclose(p.joint_angle[j], np.pi / 2) and np.allclose(p.joint_axis[j], [1, 0, 0])
    i = m.index["lower_arm_r"]
    L = 0.146 * 1.75
    np.testing.assert_allclose(p.p_dist[i] - p.p_prox[i], [0, L, 0], atol=1e-12)
    assert np.allclose(np.delete(p.joint_angle, [j]), 0)


def test_joint_limits_flagged():
    m = BodyModel()
    R = I15.copy()
    R[m.index["shank_r"]] = rot.rot_axis_angle(np.array([1.0, 0, 0]), np.radians(30))   # knee hyperflexed forward
    R[m.index["foot_r"]] = R[m.index["shank_r"]]
    R[m.index["head"]] = rot.rot_z(np.radians(120))                                   # head turned 120 deg
    p = m.pose(R)
    assert p.joint_limit[m.joints.index("neck")]
    assert not p.joint_limit[m.joints.index("knee_r")]


def test_fk_matches_simulated_truth_for_every_motion():
    m = BodyModel()
    for name in ("walk", "wave", "random"):
        mot = make_motion(name, hold_s=0.5)
        R, P = mot.frames(np.array([1.0, 2.3, 4.7]))
        for k in range(3):
            p = m.pose(R[k])
            # relative to the pelvis, the positions are the simulator's
            np.testing.assert_allclose(p.p_prox - p.p_prox[0], P[k] - P[k, 0], atol=1e-12)
            # and joint rotations reproduce the child orientations
            for c, j in zip(m.joint_child, range(len(m.joints))):
                Rpc = rot.rot_axis_angle(p.joint_axis[j], p.joint_angle[j])
                np.testing.assert_allclose(R[k, m.joint_parent[j]] @ Rpc, R[k, c], atol=1e-9)


def test_arm_subset_and_paper_geometry():
    g = ArmWall.paper_geometry()
    m = BodyModel(["upper_trunk", "upper_arm_r", "lower_arm_r"], g)
    assert m.top == "upper_trunk" and m.joints == ["shoulder_r", "elbow_r"]
    mot = ArmWall(g, line="vertical", hold_s=1.0)
    t = np.array([3.0, 5.0])
    R, P = mot.frames(t)
    for k in range(2):
        sub = R[k][[SEGMENTS.index(s) for s in m.segments]]
        prox, dist = m.positions(sub)
        end = dist[m.index["lower_arm_r"]] - prox[m.index["upper_trunk"]]
        target = mot.target(t[k:k + 1])[0] - P[k, SEGMENTS.index("upper_trunk")]
        np.testing.assert_allclose(end, target, atol=1e-9)


def test_subset_must_be_connected():
    with pytest.raises(ValueError):
        BodyModel(["head", "foot_l"])


def test_stance_foot_anchor_moves_the_body():
    mot = make_motion("walk", hold_s=0.5)
    m = BodyModel(anchor="stance_foot")
    t = np.arange(0, 6, 0.01)
    R, _ = mot.frames(t)
    roots = np.array([m.pose(R[k]).p_prox[0] for k in range(len(t))])
    assert roots[-1, 1] - roots[0, 1] > 1.0     # it walked forward (north) more than a metre
    fixed = BodyModel()
    assert np.allclose(fixed.pose(R[-1]).p_prox[0], fixed.pose(R[0]).p_prox[0])


def test_npose_calibration_recovers_mounting_and_heading():
    mounts = random_mounts(3)                              # R_seg_sensor
    heading = np.radians(35)
    R_seg = np.repeat(rot.rot_z(heading)[None], 15, axis=0)
    R_ws = R_seg @ mounts
    rng = np.random.default_rng(0)
    win = np.repeat(R_ws[None], 50, axis=0) @ rot.rotvec_to_matrix(rng.normal(0, 1e-4, (50, 15, 3)))
    cal = calibrate_npose(list(SEGMENTS), win, rng.normal(0, 0.01, (50, 15, 3)))
    assert abs(cal.heading_rad - heading) < 1e-3
    # any later pose: the calibrated segment orientations are the true ones
    pose = rot.rotvec_to_matrix(rng.normal(0, 0.5, (15, 3)))
    np.testing.assert_allclose(cal.apply(pose @ mounts), pose, atol=2e-3)
    rel = cal.apply(R_ws)       # the calibration pose itself maps to the subject's heading everywhere
    np.testing.assert_allclose(rel, np.repeat(rot.rot_z(heading)[None], 15, 0), atol=1e-3)
    with pytest.raises(CalibrationError, match="moved"):
        calibrate_npose(list(SEGMENTS), win, np.full((50, 15, 3), 0.5))
    with pytest.raises(CalibrationError, match="reference"):
        calibrate_npose(list(SEGMENTS[1:]), win[:, 1:], np.zeros((50, 14, 3)))
    g = Geometry.from_height(1.8)
    assert g.offset["lower_trunk"][2] == pytest.approx(0.53 * 1.8)


def test_tpose_calibration():
    from isptrack.body import pose_orientations
    mounts = random_mounts(5)
    T = pose_orientations(list(SEGMENTS), "tpose")
    i = SEGMENTS.index("upper_arm_r")
    np.testing.assert_allclose(T[i] @ np.array([0, 0, -1.0]), [1, 0, 0], atol=1e-12)   # right arm out to the right
    R_ws = T @ mounts
    win = np.repeat(R_ws[None], 20, axis=0)
    cal = calibrate_npose(list(SEGMENTS), win, np.zeros((20, 15, 3)), pose="tpose")
    np.testing.assert_allclose(cal.R_sensor_seg, np.swapaxes(mounts, -1, -2), atol=1e-9)
    m = BodyModel()
    assert np.allclose(m.pose(cal.apply(R_ws)).joint_angle[m.joints.index("shoulder_r")], np.pi / 2)


def test_clamping_to_joint_limits():
    m = BodyModel(clamp=True)
    R = I15.copy()
    R[m.index["head"]] = rot.rot_z(np.radians(120))                      # neck twisted past 85 deg
    R[m.index["lower_arm_r"]] = rot.rot_axis_angle(np.array([1.0, 0, 0]), np.radians(170))   # elbow past 155
    R[m.index["hand_r"]] = R[m.index["lower_arm_r"]]
    p = m.pose(R)
    j = m.joints.index("neck")
    assert p.joint_limit[j] and np.isclose(np.degrees(p.joint_angle[j]), 85.0)
    e = m.joints.index("elbow_r")
    assert np.isclose(np.degrees(p.joint_angle[e]), 155.0)
    assert np.isclose(p.joint_angle[m.joints.index("wrist_r")], 0.0, atol=1e-9)   # the hand came along
    free = BodyModel().pose(R)
    assert np.isclose(np.degrees(free.joint_angle[j]), 120.0)
