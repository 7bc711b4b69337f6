"""Rotations: matrices, unit quaternions [w, x, y, z], axis-angle pairs, the paper's Euler angles.

Conventions (DESIGN.md): ``R_a_b`` maps vectors in frame b to frame a. Every function is batched over
leading axes: a (..., 3, 3) array of matrices, (..., 4) quaternions, (..., 3) vectors.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12
_EYE3 = np.eye(3)


_SKEW_IDX = np.array([1, 2, 3, 5, 6, 7])            # flat positions of the off-diagonal entries
_SKEW_SRC = np.array([2, 1, 2, 0, 1, 0])            # which component goes there
_SKEW_SGN = np.array([-1.0, 1.0, 1.0, -1.0, -1.0, 1.0])
_SKEW_L = np.zeros((3, 9))                              # v @ _SKEW_L = [v]x, flattened
_SKEW_L[_SKEW_SRC, _SKEW_IDX] = _SKEW_SGN


def skew(v: np.ndarray) -> np.ndarray:
    """Cross-product matrices [v]x, (..., 3) -> (..., 3, 3), so that skew(a) @ b == cross(a, b)."""
    v = np.asarray(v, dtype=float)
    return (v @ _SKEW_L).reshape(v.shape[:-1] + (3, 3))     # one small matmul: cheaper than scattering


def rot_axis_angle(axis: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """Rot(K, theta) of the paper's eq. (1): rotation by ``theta`` (rad) about unit ``axis`` (..., 3)."""
    k = np.asarray(axis, dtype=float)
    th = np.asarray(theta, dtype=float)[..., None, None]
    kk = k[..., :, None] * k[..., None, :]
    return np.cos(th) * np.eye(3) + (1.0 - np.cos(th)) * kk + np.sin(th) * skew(k)


def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle, rad) (..., 3) -> matrices (Rodrigues); exact at and near zero."""
    rv = np.asarray(rv, dtype=float)
    th = np.sqrt((rv * rv).sum(-1))
    ths = np.maximum(th, 1e-30)
    a = np.sin(th) / ths                                 # sin(th) / th, 1 at 0
    h = np.sin(0.5 * th) / ths
    b = 2.0 * h * h                                      # (1 - cos th) / th^2 without cancellation
    R = rv[..., :, None] * (b[..., None] * rv)[..., None, :]
    R += skew(a[..., None] * rv)
    R += np.cos(th)[..., None, None] * _EYE3
    return R


def chain(Rs: np.ndarray) -> np.ndarray:
    """The product R_K ... R_2 R_1 of a sequence of matrices (B, K, 3, 3) -> (B, 3, 3): the first applied first."""
    C = Rs[:, 0]
    for k in range(1, Rs.shape[1]):
        C = Rs[:, k] @ C
    return C


def _quat_shepperd(R: np.ndarray) -> np.ndarray:
    """Shepperd's method: the numerically best of four branches, chosen per matrix."""
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    tr = m00 + m11 + m22
    k = np.argmax(np.stack([tr, m00, m11, m22], axis=-1), axis=-1)
    s0 = np.sqrt(np.maximum(1.0 + tr, _EPS)) * 2
    q0 = np.stack([0.25 * s0, (R[..., 2, 1] - R[..., 1, 2]) / s0,
                   (R[..., 0, 2] - R[..., 2, 0]) / s0, (R[..., 1, 0] - R[..., 0, 1]) / s0], -1)
    s1 = np.sqrt(np.maximum(1.0 + m00 - m11 - m22, _EPS)) * 2
    q1 = np.stack([(R[..., 2, 1] - R[..., 1, 2]) / s1, 0.25 * s1,
                   (R[..., 0, 1] + R[..., 1, 0]) / s1, (R[..., 0, 2] + R[..., 2, 0]) / s1], -1)
    s2 = np.sqrt(np.maximum(1.0 - m00 + m11 - m22, _EPS)) * 2
    q2 = np.stack([(R[..., 0, 2] - R[..., 2, 0]) / s2, (R[..., 0, 1] + R[..., 1, 0]) / s2,
                   0.25 * s2, (R[..., 1, 2] + R[..., 2, 1]) / s2], -1)
    s3 = np.sqrt(np.maximum(1.0 - m00 - m11 + m22, _EPS)) * 2
    q3 = np.stack([(R[..., 1, 0] - R[..., 0, 1]) / s3, (R[..., 0, 2] + R[..., 2, 0]) / s3,
                   (R[..., 1, 2] + R[..., 2, 1]) / s3, 0.25 * s3], -1)
    return np.choose(k[..., None], [q0, q1, q2, q3])


def quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """Matrices (..., 3, 3) -> unit quaternions [w, x, y, z] with w >= 0.

    The trace branch serves every rotation below 120 degrees (|w| >= 0.5, no cancellation); the rest
    go through Shepperd's method, so the result is accurate everywhere, including near pi.
    """
    R = np.asarray(R, dtype=float)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    q = np.empty(R.shape[:-2] + (4,))
    s = np.sqrt(np.maximum(1.0 + tr, _EPS)) * 2
    q[..., 0] = 0.25 * s
    q[..., 1] = (R[..., 2, 1] - R[..., 1, 2]) / s
    q[..., 2] = (R[..., 0, 2] - R[..., 2, 0]) / s
    q[..., 3] = (R[..., 1, 0] - R[..., 0, 1]) / s
    bad = tr < 0.0
    if np.any(bad):
        q[bad] = _quat_shepperd(R[bad])
    q /= np.sqrt((q * q).sum(-1))[..., None]
    return np.where(q[..., :1] < 0, -q, q)


def matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """Unit quaternions [w, x, y, z] (..., 4) -> matrices (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


# the Hamilton product as a sign pattern over the 16 products a_i b_j: (a * b)_k = sum_ij a_i b_j _QMUL[4i+j, k]
_QMUL = np.zeros((16, 4))
for _i, _j, _k, _s in ((0, 0, 0, 1), (1, 1, 0, -1), (2, 2, 0, -1), (3, 3, 0, -1),
                       (0, 1, 1, 1), (1, 0, 1, 1), (2, 3, 1, 1), (3, 2, 1, -1),
                       (0, 2, 2, 1), (1, 3, 2, -1), (2, 0, 2, 1), (3, 1, 2, 1),
                       (0, 3, 3, 1), (1, 2, 3, 1), (2, 1, 3, -1), (3, 0, 3, 1)):
    _QMUL[4 * _i + _j, _k] = _s


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b of quaternions [w, x, y, z]; matrix_from_quat(a*b) == Ra @ Rb."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    outer = a[..., :, None] * b[..., None, :]                # (..., 4, 4): a_i b_j
    return outer.reshape(outer.shape[:-2] + (16,)) @ _QMUL


def quat_conj(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=float)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def axis_angle_from_quat(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Quaternions -> (unit axis (..., 3), theta (...,) in [0, pi]). Axis [0, 0, 1] where theta == 0."""
    q = np.asarray(q, dtype=float)
    q = np.where(q[..., :1] < 0, -q, q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    theta = 2.0 * np.arctan2(s, q[..., 0])
    zero = s < 1e-15
    axis = np.where(zero[..., None], np.array([0.0, 0.0, 1.0]), v / np.where(zero, 1.0, s)[..., None])
    return axis, theta


def axis_angle_from_matrix(R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`rot_axis_angle`: matrices -> (unit axis, theta in [0, pi]); stable at 0 and pi."""
    return axis_angle_from_quat(quat_from_matrix(R))


def quat_from_axis_angle(axis: np.ndarray, theta: np.ndarray) -> np.ndarray:
    axis = np.asarray(axis, dtype=float)
    half = 0.5 * np.asarray(theta, dtype=float)[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis], axis=-1)


def quat_from_rotvec(rv: np.ndarray) -> np.ndarray:
    rv = np.asarray(rv, dtype=float)
    th = np.linalg.norm(rv, axis=-1, keepdims=True)
    small = th < 1e-8
    k = np.where(small, 0.5 - th**2 / 48.0, np.sin(0.5 * th) / np.where(small, 1.0, th))
    return np.concatenate([np.cos(0.5 * th), k * rv], axis=-1)


def euler_from_matrix(R_s_w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The paper's eq. (5): (pitch alpha, roll gamma, heading psi), rad, of R_sensor_world.

    eq. (5) is the Z-Y-X (heading, pitch, roll) matrix; pitch is in [-pi/2, pi/2].
    """
    R = np.asarray(R_s_w, dtype=float)
    pitch = -np.arcsin(np.clip(R[..., 0, 2], -1.0, 1.0))
    roll = np.arctan2(R[..., 1, 2], R[..., 2, 2])
    heading = np.arctan2(R[..., 0, 1], R[..., 0, 0])
    return pitch, roll, heading


def matrix_from_euler(pitch, roll, heading) -> np.ndarray:
    """R_sensor_world of eq. (5) from (pitch, roll, heading), rad."""
    a, g, p = (np.asarray(x, dtype=float) for x in (pitch, roll, heading))
    ca, sa, cg, sg, cp, sp = np.cos(a), np.sin(a), np.cos(g), np.sin(g), np.cos(p), np.sin(p)
    return np.stack([
        np.stack([cp * ca, sp * ca, -sa], -1),
        np.stack([cp * sa * sg - sp * cg, sp * sa * sg + cp * cg, ca * sg], -1),
        np.stack([cp * sa * cg + sp * sg, sp * sa * cg - cp * sg, ca * cg], -1)], -2)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b over the last axis, as [a]x b (cheaper than np.cross for small batches)."""
    a, b = np.broadcast_arrays(np.asarray(a, dtype=float), np.asarray(b, dtype=float))
    return (skew(a) @ b[..., None])[..., 0]


def triad(g: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Orientation R_world_sensor (east-north-up) from gravity ``g`` (specific force at rest, points up)
    and magnetic field ``h`` measured in sensor axes, (..., 3) each.

    Up is exact (from g); the field only sets heading (its horizontal part). Where h is nearly parallel
    to g the heading is undetermined: a fixed, finite heading is returned instead of NaN.
    """
    g = np.asarray(g, dtype=float)
    h = np.asarray(h, dtype=float)
    gn2 = (g * g).sum(-1)[..., None]
    up = g / np.sqrt(np.maximum(gn2, _EPS))
    if gn2.min() <= _EPS:                                   # no g yet: level
        up = np.where(gn2 > _EPS, up, np.array([0.0, 0.0, 1.0]))
    east = cross(h, up)
    n2 = (east * east).sum(-1)[..., None]
    bad = n2 <= 1e-18 * np.maximum((h * h).sum(-1)[..., None], _EPS)
    if bad.any():  # field parallel to gravity (or none): heading undetermined, keep any horizontal axis
        alt = cross(np.where(np.abs(up[..., :1]) < 0.9, np.array([1.0, 0, 0]), np.array([0, 1.0, 0])), up)
        east = np.where(bad, alt, east)
        n2 = (east * east).sum(-1)[..., None]
    east = east / np.sqrt(np.maximum(n2, _EPS))
    out = np.empty(g.shape[:-1] + (3, 3))
    out[..., 0, :] = east
    out[..., 2, :] = up
    out[..., 1, :] = cross(up, east)
    return out  # rows: world axes in sensor coordinates


def wahba(a: np.ndarray, b: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """Least-squares rotation R minimising sum_k w_k |a_k - R b_k|^2 (Wahba's problem, SVD solution).

    ``a`` and ``b`` are (..., K, 3) sets of vectors; returns (..., 3, 3). Used for eqs. (3)-(4): the
    rotation between two segments from their gravity and magnetic vectors.
    """
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    if w is None:
        w = np.ones(a.shape[:-1])
    B = np.einsum("...k,...ki,...kj->...ij", w, a, b)
    U, _, Vt = np.linalg.svd(B)
    d = np.linalg.det(U) * np.linalg.det(Vt)
    D = np.ones(B.shape[:-2] + (3,))
    D[..., 2] = d
    return (U * D[..., None, :]) @ Vt


def relative_from_vectors(g_i, h_i, g_j, h_j) -> np.ndarray:
    """Rot(K_i^j, theta) of eqs. (3)-(4): the R with g_j = R g_i and h_j = R h_i, from the gravity and
    magnetic vectors of two frames (unit-normalised, equal weights), solved as Wahba's problem."""
    def unit(v):
        v = np.asarray(v, dtype=float)
        return v / np.linalg.norm(v, axis=-1, keepdims=True)
    a = np.stack([unit(g_j), unit(h_j)], axis=-2)
    b = np.stack([unit(g_i), unit(h_i)], axis=-2)
    return wahba(a, b)


def rot_z(psi) -> np.ndarray:
    """Rotation about the world's up axis by ``psi`` rad (counter-clockwise seen from above)."""
    psi = np.asarray(psi, dtype=float)
    c, s = np.cos(psi), np.sin(psi)
    z, o = np.zeros_like(psi), np.ones_like(psi)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


def swing_twist_z(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Split rotations about the local z axis: (swing angle in [0, pi], twist angle in (-pi, pi]), rad."""
    q = np.asarray(q, dtype=float)
    w, z = q[..., 0], q[..., 3]
    twist = 2.0 * np.arctan2(z, w)
    twist = (twist + np.pi) % (2 * np.pi) - np.pi
    swing = 2.0 * np.arccos(np.clip(np.sqrt(w * w + z * z), 0.0, 1.0))
    return swing, twist
