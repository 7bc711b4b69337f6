"""Compiled twins of isptrack.fusion.zhu2004: the orientation at an instant (``Zhu2004.matrix``), the gyro
transitions (``transition``), the Kalman step of every [g; H] variant (``_step``) and the gathering of
several samples into one step (``update_many``)."""

from __future__ import annotations

import math

import numpy as np

from isptrack.kernels import _jit
from isptrack.kernels.rotations import _mul3, _quat, _rotvec, _triad
from isptrack.rows import ACC0, GYR0, MAG0


@_jit
def _orient_one(x, i, w0, w1, w2, d, pre, use_pre, P, M, out):
    """Segment i's R_world_sensor (3, 3) into ``out``: its state x[i] = [g; H; ...] carried by pre[i] (if
    ``use_pre``) and then by exp(-[w d]x), w the bias-free rate (rad/s), d s; P and M (3, 3) scratch."""
    _rotvec(-w0 * d, -w1 * d, -w2 * d, P)
    if use_pre:
        _mul3(P, pre[i], M)
    else:
        M[:, :] = P
    g0 = M[0, 0] * x[i, 0] + M[0, 1] * x[i, 1] + M[0, 2] * x[i, 2]
    g1 = M[1, 0] * x[i, 0] + M[1, 1] * x[i, 1] + M[1, 2] * x[i, 2]
    g2 = M[2, 0] * x[i, 0] + M[2, 1] * x[i, 1] + M[2, 2] * x[i, 2]
    h0 = M[0, 0] * x[i, 3] + M[0, 1] * x[i, 4] + M[0, 2] * x[i, 5]
    h1 = M[1, 0] * x[i, 3] + M[1, 1] * x[i, 4] + M[1, 2] * x[i, 5]
    h2 = M[2, 0] * x[i, 3] + M[2, 1] * x[i, 4] + M[2, 2] * x[i, 5]
    _triad(g0, g1, g2, h0, h1, h2, out)


@_jit
def zhu_orientation(x, w, ahead, pre, use_pre, out):
    """R_world_sensor (B, 3, 3) into ``out`` from the state x (B, >=6) = [g; H; ...] carried by the
    transition ``pre`` (B, 3, 3, if ``use_pre``) and then by exp(-[w ahead]x), w (B, 3) the bias-free rate
    (rad/s), ahead (B,) s."""
    P = np.empty((3, 3))
    M = np.empty((3, 3))
    for i in range(x.shape[0]):
        _orient_one(x, i, w[i, 0], w[i, 1], w[i, 2], ahead[i], pre, use_pre, P, M, out[i])


@_jit
def zhu_tick_orientation(x, gyr, last_ns, t_ns, timeout_ns, init, pre, use_pre, R_ss, last_R, valid, R_ws, R_seg,
                         win_R):
    """The orientations of ``Tracker.tick`` at host instant t_ns in one call: segment i is valid when it
    has a sample (last_ns[i] >= 0, its newest sample's instant), no older than timeout_ns, and its filter
    runs (init (B,) bool); R_ws[i] is then its filter's orientation (state x (B, ns), as
    :func:`zhu_orientation` after ``pre``) propagated to t_ns with its newest gyro gyr[i] (B, 3) less the
    bias states (if ns is 9), R_seg[i] = R_ws[i] R_ss[i] (the mount calibration's R_sensor_seg) and
    win_R[i] = R_ws[i]; an invalid segment's R_ws[i] is its orientation now, R_seg[i] = last_R[i] and
    win_R[i] NaN. Writes valid (B,) bool, R_ws, R_seg and win_R (B, 3, 3)."""
    P = np.empty((3, 3))
    M = np.empty((3, 3))
    ns = x.shape[1]
    for i in range(x.shape[0]):
        have = last_ns[i] >= 0
        age = t_ns - last_ns[i] if have else np.iinfo(np.int64).max
        v = have and age <= timeout_ns and init[i]
        valid[i] = v
        d = age * 1e-9 if v else 0.0
        w0, w1, w2 = gyr[i, 0], gyr[i, 1], gyr[i, 2]
        if ns == 9:
            w0, w1, w2 = w0 - x[i, 6], w1 - x[i, 7], w2 - x[i, 8]
        _orient_one(x, i, w0, w1, w2, d, pre, use_pre, P, M, R_ws[i])
        for r in range(3):
            for c in range(3):
                if v:
                    R_seg[i, r, c] = R_ws[i, r, 0] * R_ss[i, 0, c] + R_ws[i, r, 1] * R_ss[i, 1, c] + \
                        R_ws[i, r, 2] * R_ss[i, 2, c]
                    win_R[i, r, c] = R_ws[i, r, c]
                else:
                    R_seg[i, r, c] = last_R[i, r, c]
                    win_R[i, r, c] = np.nan


