"""Compiled per-tick kernels, with the numpy code they replace kept as their reference.

At 15 segments every numpy call costs about a microsecond of interpreter overhead whatever it computes,
and one tick of the daemon makes some 130 of them, a Kalman step another 100. The steps that make most
of them are compiled here with numba (an optional dependency: ``pip install 'isptrack[jit]'``), one call each:

- :func:`zhu_orientation`: the [g; H] filter's orientation propagated to the tick's instant
  (``Zhu2004.matrix``: transitions, then TRIAD);
- :func:`chain_transitions`: the gyro prediction over held samples (``Zhu2004.transition``);
- :func:`pose`: quaternions, joint rotations, axis-angle pairs, swing/twist, limits and forward
  kinematics of the body (``BodyModel.pose``);
- :func:`zhu_step` and :func:`zhu_gather`: the Kalman step of every [g; H] filter variant
  (``Zhu2004._step``) and the gathering of several samples into one step (``Zhu2004.update_many``).

Each is the numpy reference's arithmetic written out per segment; the tests hold the two to 1e-12.
``ENABLED`` says whether the compiled kernels are used: numba is installed, ``ISPTRACK_JIT`` is not
``0``, memory may be made executable (not under systemd's ``MemoryDenyWriteExecute``: numba checks at
import, see docs/deployment.md). :func:`status` says why not. Callers
test it per call, so a test may switch it. Functions compile on first use (about a second each) and are
cached on disk next to this file or in ``NUMBA_CACHE_DIR``.
"""

from __future__ import annotations

import math
import os

import numpy as np

from isptrack.rows import GYR0, WIDTH, T

REASON = ""
numba = None
if os.environ.get("ISPTRACK_JIT", "1").lower() in ("0", "no", "false", "off"):
    REASON = "disabled by ISPTRACK_JIT"
else:
    try:
        import numba
    except ImportError:            # the numpy reference runs instead
        REASON = "numba is not installed (pip install 'isptrack[jit]')"
    except OSError as e:           # numba checks at import that it may make memory executable
        REASON = f"no executable memory for compiled code (systemd's MemoryDenyWriteExecute?): {e.strerror or e}"

ENABLED = numba is not None
_EPS = 1e-12


def status() -> dict:
    """For health reports: whether the compiled kernels run, and why not."""
    return {"compiled": ENABLED, "numba": getattr(numba, "__version__", None), "reason": REASON or None}


def arg(a, dtype=np.float64) -> np.ndarray:
    """An array argument for a kernel: C-contiguous, writeable, of ``dtype``. numba compiles one version
    per layout, so a strided or read-only view would cost a compilation at its first use (seconds, in the
    middle of the loop); this copies such views, which are small."""
    return np.require(a, dtype, ["C", "W"])


def _jit(f):
    if numba is None:
        return f
    try:
        return numba.njit(cache=True, nogil=True)(f)
    except RuntimeError:           # no writable cache location: compile at every start instead
        return numba.njit(cache=False, nogil=True)(f)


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
def zhu_orientation(x, w, ahead, pre, use_pre, out):
    """R_world_sensor (B, 3, 3) into ``out`` from the state x (B, >=6) = [g; H; ...] carried by the
    transition ``pre`` (B, 3, 3, if ``use_pre``) and then by exp(-[w ahead]x), w (B, 3) the bias-free rate
    (rad/s), ahead (B,) s."""
    P = np.empty((3, 3))
    M = np.empty((3, 3))
    for i in range(x.shape[0]):
        d = ahead[i]
        _rotvec(-w[i, 0] * d, -w[i, 1] * d, -w[i, 2] * d, P)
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
        _triad(g0, g1, g2, h0, h1, h2, out[i])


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


