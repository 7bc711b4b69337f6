import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from isptrack import rotations as rot

vec = arrays(np.float64, 3, elements=st.floats(-1, 1))


def unit(v):
    n = np.linalg.norm(v)
    return v / n if n > 1e-3 else np.array([0.0, 0.0, 1.0])


@settings(max_examples=200, deadline=None)
@given(vec, st.floats(0, np.pi))
def test_axis_angle_round_trip(v, theta):
    k = unit(v)
    R = rot.rot_axis_angle(k, theta)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
    k2, th2 = rot.axis_angle_from_matrix(R)
    assert 0 <= th2 <= np.pi + 1e-12
    np.testing.assert_allclose(rot.rot_axis_angle(k2, th2), R, atol=1e-9)
    if 1e-6 < theta < np.pi - 1e-6:
        assert np.isclose(th2, theta, atol=1e-9) and np.allclose(k2, k, atol=1e-6)


@settings(max_examples=200, deadline=None)
@given(vec, vec)
def test_quaternion_composition(a, b):
    qa = rot.quat_from_rotvec(a * 3)
    qb = rot.quat_from_rotvec(b * 3)
    Ra, Rb = rot.matrix_from_quat(qa), rot.matrix_from_quat(qb)
    np.testing.assert_allclose(rot.matrix_from_quat(rot.quat_mul(qa, qb)), Ra @ Rb, atol=1e-12)
    np.testing.assert_allclose(rot.matrix_from_quat(rot.quat_from_matrix(Ra @ Rb)), Ra @ Rb, atol=1e-12)
    np.testing.assert_allclose(rot.rotvec_to_matrix(a * 3), Ra, atol=1e-12)


def test_eq1_matches_rodrigues_and_paper_form():
    k = unit(np.array([0.3, -0.5, 0.8]))
    th = 1.1
    kx, ky, kz = k
    v, c, s = 1 - np.cos(th), np.cos(th), np.sin(th)
    eq1 = np.array([[kx * kx * v + c, kx * ky * v - kz * s, kx * kz * v + ky * s],
                    [kx * ky * v + kz * s, ky * ky * v + c, ky * kz * v - kx * s],
                    [kx * kz * v - ky * s, ky * kz * v + kx * s, kz * kz * v + c]])
    np.testing.assert_allclose(rot.rot_axis_angle(k, th), eq1, atol=1e-15)


def test_near_zero_and_near_pi():
    for th in (0.0, 1e-12, 1e-7, np.pi - 1e-9, np.pi):
        k = unit(np.array([1.0, 2.0, -0.5]))
        R = rot.rot_axis_angle(k, th)
        k2, th2 = rot.axis_angle_from_matrix(R)
        assert np.isfinite(k2).all() and abs(np.linalg.norm(k2) - 1) < 1e-12
        np.testing.assert_allclose(rot.rot_axis_angle(k2, th2), R, atol=1e-9)
        assert abs(th2 - th) < 1e-6


def test_euler_eq5_round_trip():
    R = rot.matrix_from_euler(0.2, -0.4, 1.3)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    a, g, p = rot.euler_from_matrix(R)
    np.testing.assert_allclose([a, g, p], [0.2, -0.4, 1.3], atol=1e-12)


def test_triad_and_wahba():
    R_ws = rot.rotvec_to_matrix(np.array([0.4, -0.7, 1.9]))
    field = np.array([0.0, 50 * np.cos(np.radians(65)), -50 * np.sin(np.radians(65))])
    g_s = R_ws.T @ np.array([0, 0, 9.81])
    h_s = R_ws.T @ field
    np.testing.assert_allclose(rot.triad(g_s, h_s), R_ws, atol=1e-12)
    # degenerate: field parallel to gravity gives a finite rotation with the right up axis
    Rd = rot.triad(g_s, g_s * 3)
    assert np.isfinite(Rd).all() and np.allclose(Rd[2], g_s / 9.81)
    # eqs. (3)-(4): the relative rotation of two frames from their (g, H) pairs
    R2 = rot.rotvec_to_matrix(np.array([-1.0, 0.2, 0.5]))
    g2, h2 = R2.T @ np.array([0, 0, 9.81]), R2.T @ field
    R_12 = rot.relative_from_vectors(g_s, h_s, g2, h2)       # g2 = R g1
    np.testing.assert_allclose(R_12, R2.T @ R_ws, atol=1e-9)


def test_swing_twist():
    q = rot.quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), 0.7)
    sw, tw = rot.swing_twist_z(q)
    assert np.isclose(sw, 0) and np.isclose(tw, 0.7)
    q = rot.quat_from_axis_angle(np.array([1.0, 0.0, 0.0]), 1.2)
    sw, tw = rot.swing_twist_z(q)
    assert np.isclose(sw, 1.2) and np.isclose(tw, 0)