@_jit
def chain_transitions(w, dt, counts, out):
    """out[i] (B, 3, 3) = Phi_n ... Phi_1 with Phi_k = exp(-[w_k dt_k]x) over segment i's first counts[i]
    samples: w (B, K, 3) bias-free rates (rad/s), dt (B, K) s."""
    P = np.empty((3, 3))
    T = np.empty((3, 3))
    for i in range(w.shape[0]):
        C = out[i]
        C[:, :] = 0.0
        C[0, 0] = C[1, 1] = C[2, 2] = 1.0
        for k in range(counts[i]):
            d = dt[i, k]
            _rotvec(-w[i, k, 0] * d, -w[i, k, 1] * d, -w[i, k, 2] * d, P)
            _mul3(P, C, T)
            C[:, :] = T




@_jit
def _chol(A, n, L):
    """Cholesky factor L (lower) of the SPD leading n x n block of A."""
    for i in range(n):
        for j in range(i + 1):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            if i == j:
                L[i, i] = math.sqrt(max(s, 1e-300))
            else:
                L[i, j] = s / L[j, j]


@_jit
def _chol_solve(L, n, b):
    """Solve (L L^T) x = b in place (b (n,))."""
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * b[k]
        b[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = b[i]
        for k in range(i + 1, n):
            s -= L[k, i] * b[k]
        b[i] = s / L[i, i]


@_jit
def _predict_cov(F, P, n, T, out):
    """out = F P F^T for the transition's structure, P symmetric: F is [[Phi, 0, A_g], [0, Phi, A_H],
    [0, 0, I]] (n = 9; n = 6 without the bias column), so each row of F has 3 or 6 terms and the bias rows
    are the identity's; the result is symmetric, its upper triangle computed and mirrored. T is scratch
    (n, n). A third of a dense product's arithmetic."""
    for r in range(n):
        if r >= 6:
            for c in range(n):
                T[r, c] = P[r, c]
            continue
        b = 3 * (r // 3)
        for c in range(n):
            s = F[r, b] * P[b, c] + F[r, b + 1] * P[b + 1, c] + F[r, b + 2] * P[b + 2, c]
            if n == 9:
                s += F[r, 6] * P[6, c] + F[r, 7] * P[7, c] + F[r, 8] * P[8, c]
            T[r, c] = s
    for c in range(n):
        if c >= 6:
            for r in range(c + 1):
                out[r, c] = T[r, c]
                out[c, r] = T[r, c]
            continue
        b = 3 * (c // 3)
        for r in range(c + 1):
            s = T[r, b] * F[c, b] + T[r, b + 1] * F[c, b + 1] + T[r, b + 2] * F[c, b + 2]
            if n == 9:
                s += T[r, 6] * F[c, 6] + T[r, 7] * F[c, 7] + T[r, 8] * F[c, 8]
            out[r, c] = s
            out[c, r] = s


@_jit
def _joseph(K, P, r2, n, T, out):
    """out = (I - K H) P (I - K H)^T + K R K^T with H = [I_6 0] and R = diag(r2), P symmetric: the first
    six columns of K H are K's, and the result is symmetric (its upper triangle computed and mirrored).
    T is scratch (n, n)."""
    for r in range(n):
        for c in range(n):
            s = P[r, c]
            for k in range(6):
                s -= K[r, k] * P[k, c]
            T[r, c] = s
    for r in range(n):
        for c in range(r, n):
            s = T[r, c]
            for k in range(6):
                s += K[c, k] * (K[r, k] * r2[k] - T[r, k])
            out[r, c] = s
            out[c, r] = s


@_jit
def _zhu_gather(gyr, acc, mag, dt, counts, bias, last_gyr, c, C, T, z, gm, last, nz, M):
    """Zhu2004.update_many's gathering of up to K samples per segment (B, K, 3 arrays; dt (B, K)): the
    product of their transitions C (B, 3, 3), the interval T (B,), the measurements rotated into the last
    sample's frame and averaged z (B, 6), the mean gyro gm (B, 3), the newest gyro ``last`` (B, 3), the
    count nz (B,) and the mean lever matrix M (B, 3, 3); ``c`` is gyr_prev_weight."""
    B = gyr.shape[0]
    P = np.empty((3, 3))
    Tm = np.empty((3, 3))
    w = np.empty(3)
    zs = np.empty(6)
    zt = np.empty(6)
    for i in range(B):
        n = counts[i]
        Ci = C[i]
        Ci[:, :] = 0.0
        Ci[0, 0] = Ci[1, 1] = Ci[2, 2] = 1.0
        zs[:] = 0.0
        Mi = M[i]
        Mi[:, :] = 0.0
        ww = 0.0
        tot = 0.0
        for j in range(3):
            gm[i, j] = 0.0
        for k in range(n):
            for j in range(3):
                prev = last_gyr[i, j] if k == 0 else gyr[i, k - 1, j]
                w[j] = gyr[i, k, j] - bias[i, j] if c == 0.0 else (1.0 - c) * gyr[i, k, j] + c * prev - bias[i, j]
            d = dt[i, k]
            tot += d
            _rotvec(-w[0] * d, -w[1] * d, -w[2] * d, P)
            _mul3(P, Ci, Tm)
            Ci[:, :] = Tm
            for v in range(2):                      # the measurements so far, carried into this sample's frame
                for r in range(3):
                    zt[3 * v + r] = P[r, 0] * zs[3 * v] + P[r, 1] * zs[3 * v + 1] + P[r, 2] * zs[3 * v + 2]
            for r in range(3):
                zs[r] = zt[r] + acc[i, k, r]
                zs[3 + r] = zt[3 + r] + mag[i, k, r]
                gm[i, r] += gyr[i, k, r]
            for r in range(3):
                for s in range(3):
                    Mi[r, s] += w[r] * w[s]
            ww += w[0] * w[0] + w[1] * w[1] + w[2] * w[2]
        nn = float(max(n, 1))
        nz[i] = nn
        T[i] = max(tot, 1e-6)
        for r in range(3):
            last[i, r] = gyr[i, n - 1, r] if n > 0 else last_gyr[i, r]
        for r in range(6):
            z[i, r] = zs[r] / nn
        for r in range(3):
            gm[i, r] /= nn
        wd0 = (last[i, 0] - last_gyr[i, 0]) / T[i]
        wd1 = (last[i, 1] - last_gyr[i, 1]) / T[i]
        wd2 = (last[i, 2] - last_gyr[i, 2]) / T[i]
        for r in range(3):
            for s in range(3):
                Mi[r, s] /= nn
            Mi[r, r] -= ww / nn
        Mi[0, 1] -= wd2                                 # + [w_dot]x
        Mi[0, 2] += wd1
        Mi[1, 0] += wd2
        Mi[1, 2] -= wd0
        Mi[2, 0] -= wd1
        Mi[2, 1] += wd0


@_jit
def zhu_gather(gyr, acc, mag, dt, counts, bias, last_gyr, c, C, T, z, gm, last, nz, M):
    """:func:`_zhu_gather`, the entry the library calls (the kernels here call ``_zhu_gather``, so that their
    calls add no signature to it: the ahead-of-time build exports one per kernel)."""
    return _zhu_gather(gyr, acc, mag, dt, counts, bias, last_gyr, c, C, T, z, gm, last, nz, M)


@_jit
def _scratch(ns):
    """The step's working arrays for a state of ns entries (allocated once per call, or once per batch)."""
    F = np.zeros((ns, ns))
    FP = np.empty((ns, ns))
    FPF = np.empty((ns, ns))
    Pp = np.empty((ns, ns))
    Kg = np.empty((ns, 6))
    Pn = np.empty((ns, ns))
    Tn = np.empty((ns, ns))
    L = np.empty((6, 6))
    col = np.empty(6)
    xp = np.empty(ns)
    nu = np.empty(6)
    r2 = np.empty(6)
    a = np.empty(3)
    u = np.empty(3)
    sk = np.empty((3, 3))
    ph = np.empty((3, 3))
    MtM = np.empty((3, 3))
    rhs = np.empty(3)
    return F, FP, FPF, Pp, Kg, Pn, Tn, L, col, xp, nu, r2, a, u, sk, ph, MtM, rhs


@_jit
def zhu_update(rows, dt, counts, run, c, use_M, prm, ridge, eye3b,
               x, P, acc_lpf, acc_lpf_rate, lever, lever_A, lever_b, rest_gyr, rest_acc, rest_time,
               field_norm, field_dip, r_acc, r_mag, lam, flags, last_gyr, initialised):
    """Zhu2004.update_many from the tracker's rows (B, K, WIDTH, isptrack.rows) in one call: the gathering
    (:func:`zhu_gather`, the gyro bias from x when it has bias states, last_gyr moved on to each segment's
    newest sample) and the Kalman step (:func:`zhu_step`, eye3b (B, 3, 3) standing for M without the
    lever), where ``run``; dt (B, K), counts (B,) int64, c the filter's gyr_prev_weight, the rest as
    zhu_step."""
    B = rows.shape[0]
    C, M = np.empty((B, 3, 3)), np.empty((B, 3, 3))
    T, nz = np.empty(B), np.empty(B)
    z, gm, last = np.empty((B, 6)), np.empty((B, 3)), np.empty((B, 3))
    bias = np.zeros((B, 3))
    if x.shape[1] == 9:
        bias[:, :] = x[:, 6:9]
    _zhu_gather(rows[:, :, GYR0:GYR0 + 3], rows[:, :, ACC0:ACC0 + 3], rows[:, :, MAG0:MAG0 + 3], dt, counts, bias,
               last_gyr, c, C, T, z, gm, last, nz, M)
    last_gyr[:, :] = last
    za, zm = np.empty((B, 3)), np.empty((B, 3))
    za[:, :] = z[:, :3]
    zm[:, :] = z[:, 3:]
    Mk = M if use_M else eye3b
    F, FP, FPF, Pp, Kg, Pn, Tn, L, col, xp, nu, r2, a, u, sk, ph, MtM, rhs = _scratch(x.shape[1])
    _step(C, T, za, zm, run, nz, gm, Mk, use_M, prm, ridge, x, P, acc_lpf, acc_lpf_rate, lever,
          lever_A, lever_b, rest_gyr, rest_acc, rest_time, field_norm, field_dip, r_acc, r_mag, lam, flags, F, FP,
          FPF, Pp, Kg, Pn, Tn, L, col, xp, nu, r2, a, u, sk, ph, MtM, rhs)


@_jit
def zhu_step(Phi, dt, acc, mag, run, navg, gyr, M, use_M, prm, ridge,
             x, P, acc_lpf, acc_lpf_rate, lever, lever_A, lever_b, rest_gyr, rest_acc, rest_time,
             field_norm, field_dip, r_acc, r_mag, lam, flags, last_gyr, initialised):
    """Zhu2004._step for every segment where ``run``, the state arrays updated in place: predict over dt
    (B,) with the transitions Phi (B, 3, 3), then update with the measurement (acc, mag) averaged over navg
    samples; M (B, 3, 3) maps the lever arm to its acceleration (if ``use_M``); ``prm`` the filter's
    coefficients (``Zhu2004Coefficients``, read by name), ridge (3, 3) the lever fit's regularisation. The
    arguments from ``x`` on are the fields of ``Zhu2004State`` in their order (``last_gyr`` and
    ``initialised`` are not touched here)."""
    F, FP, FPF, Pp, Kg, Pn, Tn, L, col, xp, nu, r2, a, u, sk, ph, MtM, rhs = _scratch(x.shape[1])
    _step(Phi, dt, acc, mag, run, navg, gyr, M, use_M, prm, ridge, x, P, acc_lpf, acc_lpf_rate, lever, lever_A,
          lever_b, rest_gyr, rest_acc, rest_time, field_norm, field_dip, r_acc, r_mag, lam, flags, F, FP, FPF,
          Pp, Kg, Pn, Tn, L, col, xp, nu, r2, a, u, sk, ph, MtM, rhs)


@_jit
def _step(Phi, dt, acc, mag, run, navg, gyr, M, use_M, prm, ridge, x, P, acc_lpf, acc_lpf_rate, lever, lever_A,
          lever_b, rest_gyr, rest_acc, rest_time, field_norm, field_dip, r_acc, r_mag, lam, flags, F, FP, FPF,
          Pp, Kg, Pn, Tn, L, col, xp, nu, r2, a, u, sk, ph, MtM, rhs):
    """The step itself, on the working arrays of :func:`_scratch` (which it leaves as it needs them)."""
    B, ns = x.shape
    s2, bias2 = prm.gyr2, prm.bias2
    for i in range(B):
        if not run[i]:
            continue
        d = dt[i]
        ph[:, :] = Phi[i]
        # --- predict: x <- Phi x (both halves), P <- F P F^T + Q
        for h in range(2):
            for r in range(3):
                xp[3 * h + r] = ph[r, 0] * x[i, 3 * h] + ph[r, 1] * x[i, 3 * h + 1] + ph[r, 2] * x[i, 3 * h + 2]
        for r in range(6, ns):
            xp[r] = x[i, r]
        F[:, :] = 0.0
        for r in range(3):
            for c in range(3):
                F[r, c] = ph[r, c]
                F[3 + r, 3 + c] = ph[r, c]
        if ns == 9:
            for r in range(3):
                F[6 + r, 6 + r] = 1.0
            for h in range(2):                       # -dt Phi [X_h]x, X the state before the prediction
                v0, v1, v2 = x[i, 3 * h], x[i, 3 * h + 1], x[i, 3 * h + 2]
                sk[0, 0], sk[0, 1], sk[0, 2] = 0.0, -v2, v1
                sk[1, 0], sk[1, 1], sk[1, 2] = v2, 0.0, -v0
                sk[2, 0], sk[2, 1], sk[2, 2] = -v1, v0, 0.0
                for r in range(3):
                    for c in range(3):
                        F[3 * h + r, 6 + c] = -d * (ph[r, 0] * sk[0, c] + ph[r, 1] * sk[1, c] + ph[r, 2] * sk[2, c])
        Pi = P[i]
        _predict_cov(F, Pi, ns, FP, FPF)
        # Q = s^2 dt V V^T, V = [[g]x; [H]x]: blocks (a.b) I - b a^T of the predicted vectors
        Pp[:, :] = 0.0
        for k in range(2):
            for l in range(2):
                dot = xp[3 * k] * xp[3 * l] + xp[3 * k + 1] * xp[3 * l + 1] + xp[3 * k + 2] * xp[3 * l + 2]
                for r in range(3):
                    for c in range(3):
                        q = (dot if r == c else 0.0) - xp[3 * l + r] * xp[3 * k + c]
                        Pp[3 * k + r, 3 * l + c] = q * s2 * d
        if ns == 9:
            for r in range(6, 9):
                Pp[r, r] += bias2 * d
        a_base = math.sqrt(prm.acc_w2 / d + prm.acc_m2 / navg[i])
        m_base = math.sqrt(prm.mag_w2 / d)
        for r in range(3):
            a[r] = acc[i, r]
        if use_M:
            # the lever arm: ridge regression with forgetting, then its acceleration removed
            al = min(1.0, d / prm.lever_tau_s)
            Mi = M[i]
            for r in range(3):
                for c in range(3):
                    MtM[r, c] = Mi[0, r] * Mi[0, c] + Mi[1, r] * Mi[1, c] + Mi[2, r] * Mi[2, c]
            for r in range(3):
                rhs[r] = Mi[0, r] * (a[0] - xp[0]) + Mi[1, r] * (a[1] - xp[1]) + Mi[2, r] * (a[2] - xp[2])
            for r in range(3):
                for c in range(3):
                    lever_A[i, r, c] += al * (MtM[r, c] + ridge[r, c] - lever_A[i, r, c])
                lever_b[i, r] += al * (rhs[r] - lever_b[i, r])
            _chol(lever_A[i], 3, L)
            for r in range(3):
                rhs[r] = lever_b[i, r]
            _chol_solve(L, 3, rhs)
            for r in range(3):
                lever[i, r] = rhs[r]
            for r in range(3):
                a[r] -= Mi[r, 0] * rhs[0] + Mi[r, 1] * rhs[1] + Mi[r, 2] * rhs[2]
        if prm.lpf:
            # second-order low-pass in the gyro-stabilised frame, semi-implicit Euler
            k2, k1 = prm.lpf_k2, prm.lpf_k1
            for r in range(3):
                s0 = ph[r, 0] * acc_lpf[i, 0] + ph[r, 1] * acc_lpf[i, 1] + ph[r, 2] * acc_lpf[i, 2]
                s1 = ph[r, 0] * acc_lpf_rate[i, 0] + ph[r, 1] * acc_lpf_rate[i, 1] + ph[r, 2] * acc_lpf_rate[i, 2]
                col[r] = s0
                col[3 + r] = s1
            for r in range(3):
                v = col[3 + r] + d * (k2 * (a[r] - col[r]) - k1 * col[3 + r])
                acc_lpf_rate[i, r] = v
                acc_lpf[i, r] = col[r] + d * v
                a[r] = acc_lpf[i, r]
        if prm.rest_bias:
            ar = min(1.0, d / 0.5)
            dg2 = 0.0
            da2 = 0.0
            for r in range(3):
                rest_gyr[i, r] += ar * (gyr[i, r] - rest_gyr[i, r])
                rest_acc[i, r] += ar * (a[r] - rest_acc[i, r])
                dg2 += (gyr[i, r] - rest_gyr[i, r]) ** 2
                da2 += (a[r] - rest_acc[i, r]) ** 2
            still = dg2 < prm.rest_gyr2 and da2 < prm.rest_acc2
            rest_time[i] = rest_time[i] + d if still else 0.0
        for r in range(3):
            nu[r] = a[r] - xp[r]
            nu[3 + r] = mag[i, r] - xp[3 + r]
        heading = prm.mag_heading_only
        if heading:
            gn = max(math.sqrt(xp[0] * xp[0] + xp[1] * xp[1] + xp[2] * xp[2]), 1e-9)
            for r in range(3):
                u[r] = xp[r] / gn
            p_ = nu[3] * u[0] + nu[4] * u[1] + nu[5] * u[2]
            for r in range(3):
                nu[3 + r] -= p_ * u[r]
        fl = 0
        if prm.adaptive:
            a_dev = math.sqrt((a[0] - xp[0]) ** 2 + (a[1] - xp[1]) ** 2 + (a[2] - xp[2]) ** 2)
            ref = math.sqrt(0.01 / d)
            a_std = math.sqrt(a_base ** 2 + (prm.acc_reject_gain * a_dev * ref) ** 2)
            hn = math.sqrt(mag[i, 0] ** 2 + mag[i, 1] ** 2 + mag[i, 2] ** 2)
            gn2 = math.sqrt(xp[0] ** 2 + xp[1] ** 2 + xp[2] ** 2)
            sd = -(xp[0] * mag[i, 0] + xp[1] * mag[i, 1] + xp[2] * mag[i, 2]) / (gn2 * hn + 1e-12)
            dip = math.degrees(math.asin(min(1.0, max(-1.0, sd))))
            n_dev = abs(hn - field_norm[i])
            d_dev = abs(dip - field_dip[i])
            m_std = math.sqrt(m_base ** 2 + ((prm.mag_reject_gain * n_dev) ** 2
                                             + (prm.mag_dip_reject_gain * d_dev) ** 2)
                              * ref ** 2)
            mag_bad = m_std > prm.flag_ratio * m_base
            raw2 = (acc[i, 0] - xp[0]) ** 2 + (acc[i, 1] - xp[1]) ** 2 + (acc[i, 2] - xp[2]) ** 2
            acc_bad = a_std > prm.flag_ratio * a_base and raw2 > prm.acc_flag2
            fl = (1 if acc_bad else 0) + (2 if mag_bad else 0)
            if not mag_bad and a_dev < 0.5:
                kf = min(1.0, d / prm.field_learn_s)
                field_norm[i] += kf * (hn - field_norm[i])
                field_dip[i] += kf * (dip - field_dip[i])
        else:
            a_std, m_std = a_base, m_base
        for r in range(3):
            r2[r] = a_std * a_std
            r2[3 + r] = m_std * m_std
        lm = 1.0
        if prm.fading:
            num = 0.0
            den = 0.0
            for r in range(6):
                num += nu[r] * nu[r] - r2[r]
                den += FPF[r, r] + Pp[r, r]
            lm = min(max(num / max(den, 1e-12), 1.0), prm.fading_max)
            if lm > 1.0 + 1e-9:
                fl |= 4
        for r in range(ns):
            for c in range(ns):
                Pp[r, c] += FPF[r, c] * lm
        # --- update with the identity measurement of [g; H]: K = P H^T (P_66 + R)^-1
        for r in range(6):
            for c in range(6):
                L[r, c] = 0.0
        for r in range(6):
            for c in range(6):
                FP[r, c] = Pp[r, c] + (r2[r] if r == c else 0.0)
        _chol(FP, 6, L)
        for r in range(ns):
            for c in range(6):
                col[c] = Pp[r, c]
            _chol_solve(L, 6, col)
            for c in range(6):
                Kg[r, c] = col[c]
        if heading:
            for r in range(3):
                for c in range(3, 6):
                    Kg[r, c] = 0.0
            if ns == 9:
                for c in range(3, 6):
                    p_ = u[0] * Kg[6, c] + u[1] * Kg[7, c] + u[2] * Kg[8, c]
                    for r in range(3):
                        Kg[6 + r, c] = u[r] * p_
        for r in range(ns):
            s = xp[r]
            for c in range(6):
                s += Kg[r, c] * nu[c]
            xp[r] = s
        if heading:
            # Joseph form: (I - K H) P (I - K H)^T + K R K^T
            _joseph(Kg, Pp, r2, ns, Tn, Pn)
        else:
            for r in range(ns):
                for c in range(ns):
                    s = Pp[r, c]
                    for k in range(6):
                        s -= Kg[r, k] * Pp[k, c]
                    Pn[r, c] = s
        for r in range(ns):
            x[i, r] = xp[r]
            for c in range(ns):
                Pi[r, c] = Pn[r, c]
        r_acc[i], r_mag[i], lam[i], flags[i] = a_std, m_std, lm, fl
    if prm.rest_bias and ns == 9:
        # at rest the mean gyro is the bias: a direct measurement of the bias states (every segment once one
        # rests, the others with a variance of 1e12, as the reference does)
        anyrest = False
        for i in range(B):
            if rest_time[i] > prm.rest_s:
                anyrest = True
        if anyrest:
            Kb = np.empty((ns, 3))
            Sb = np.empty((3, 3))
            nb = np.empty(3)
            for i in range(B):
                if not run[i]:
                    continue
                Pi = P[i]
                rest = rest_time[i] > prm.rest_s
                var = prm.rest_bias_var if rest else 1e12
                for r in range(3):
                    for c in range(3):
                        Sb[r, c] = Pi[6 + r, 6 + c] + (var if r == c else 0.0)
                _chol(Sb, 3, L)
                for r in range(ns):
                    for c in range(3):
                        rhs[c] = Pi[r, 6 + c]
                    _chol_solve(L, 3, rhs)
                    for c in range(3):
                        Kb[r, c] = rhs[c]
                for r in range(3):
                    nb[r] = rest_gyr[i, r] - x[i, 6 + r] if rest else 0.0
                for r in range(ns):
                    x[i, r] += Kb[r, 0] * nb[0] + Kb[r, 1] * nb[1] + Kb[r, 2] * nb[2]
                for r in range(ns):
                    for c in range(ns):
                        Tn[r, c] = Pi[r, c] - (Kb[r, 0] * Pi[6, c] + Kb[r, 1] * Pi[7, c] + Kb[r, 2] * Pi[8, c])
                Pi[:, :] = Tn
    for i in range(B):
        if run[i]:
            Pi = P[i]
            for r in range(ns):
                for c in range(r + 1, ns):
                    m = 0.5 * (Pi[r, c] + Pi[c, r])
                    Pi[r, c] = m
                    Pi[c, r] = m


@_jit
def zhu_batch(gyr, acc, mag, dt, use_M, prm, ridge, eye3, x, P, acc_lpf, acc_lpf_rate, lever, lever_A, lever_b,
              rest_gyr, rest_acc, rest_time, field_norm, field_dip, r_acc, r_mag, lam, flags, last_gyr,
              initialised, out_q, out_flags):
    """Zhu2004.update sample after sample over whole recordings, in one call: gyr, acc, mag (N, B, 3), dt
    (N, B) s, every lane initialised and running at every sample; the orientation after each sample as
    quaternions sensor -> world into out_q (N, B, 4) and the flags into out_flags (N, B). The state
    arguments are ``Zhu2004State``'s fields, updated in place (the batch API, fusion.estimate)."""
    N, B = gyr.shape[0], gyr.shape[1]
    C = np.empty((B, 3, 3))
    T = np.empty(B)
    z = np.empty((B, 6))
    gm = np.empty((B, 3))
    last = np.empty((B, 3))
    nz = np.empty(B)
    M = np.empty((B, 3, 3))
    counts = np.ones(B, dtype=np.int64)
    run = np.ones(B, dtype=np.bool_)
    R = np.empty((3, 3))
    bias = np.zeros((B, 3))
    za = np.empty((B, 3))
    zm = np.empty((B, 3))
    F, FP, FPF, Pp, Kg, Pn, Tn, L, col, xp, nu, r2, a, u, sk, ph, MtM, rhs = _scratch(x.shape[1])
    for k in range(N):
        if x.shape[1] == 9:
            bias[:, :] = x[:, 6:9]
        _zhu_gather(gyr[k].reshape((B, 1, 3)), acc[k].reshape((B, 1, 3)), mag[k].reshape((B, 1, 3)),
                   dt[k].reshape((B, 1)), counts, bias, last_gyr, prm.gyr_prev_weight, C, T, z, gm, last, nz, M)
        last_gyr[:, :] = last
        za[:, :] = z[:, :3]
        zm[:, :] = z[:, 3:]
        Mk = M if use_M else eye3
        _step(C, T, za, zm, run, nz, gm, Mk, use_M, prm, ridge, x, P, acc_lpf, acc_lpf_rate,
              lever, lever_A, lever_b, rest_gyr, rest_acc, rest_time, field_norm, field_dip, r_acc, r_mag, lam,
              flags, F, FP, FPF, Pp, Kg, Pn, Tn, L, col, xp, nu, r2, a, u, sk, ph, MtM, rhs)
        for i in range(B):
            _triad(x[i, 0], x[i, 1], x[i, 2], x[i, 3], x[i, 4], x[i, 5], R)
            _quat(R, out_q[k, i])
            out_flags[k, i] = flags[i]


@_jit
def zhu_turn_heading(x, angle):
    """``Zhu2004.turn_heading``: each segment's field vector x[i, 3:6] (x (B, ns)) turned by -angle[i] (B,)
    rad about its gravity vector x[i, :3] (Rodrigues' formula, as ``rotations.rot_axis_angle``); segments
    with a zero angle are left as they are (the identity)."""
    for i in range(x.shape[0]):
        a = -angle[i]
        if a == 0.0:
            continue
        g0, g1, g2 = x[i, 0], x[i, 1], x[i, 2]
        n = max(np.sqrt(g0 * g0 + g1 * g1 + g2 * g2), 1e-12)
        k0, k1, k2 = g0 / n, g1 / n, g2 / n
        c, s = np.cos(a), np.sin(a)
        v0, v1, v2 = x[i, 3], x[i, 4], x[i, 5]
        kv = k0 * v0 + k1 * v1 + k2 * v2
        # R v = c v + (1 - c) k (k.v) + s k x v
        x[i, 3] = c * v0 + (1.0 - c) * k0 * kv + s * (k1 * v2 - k2 * v1)
        x[i, 4] = c * v1 + (1.0 - c) * k1 * kv + s * (k2 * v0 - k0 * v2)
        x[i, 5] = c * v2 + (1.0 - c) * k2 * kv + s * (k0 * v1 - k1 * v0)