@_jit
def pose(R, jp, jc, order, parent, offset, distal, root, lim_swing, lim_lo, lim_hi,
         q, q_pc, axis, theta, swing, twist, limit, prox, dist):
    """BodyModel.pose without clamping or anchoring: from R (S, 3, 3), into q (S, 4), the joints' q_pc
    (J, 4), axis (J, 3), theta, swing, twist (J,), limit (J,) bool, and prox, dist (S, 3). ``order`` lists
    the segments parents first, the top one first (placed at ``root``)."""
    for i in range(R.shape[0]):
        _quat(R[i], q[i])
    for j in range(jp.shape[0]):
        a, b = q[jp[j]], q[jc[j]]
        aw, ax, ay, az = a[0], -a[1], -a[2], -a[3]            # conj(parent) * child
        w = aw * b[0] - ax * b[1] - ay * b[2] - az * b[3]
        x = aw * b[1] + ax * b[0] + ay * b[3] - az * b[2]
        y = aw * b[2] - ax * b[3] + ay * b[0] + az * b[1]
        z = aw * b[3] + ax * b[2] - ay * b[1] + az * b[0]
        q_pc[j, 0], q_pc[j, 1], q_pc[j, 2], q_pc[j, 3] = w, x, y, z
        sg = -1.0 if w < 0 else 1.0
        s = math.sqrt(x * x + y * y + z * z)
        theta[j] = 2.0 * math.atan2(s, sg * w)
        if s < 1e-15:
            axis[j, 0], axis[j, 1], axis[j, 2] = 0.0, 0.0, 1.0
        else:
            axis[j, 0], axis[j, 1], axis[j, 2] = sg * x / s, sg * y / s, sg * z / s
        tw = (2.0 * math.atan2(z, w) + math.pi) % (2 * math.pi) - math.pi
        sw = 2.0 * math.acos(min(max(math.sqrt(w * w + z * z), 0.0), 1.0))
        twist[j] = tw
        swing[j] = sw
        limit[j] = (sw > lim_swing[j]) or (tw < lim_lo[j]) or (tw > lim_hi[j])
    for n in range(order.shape[0]):
        i = order[n]
        p = parent[i]
        for c in range(3):
            if p < 0:
                prox[i, c] = root[c]
            else:
                prox[i, c] = prox[p, c] + R[p, c, 0] * offset[i, 0] + R[p, c, 1] * offset[i, 1] + \
                    R[p, c, 2] * offset[i, 2]
        for c in range(3):
            dist[i, c] = prox[i, c] + R[i, c, 0] * distal[i, 0] + R[i, c, 1] * distal[i, 1] + R[i, c, 2] * distal[i, 2]


# --- the Kalman filter of isptrack.fusion.zhu2004 (Zhu2004._step and the gathering of update_many)

# indices into the parameter vector Zhu2004 builds (_kernel_params)
P_GYR2, P_BIAS2, P_ACCW2, P_ACCM2, P_MAGW2, P_LEVER_TAU, P_LPF, P_K2, P_K1, P_REST, P_REST_G2, P_REST_A2, \
    P_REST_S, P_REST_STD2, P_HEADING, P_ADAPTIVE, P_ACC_GAIN, P_MAG_GAIN, P_DIP_GAIN, P_FIELD_S, P_FLAG_RATIO, \
    P_ACC_FLAG2, P_FADING, P_FADING_MAX, N_PARAMS = range(25)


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
def _sandwich(A, P, n, T, out):
    """out = A P A^T over the leading n x n blocks; T is scratch (n, n)."""
    for r in range(n):
        for c in range(n):
            s = 0.0
            for k in range(n):
                s += A[r, k] * P[k, c]
            T[r, c] = s
    for r in range(n):
        for c in range(n):
            s = 0.0
            for k in range(n):
                s += T[r, k] * A[c, k]
            out[r, c] = s


