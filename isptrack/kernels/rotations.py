"""Compiled twins of isptrack.rotations, per segment: Rodrigues, 3x3 products, TRIAD, Shepperd's quaternion."""

from __future__ import annotations

import math

from isptrack.kernels import _EPS, _jit


@_jit
def _rotvec(rx, ry, rz, out):
    """Rodrigues' formula into out (3, 3), as rotations.rotvec_to_matrix."""
    th = math.sqrt(rx * rx + ry * ry + rz * rz)
    ths = max(th, 1e-30)
    a = math.sin(th) / ths
    h = math.sin(0.5 * th) / ths
    b = 2.0 * h * h
    c = math.cos(th)
    out[0, 0] = b * rx * rx + c
    out[0, 1] = b * rx * ry - a * rz
    out[0, 2] = b * rx * rz + a * ry
    out[1, 0] = b * ry * rx + a * rz
    out[1, 1] = b * ry * ry + c
    out[1, 2] = b * ry * rz - a * rx
    out[2, 0] = b * rz * rx - a * ry
    out[2, 1] = b * rz * ry + a * rx
    out[2, 2] = b * rz * rz + c


@_jit
def _mul3(a, b, out):
    for r in range(3):
        for c in range(3):
            out[r, c] = a[r, 0] * b[0, c] + a[r, 1] * b[1, c] + a[r, 2] * b[2, c]


@_jit
def _triad(g0, g1, g2, h0, h1, h2, out):
    """rotations.triad for one pair of vectors into out (3, 3), edge cases included."""
    gn2 = g0 * g0 + g1 * g1 + g2 * g2
    if gn2 > _EPS:
        n = math.sqrt(gn2)
        u0, u1, u2 = g0 / n, g1 / n, g2 / n
    else:                                                  # no g yet: level
        u0, u1, u2 = 0.0, 0.0, 1.0
    e0 = h1 * u2 - h2 * u1
    e1 = h2 * u0 - h0 * u2
    e2 = h0 * u1 - h1 * u0
    n2 = e0 * e0 + e1 * e1 + e2 * e2
    if n2 <= 1e-18 * max(h0 * h0 + h1 * h1 + h2 * h2, _EPS):   # field along gravity: any horizontal axis
        if abs(u0) < 0.9:
            e0, e1, e2 = 0.0, -u2, u1                      # (1, 0, 0) x up
        else:
            e0, e1, e2 = u2, 0.0, -u0                      # (0, 1, 0) x up
        n2 = e0 * e0 + e1 * e1 + e2 * e2
    n = math.sqrt(max(n2, _EPS))
    e0, e1, e2 = e0 / n, e1 / n, e2 / n
    out[0, 0], out[0, 1], out[0, 2] = e0, e1, e2
    out[2, 0], out[2, 1], out[2, 2] = u0, u1, u2
    out[1, 0] = u1 * e2 - u2 * e1
    out[1, 1] = u2 * e0 - u0 * e2
    out[1, 2] = u0 * e1 - u1 * e0


@_jit
def _quat(R, q):
    """rotations.quat_from_matrix for one matrix into q (4,): trace branch, Shepperd's below zero trace."""
    m00, m11, m22 = R[0, 0], R[1, 1], R[2, 2]
    tr = m00 + m11 + m22
    k = 0
    if tr < 0.0:
        best = tr
        if m00 > best:
            k, best = 1, m00
        if m11 > best:
            k, best = 2, m11
        if m22 > best:
            k = 3
    if k == 0:
        s = math.sqrt(max(1.0 + tr, _EPS)) * 2
        q[0], q[1], q[2], q[3] = 0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s
    elif k == 1:
        s = math.sqrt(max(1.0 + m00 - m11 - m22, _EPS)) * 2
        q[0], q[1], q[2], q[3] = (R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s
    elif k == 2:
        s = math.sqrt(max(1.0 - m00 + m11 - m22, _EPS)) * 2
        q[0], q[1], q[2], q[3] = (R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s
    else:
        s = math.sqrt(max(1.0 - m00 - m11 + m22, _EPS)) * 2
        q[0], q[1], q[2], q[3] = (R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    sg = -1.0 if q[0] < 0 else 1.0
    for j in range(4):
        q[j] = sg * q[j] / n
