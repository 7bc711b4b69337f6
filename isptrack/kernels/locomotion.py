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


@_jit
def _unit(x):
    return 0.0 if x < 0.0 else 1.0 if x > 1.0 else x


@_jit
def _nearest(floors, n, z):
    """``locomotion._nearest``: the first of floors[:n] closest to height z."""
    best = floors[0]
    for i in range(1, n):
        if abs(z - floors[i]) < abs(z - best):
            best = floors[i]
    return best


@_jit
def loco_update(R, p_prox, fi, pts, g, acc, dt, contacts, prm, root, vel, contact, conf, down_s, still_s, pin, floor,
                floors, hist, w, corr, sole_w, sc, vw):
    """``Locomotion._update``: one tick of contacts, floors and the root's travel, the state (the arrays of
    LocomotionState and its scalars sc, SC_*) updated in place. R (S, 3, 3), p_prox (S, 3), fi (2,) the feet's
    rows, pts (2, 3, 2) their heel and toe, g and acc (2,) each foot pack's largest gyro rate and
    accelerometer departure (NaN: no sample), dt s, ``contacts`` the mode (else fixed), prm the tunables
    (Locomotion._prm), floors with room for two more, vw (vel_ticks + 1, vel_ticks) the velocity's weights."""
    gyr_on, acc_on, gyr_off, acc_off, hold_on_s, height_max = prm[0], prm[1], prm[2], prm[3], prm[4], prm[5]
    blend_s, floor_snap, landing_snap, new_floor_s, new_floor_speed = prm[6], prm[7], prm[8], prm[9], prm[10]
    flight_max_s, glide_tau_s, release_s, vel_ticks = prm[11], prm[12], prm[13], int(prm[14])
    G = 9.80665
    e = np.empty((2, 3, 2))
    for j in range(2):
        f = fi[j]
        for r in range(3):
            for c in range(2):
                e[j, r, c] = (R[f, r, 0] * pts[j, 0, c] + R[f, r, 1] * pts[j, 1, c] + R[f, r, 2] * pts[j, 2, c]
                              + p_prox[f, r])
    was0, was1 = contact[0], contact[1]
    any_was = was0 or was1
    rx, ry, rz = root[0], root[1], root[2]
    if not any_was and contacts:
        rx, ry, rz = rx + vel[0] * dt, ry + vel[1] * dt, rz + vel[2] * dt - 0.5 * G * dt * dt
    n_floors = int(sc[0])
    h_max = height_max if any_was else max(height_max, landing_snap)
    sole = np.empty((2, 3))
    for j in range(2):
        for k in range(3):
            sole[j, k] = 0.5 * (e[j, k, 0] + e[j, k, 1])
    wl0 = w[0] if was0 and contacts else 0.0
    wl1 = w[1] if was1 and contacts else 0.0
    rw = np.empty(3)
    if wl0 + wl1 > 0.0:
        sw = wl0 + wl1
        for k in range(3):
            rw[k] = (wl0 * (pin[0, k] - sole[0, k]) + wl1 * (pin[1, k] - sole[1, k])) / sw
    else:
        rw[0], rw[1], rw[2] = rx, ry, rz
    speed = np.empty(2)
    for j in range(2):
        d0, d1, d2 = sole[j, 0] + rw[0], sole[j, 1] + rw[1], sole[j, 2] + rw[2]
        if sc[6 + j] != 0.0:
            a0, a1, a2 = d0 - sole_w[j, 0], d1 - sole_w[j, 1], d2 - sole_w[j, 2]
            speed[j] = math.sqrt(a0 * a0 + a1 * a1 + a2 * a2) / dt
        else:
            speed[j] = 9.0
        sole_w[j, 0], sole_w[j, 1], sole_w[j, 2] = d0, d1, d2
        sc[6 + j] = 1.0
    low = np.empty(2)
    z_low = np.empty(2)
    new = np.zeros(2, dtype=np.bool_)
    new_conf = np.zeros(2)
    for j in range(2):
        hz, tz = e[j, 2, 0], e[j, 2, 1]
        low[j] = min(hz, tz)
        gj, aj = g[j], acc[j]
        known = gj == gj and aj == aj
        moving = known and (gj > gyr_off or aj > acc_off)
        if known:
            still_s[j] = still_s[j] + dt if gj < gyr_on and aj < acc_on else 0.0
        zl = low[j] + rz
        z_low[j] = zl
        above = zl - _nearest(floors, n_floors, zl)
        was = was0 if j == 0 else was1
        if was:
            c = not moving
        else:
            c = still_s[j] > hold_on_s and (above < h_max or (still_s[j] >= new_floor_s
                                                              and speed[j] < new_floor_speed))
        if c:
            q = min(_unit((gyr_off - (gj if gj == gj else 9.0)) / (gyr_off - gyr_on)),
                    _unit((acc_off - (aj if aj == aj else 99.0)) / (acc_off - acc_on)))
            new_conf[j] = max(q * _unit(1.0 - above / (2 * height_max)), 0.05)
        new[j] = c
    snap = floor_snap if any_was else landing_snap
    for j in range(2):
        was = was0 if j == 0 else was1
        if new[j] and not was:
            fl = _nearest(floors, n_floors, z_low[j])
            if abs(z_low[j] - fl) > snap:
                fl = z_low[j]
                floors[n_floors] = fl
                n_floors += 1
            floor[j] = fl
            pin[j, 0], pin[j, 1], pin[j, 2] = sole[j, 0] + rx, sole[j, 1] + ry, fl + (sole[j, 2] - low[j])
            down_s[j] = 0.0
        down_s[j] = down_s[j] + dt if new[j] else 0.0
    sc[0] = n_floors
    corr_w = sc[4]
    if contacts and (new[0] or new[1]):
        w0 = new_conf[0] * min(1.0, max(0.05, down_s[0] / blend_s)) if new[0] else 0.0
        w1 = new_conf[1] * min(1.0, max(0.05, down_s[1] / blend_s)) if new[1] else 0.0
        sw = w0 + w1
        c0 = (w0 * (pin[0, 0] - sole[0, 0]) + w1 * (pin[1, 0] - sole[1, 0])) / sw
        c1 = (w0 * (pin[0, 1] - sole[0, 1]) + w1 * (pin[1, 1] - sole[1, 1])) / sw
        c2 = (w0 * (pin[0, 2] - sole[0, 2]) + w1 * (pin[1, 2] - sole[1, 2])) / sw
        rx, ry, rz = c0, c1, c2
        lifted = (was0 and not new[0] and w[0] > 0.0) or (was1 and not new[1] and w[1] > 0.0)
        if lifted and release_s > 0.0:
            so = w[0] + w[1]
            o0 = (w[0] * (pin[0, 0] - sole[0, 0]) + w[1] * (pin[1, 0] - sole[1, 0])) / so
            o1 = (w[0] * (pin[0, 1] - sole[0, 1]) + w[1] * (pin[1, 1] - sole[1, 1])) / so
            o2 = (w[0] * (pin[0, 2] - sole[0, 2]) + w[1] * (pin[1, 2] - sole[1, 2])) / so
            corr[0] = corr[0] * corr_w + o0 - rx
            corr[1] = corr[1] * corr_w + o1 - ry
            corr[2] = corr[2] * corr_w + o2 - rz
            corr_w = 1.0
        if corr_w > 0.0:
            corr_w = max(0.0, corr_w - dt / release_s)
            rx, ry, rz = rx + corr[0] * corr_w, ry + corr[1] * corr_w, rz + corr[2] * corr_w
        w[0], w[1] = w0, w1
        n = int(sc[1])
        if n >= vel_ticks:                      # the oldest position goes
            for i in range(1, n):
                for k in range(3):
                    hist[i - 1, k] = hist[i, k]
            n -= 1
        hist[n, 0], hist[n, 1], hist[n, 2] = rx, ry, rz
        n += 1
        sc[1] = n
        if n < 3:
            for k in range(3):
                vel[k] = (hist[n - 1, k] - hist[0, k]) / (dt * (n - 1)) if n > 1 else 0.0
        else:
            for k in range(3):
                v = 0.0
                for i in range(n):
                    v += vw[n, i] * hist[i, k]
                vel[k] = v
    elif contacts:
        w[0], w[1] = 0.0, 0.0
        corr_w = 0.0
        if any_was:
            sc[2] += 1.0
            sc[3] = 0.0
            rx, ry, rz = rx + vel[0] * dt, ry + vel[1] * dt, rz + vel[2] * dt - 0.5 * G * dt * dt
        sc[3] += dt
        vel[2] -= G * dt
        sc[1] = 0.0
        below = max(floor[0], floor[1]) - (min(low[0], low[1]) + rz)
        if below > 0:
            rz += below
            vel[2] = max(vel[2], 0.0)
        if sc[3] > flight_max_s:
            f = math.exp(-dt / glide_tau_s)
            vel[0], vel[1] = vel[0] * f, vel[1] * f
    sc[4] = corr_w
    root[0], root[1], root[2] = rx, ry, rz
    for j in range(2):
        contact[j] = new[j]
        conf[j] = new_conf[j]


@_jit
def com(R, p_prox, mass, c_seg, out):
    """``isptrack.locomotion.centre_of_mass`` of one pose: the centre of mass out (3,) m of segments with
    orientations R (S, 3, 3), proximal ends p_prox (S, 3), mass fractions mass (S,) and centres c_seg (S, 3)
    in their frames."""
    out[:] = 0.0
    for i in range(R.shape[0]):
        for r in range(3):
            c = p_prox[i, r] + R[i, r, 0] * c_seg[i, 0] + R[i, r, 1] * c_seg[i, 1] + R[i, r, 2] * c_seg[i, 2]
            out[r] += mass[i] * c