@_jit
def zhu_gather(gyr, acc, mag, dt, counts, bias, last_gyr, c, C, T, z, gm, last, nz, M):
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
def zhu_step(Phi, dt, acc, mag, run, navg, gyr, M, use_M, prm, ridge,
             x, Pc, acc_lpf, acc_lpf_rate, lever, lever_A, lever_b, rest_gyr, rest_acc, rest_time,
             field_norm, field_dip, r_acc, r_mag, lam, flags):
    """Zhu2004._step for every segment where ``run``, the state arrays updated in place: predict over dt
    (B,) with the transitions Phi (B, 3, 3), then update with the measurement (acc, mag) averaged over navg
    samples; M (B, 3, 3) maps the lever arm to its acceleration (if ``use_M``); ``prm`` the parameters
    (P_* indices), ridge (3, 3) the lever fit's regularisation."""
    B, ns = x.shape
    F = np.zeros((ns, ns))
    FP = np.empty((ns, ns))
    FPF = np.empty((ns, ns))
    Pp = np.empty((ns, ns))
    Kg = np.empty((ns, 6))
    Pn = np.empty((ns, ns))
    IKH = np.empty((ns, ns))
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
    s2, bias2 = prm[P_GYR2], prm[P_BIAS2]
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
        Pi = Pc[i]
        _sandwich(F, Pi, ns, FP, FPF)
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
        a_base = math.sqrt(prm[P_ACCW2] / d + prm[P_ACCM2] / navg[i])
        m_base = math.sqrt(prm[P_MAGW2] / d)
        for r in range(3):
            a[r] = acc[i, r]
        if use_M:
            # the lever arm: ridge regression with forgetting, then its acceleration removed
            al = min(1.0, d / prm[P_LEVER_TAU])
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
        if prm[P_LPF] > 0:
            # second-order low-pass in the gyro-stabilised frame, semi-implicit Euler
            k2, k1 = prm[P_K2], prm[P_K1]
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
        if prm[P_REST] > 0:
            ar = min(1.0, d / 0.5)
            dg2 = 0.0
            da2 = 0.0
            for r in range(3):
                rest_gyr[i, r] += ar * (gyr[i, r] - rest_gyr[i, r])
                rest_acc[i, r] += ar * (a[r] - rest_acc[i, r])
                dg2 += (gyr[i, r] - rest_gyr[i, r]) ** 2
                da2 += (a[r] - rest_acc[i, r]) ** 2
            still = dg2 < prm[P_REST_G2] and da2 < prm[P_REST_A2]
            rest_time[i] = rest_time[i] + d if still else 0.0
        for r in range(3):
            nu[r] = a[r] - xp[r]
            nu[3 + r] = mag[i, r] - xp[3 + r]
        heading = prm[P_HEADING] > 0
        if heading:
            gn = max(math.sqrt(xp[0] * xp[0] + xp[1] * xp[1] + xp[2] * xp[2]), 1e-9)
            for r in range(3):
                u[r] = xp[r] / gn
            p_ = nu[3] * u[0] + nu[4] * u[1] + nu[5] * u[2]
            for r in range(3):
                nu[3 + r] -= p_ * u[r]
        fl = 0
        if prm[P_ADAPTIVE] > 0:
            a_dev = math.sqrt((a[0] - xp[0]) ** 2 + (a[1] - xp[1]) ** 2 + (a[2] - xp[2]) ** 2)
            ref = math.sqrt(0.01 / d)
            a_std = math.sqrt(a_base ** 2 + (prm[P_ACC_GAIN] * a_dev * ref) ** 2)
            hn = math.sqrt(mag[i, 0] ** 2 + mag[i, 1] ** 2 + mag[i, 2] ** 2)
            gn2 = math.sqrt(xp[0] ** 2 + xp[1] ** 2 + xp[2] ** 2)
            sd = -(xp[0] * mag[i, 0] + xp[1] * mag[i, 1] + xp[2] * mag[i, 2]) / (gn2 * hn + 1e-12)
            dip = math.degrees(math.asin(min(1.0, max(-1.0, sd))))
            n_dev = abs(hn - field_norm[i])
            d_dev = abs(dip - field_dip[i])
            m_std = math.sqrt(m_base ** 2 + ((prm[P_MAG_GAIN] * n_dev) ** 2 + (prm[P_DIP_GAIN] * d_dev) ** 2)
                              * ref ** 2)
            mag_bad = m_std > prm[P_FLAG_RATIO] * m_base
            raw2 = (acc[i, 0] - xp[0]) ** 2 + (acc[i, 1] - xp[1]) ** 2 + (acc[i, 2] - xp[2]) ** 2
            acc_bad = a_std > prm[P_FLAG_RATIO] * a_base and raw2 > prm[P_ACC_FLAG2]
            fl = (1 if acc_bad else 0) + (2 if mag_bad else 0)
            if not mag_bad and a_dev < 0.5:
                kf = min(1.0, d / prm[P_FIELD_S])
                field_norm[i] += kf * (hn - field_norm[i])
                field_dip[i] += kf * (dip - field_dip[i])
        else:
            a_std, m_std = a_base, m_base
        for r in range(3):
            r2[r] = a_std * a_std
            r2[3 + r] = m_std * m_std
        lm = 1.0
        if prm[P_FADING] > 0:
            num = 0.0
            den = 0.0
            for r in range(6):
                num += nu[r] * nu[r] - r2[r]
                den += FPF[r, r] + Pp[r, r]
            lm = min(max(num / max(den, 1e-12), 1.0), prm[P_FADING_MAX])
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
            for r in range(ns):
                for c in range(ns):
                    IKH[r, c] = (1.0 if r == c else 0.0) - (Kg[r, c] if c < 6 else 0.0)
            _sandwich(IKH, Pp, ns, Tn, Pn)
            for r in range(ns):
                for c in range(ns):
                    for k in range(6):
                        Pn[r, c] += Kg[r, k] * r2[k] * Kg[c, k]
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
    if prm[P_REST] > 0 and ns == 9:
        # at rest the mean gyro is the bias: a direct measurement of the bias states (every segment once one
        # rests, the others with a variance of 1e12, as the reference does)
        anyrest = False
        for i in range(B):
            if rest_time[i] > prm[P_REST_S]:
                anyrest = True
        if anyrest:
            Kb = np.empty((ns, 3))
            Sb = np.empty((3, 3))
            nb = np.empty(3)
            for i in range(B):
                if not run[i]:
                    continue
                Pi = Pc[i]
                rest = rest_time[i] > prm[P_REST_S]
                var = prm[P_REST_STD2] if rest else 1e12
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
            Pi = Pc[i]
            for r in range(ns):
                for c in range(r + 1, ns):
                    m = 0.5 * (Pi[r, c] + Pi[c, r])
                    Pi[r, c] = m
                    Pi[c, r] = m


