"""Compiled twin of isptrack.locomotion.Locomotion.lock, the foot lock: each standing foot put back on its
pin by its leg's two-bone IK (``_leg_ik``, ``_turn`` there), in the same arithmetic."""

from __future__ import annotations

import math

import numpy as np

from isptrack.kernels import _jit


@_jit
def _turn(ax, ay, az, bx, by, bz, out):
    """``locomotion._turn``: the least rotation taking direction a to direction b, into out (3, 3)."""
    na = math.sqrt(ax * ax + ay * ay + az * az)
    nb = math.sqrt(bx * bx + by * by + bz * bz)
    ax, ay, az = ax / na, ay / na, az / na
    bx, by, bz = bx / nb, by / nb, bz / nb
    kx, ky, kz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    s, c = math.sqrt(kx * kx + ky * ky + kz * kz), ax * bx + ay * by + az * bz
    if s < 1e-12:
        for r in range(3):
            for q in range(3):
                out[r, q] = 1.0 if r == q else 0.0
        return
    kx, ky, kz = kx / s, ky / s, kz / s
    t = 1.0 - c
    out[0, 0], out[0, 1], out[0, 2] = c + t * kx * kx, t * kx * ky - s * kz, t * kx * kz + s * ky
    out[1, 0], out[1, 1], out[1, 2] = t * kx * ky + s * kz, c + t * ky * ky, t * ky * kz - s * kx
    out[2, 0], out[2, 1], out[2, 2] = t * kx * kz - s * ky, t * ky * kz + s * kx, c + t * kz * kz


@_jit
def _leg_ik(H, K, A, e, shift, r_th, r_sh, short):
    """``locomotion._leg_ik``: hip H, knee K, ankle A (3,) moved by shift (3,), the ankle to move by e (3,):
    the thigh's and the shank's turns into r_th, r_sh (3, 3) and the part out of reach into short (3,).
    Returns 0 for a degenerate leg (nothing written), 1 when it reaches, 2 when short of its target."""
    hk0, hk1, hk2 = K[0] - H[0], K[1] - H[1], K[2] - H[2]
    ka0, ka1, ka2 = A[0] - K[0], A[1] - K[1], A[2] - K[2]
    ht0, ht1, ht2 = A[0] + e[0] - H[0] - shift[0], A[1] + e[1] - H[1] - shift[1], A[2] + e[2] - H[2] - shift[2]
    l1 = math.sqrt(hk0 * hk0 + hk1 * hk1 + hk2 * hk2)
    l2 = math.sqrt(ka0 * ka0 + ka1 * ka1 + ka2 * ka2)
    dt_ = math.sqrt(ht0 * ht0 + ht1 * ht1 + ht2 * ht2)
    if dt_ < 1e-9 or l1 < 1e-9 or l2 < 1e-9:
        return 0
    d = min(max(dt_, abs(l1 - l2) + 1e-6), l1 + l2 - 1e-6)
    u0, u1, u2 = ht0 / dt_, ht1 / dt_, ht2 / dt_
    uk = u0 * hk0 + u1 * hk1 + u2 * hk2
    v0, v1, v2 = hk0 - u0 * uk, hk1 - u1 * uk, hk2 - u2 * uk
    nv = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
    if nv < 1e-9:
        return 0
    ca = (l1 * l1 + d * d - l2 * l2) / (2.0 * l1 * d)
    sa = math.sqrt(max(0.0, 1.0 - ca * ca))
    k0, k1, k2 = l1 * (ca * u0 + sa * v0 / nv), l1 * (ca * u1 + sa * v1 / nv), l1 * (ca * u2 + sa * v2 / nv)
    _turn(hk0, hk1, hk2, k0, k1, k2, r_th)
    _turn(ka0, ka1, ka2, d * u0 - k0, d * u1 - k1, d * u2 - k2, r_sh)
    if dt_ > d + 1e-5:
        short[0], short[1], short[2] = (dt_ - d) * u0, (dt_ - d) * u1, (dt_ - d) * u2
        return 2
    return 1


@_jit
def foot_lock(R, p_prox, legs, sole, pin, contact, lock_e, lock_w, dt, lock_max, release_s, hip_m, out, shift):
    """``Locomotion.lock`` past its early exits: orientations R (S, 3, 3) and proximal ends p_prox (S, 3) in
    the world, legs (2, 3) the (thigh, shank, foot) rows, sole (2, 3) each sole's centre in its foot's frame,
    pin (2, 3), contact (2,) bool; the lock's state lock_e (2, 3) m and lock_w (2,), updated in place; dt s
    and the tunables lock_max_m, lock_release_s, lock_hip_m. Returns 1 with out (S, 3, 3) the turned
    orientations and shift (3,) the body's, or 0 where no foot needs it (out and shift then undefined)."""
    e = np.empty((2, 3))
    active = np.zeros(2, dtype=np.bool_)
    for j in range(2):
        ft = legs[j, 2]
        if contact[j]:
            for k in range(3):
                e[j, k] = pin[j, k] - (p_prox[ft, k] + R[ft, k, 0] * sole[j, 0] + R[ft, k, 1] * sole[j, 1]
                                       + R[ft, k, 2] * sole[j, 2])
            n = math.sqrt(e[j, 0] * e[j, 0] + e[j, 1] * e[j, 1] + e[j, 2] * e[j, 2])
            if n > lock_max:
                lock_w[j] = 0.0
                continue
            for k in range(3):
                lock_e[j, k] = e[j, k]
            lock_w[j] = 1.0
        elif lock_w[j] > 0.0:
            lock_w[j] = max(0.0, lock_w[j] - dt / max(release_s, 1e-9))
            for k in range(3):
                e[j, k] = lock_e[j, k] * lock_w[j]
            n = math.sqrt(e[j, 0] * e[j, 0] + e[j, 1] * e[j, 1] + e[j, 2] * e[j, 2])
        else:
            continue
        active[j] = n >= 1e-4
    if not (active[0] or active[1]):
        return 0
    turns = np.empty((2, 2, 3, 3))
    short = np.empty((2, 3))
    got = np.zeros(2, dtype=np.int64)
    for k in range(3):
        shift[k] = 0.0
    n_short = 0
    js = 0
    for j in range(2):
        if active[j]:
            got[j] = _leg_ik(p_prox[legs[j, 0]], p_prox[legs[j, 1]], p_prox[legs[j, 2]], e[j], shift, turns[j, 0],
                             turns[j, 1], short[j])
            if got[j] == 2:
                n_short += 1
                js = j
    if n_short == 1 and hip_m > 0.0:            # one straight leg: the hips go towards its pin
        s0, s1, s2 = short[js, 0], short[js, 1], short[js, 2]
        n = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
        if n > 1e-9:
            f = min(1.0, hip_m / n)
            shift[0], shift[1], shift[2] = s0 * f, s1 * f, s2 * f
        for j in range(2):
            if active[j]:
                got[j] = _leg_ik(p_prox[legs[j, 0]], p_prox[legs[j, 1]], p_prox[legs[j, 2]], e[j], shift,
                                 turns[j, 0], turns[j, 1], short[j])
    out[:, :, :] = R
    for j in range(2):
        if active[j] and got[j] > 0:
            for b in range(2):
                i = legs[j, b]
                T = turns[j, b]
                for r in range(3):
                    for c in range(3):
                        out[i, r, c] = T[r, 0] * R[i, 0, c] + T[r, 1] * R[i, 1, c] + T[r, 2] * R[i, 2, c]
    return 1