# --- the tracker's queue of samples (isptrack.tracker.Tracker)

@_jit
def queue_push(pend, p1, rows, counts):
    """Append rows[i, :counts[i]] (S, K, WIDTH) to each segment's queue pend[i, :p1[i]], advancing p1 (S,)."""
    for i in range(rows.shape[0]):
        e = p1[i]
        for k in range(counts[i]):
            for c in range(WIDTH):
                pend[i, e + k, c] = rows[i, k, c]
        p1[i] = e + counts[i]


@_jit
def queue_take(pend, start, limit, t_ns, prev_ns, rows, dt, counts, last_ns, gyr):
    """From each segment's queue pend[i, start[i]:limit[i]], the rows up to the first later than t_ns,
    into rows (S, K, WIDTH), their intervals since the previous sample into dt (S, K) (prev_ns (S,) for the
    first; 1e-6 s without one; clipped to [1e-6, 1] s; both arrays left as they are past each count) and
    counts (S,); the newest taken row's time and gyro into last_ns (S,) and gyr (S, 3). Returns the
    largest count."""
    K = 0
    for i in range(pend.shape[0]):
        prev = prev_ns[i]
        n = 0
        for idx in range(start[i], limit[i]):
            t = pend[i, idx, T]
            if t > t_ns:
                break
            for c in range(WIDTH):
                rows[i, n, c] = pend[i, idx, c]
            d = (t - prev) * 1e-9 if prev >= 0 else 0.0
            dt[i, n] = min(max(d, 1e-6), 1.0)
            prev = t
            n += 1
        counts[i] = n
        if n:
            last_ns[i] = np.int64(rows[i, n - 1, T])
            for c in range(3):
                gyr[i, c] = rows[i, n - 1, GYR0 + c]
        K = max(K, n)
    return K
