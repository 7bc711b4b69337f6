"""Compiled twins of isptrack.tracker.Tracker's queue of samples (adding rows, taking them up to an instant)
and of its per-sample scans of a tick's rows (the feet's energy for contacts, saturation and stillness for
the lost-track watch)."""

from __future__ import annotations

import numpy as np

from isptrack.kernels import _jit
from isptrack.rows import ACC0, GYR0, WIDTH, T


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
    first; 1e-6 s without one; clipped to [1e-6, 1] s; past each count, rows 0 and dt 1e-6: the padding)
    and counts (S,); the newest taken row's time and gyro into last_ns (S,) and gyr (S, 3). Returns the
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
        for k in range(n, rows.shape[1]):
            for c in range(WIDTH):
                rows[i, k, c] = 0.0
            dt[i, k] = 1e-6
        if n:
            last_ns[i] = np.int64(rows[i, n - 1, T])
            for c in range(3):
                gyr[i, c] = rows[i, n - 1, GYR0 + c]
        K = max(K, n)
    return K


@_jit
def feet_scan(rows, counts, feet, foot_gyr, foot_acc):
    """``Tracker._foot_energy``: for each foot feet[j] (F,), the largest gyro rate (rad/s) and accelerometer
    departure from 1 g (m/s^2) among rows[feet[j], :counts[feet[j]]] (S, K, WIDTH), into foot_gyr and
    foot_acc (F,); NaN for a foot without a sample."""
    for j in range(feet.shape[0]):
        i = feet[j]
        n = counts[i]
        if n == 0:
            foot_gyr[j] = np.nan
            foot_acc[j] = np.nan
            continue
        g = 0.0
        a = 0.0
        for k in range(n):
            x, y, z = rows[i, k, GYR0], rows[i, k, GYR0 + 1], rows[i, k, GYR0 + 2]
            gg = np.sqrt(x * x + y * y + z * z)
            x, y, z = rows[i, k, ACC0], rows[i, k, ACC0 + 1], rows[i, k, ACC0 + 2]
            aa = abs(np.sqrt(x * x + y * y + z * z) - 9.80665)
            if gg > g:
                g = gg
            if aa > a:
                a = aa
        foot_gyr[j] = g
        foot_acc[j] = a


@_jit
def _watch_scan(rows, counts, gyr_sat, sat_n, quasi):
    """``Tracker._watch``'s per-sample scan of a Kalman step's rows (S, K, WIDTH): per segment i, sat_n[i]
    (S,) the samples of rows[i, :counts[i]] with a gyro axis at or beyond gyr_sat[i] (rad/s), and quasi[i]
    (S,) 1 where there are samples, none saturated, every one near 1 g (within 0.25 m/s^2) and turning
    slowly (under 0.6 rad/s), else 0."""
    for i in range(rows.shape[0]):
        n = counts[i]
        lim = gyr_sat[i]
        s = 0
        still = True
        for k in range(n):
            x, y, z = rows[i, k, GYR0], rows[i, k, GYR0 + 1], rows[i, k, GYR0 + 2]
            if abs(x) >= lim or abs(y) >= lim or abs(z) >= lim:
                s += 1
            w2 = x * x + y * y + z * z
            x, y, z = rows[i, k, ACC0], rows[i, k, ACC0 + 1], rows[i, k, ACC0 + 2]
            if not (abs(np.sqrt(x * x + y * y + z * z) - 9.80665) < 0.25 and w2 < 0.6**2):
                still = False
        sat_n[i] = s
        quasi[i] = 1 if n > 0 and s == 0 and still else 0


@_jit
def watch_step(rows, counts, gyr_sat, span, sat_n, quasi, saturated, lost, quiet, since):
    """``Tracker._watch`` up to its 20 ms gate in one call: the scan (:func:`_watch_scan`), then per
    segment the saturated samples counted (saturated (S,) int64) and the segment marked lost (lost (S,)
    bool), the time quasi-static without a break (quiet (S,) s: plus ``span`` (S,) s where quasi-static,
    else 0) and since the last full watch (since (S,) s, plus span), in place. Returns 1 when the rest of
    the watch runs (20 ms since the last, or a lost segment quasi-static for 0.1 s), else 0; plus 2 when
    any segment had saturated samples in this step."""
    _watch_scan(rows, counts, gyr_sat, sat_n, quasi)
    go = 0
    for i in range(rows.shape[0]):
        if sat_n[i] > 0:
            saturated[i] += sat_n[i]
            lost[i] = True
            go |= 2
        quiet[i] = quiet[i] + span[i] if quasi[i] else 0.0
        since[i] += span[i]
        if not since[i] < 0.02 or (lost[i] and quasi[i] and quiet[i] >= 0.1):
            go |= 1
    return go


@_jit
def field_watch(mag, up, have, init, span, field, dist):
    """``Tracker._hold_heading``'s field learning, per segment i: its newest magnetometer sample mag[i] (S, 3)
    uT, the world's up in its axes up[i] (S, 3), whether it had samples have[i] and its filter is running
    init[i] (S,) bool, the time since the last watch span[i] (S,) s; updates in place the learned field
    field[i] (S, 2: norm uT, dip deg; NaN until learned) and the low-passed disturbance score dist[i] (S,)
    0..1. Returns 1 if any score is above 0.05 (then the heading hold runs), else 0."""
    out = 0
    for i in range(mag.shape[0]):
        x, y, z = mag[i, 0], mag[i, 1], mag[i, 2]
        hn = np.sqrt(x * x + y * y + z * z)
        v = -(up[i, 0] * x + up[i, 1] * y + up[i, 2] * z) / max(hn, 1e-9)
        dip = np.degrees(np.arcsin(min(max(v, -1.0), 1.0)))
        new = have[i] and np.isnan(field[i, 0]) and init[i]
        if new:
            field[i, 0] = hn
            field[i, 1] = dip
        dn = abs(hn - field[i, 0])
        dd = abs(dip - field[i, 1])
        score = 0.0
        if have[i] and not (np.isnan(dn) or np.isnan(dd)):
            score = min(max(max((dn - 2.0) / 4.0, (dd - 2.5) / 4.0), 0.0), 1.0)
        d = max(score, dist[i] * np.exp(-span[i] / 1.0))
        dist[i] = d
        # learned over 30 s while undisturbed, over 10 min while not
        k = min(1.0, span[i] / (30.0 if d < 0.05 else 600.0)) if have[i] and not new else 0.0
        if not np.isnan(field[i, 0]):
            field[i, 0] = field[i, 0] + k * (hn - field[i, 0])
        if not np.isnan(field[i, 1]):
            field[i, 1] = field[i, 1] + k * (dip - field[i, 1])
        if d > 0.05:
            out = 1
    return out


@_jit
def heading_turns(R_ws, R_ss, knees, dist, span_max, turn):
    """``Tracker._turn_headings``' turns: for each knee (knees (J, 2) int64: thigh, shank), the angle about
    the vertical between the two segments' hinge (x) axes in the world (R_ws (S, 3, 3) the filters'
    orientations, R_ss (S, 3, 3) the mount calibration's R_sensor_seg), by which the more disturbed one
    (dist (S,) 0..1) is turned towards the other, scaled by how much more disturbed it is, by span_max /
    0.2 s (at most 1) and by how horizontal both axes are. Writes turn (S,) rad (0 where none); returns
    how many segments turn."""
    turn[:] = 0.0
    gain0 = min(1.0, span_max / 0.2)
    for j in range(knees.shape[0]):
        p, c = knees[j, 0], knees[j, 1]
        xp0 = R_ws[p, 0, 0] * R_ss[p, 0, 0] + R_ws[p, 0, 1] * R_ss[p, 1, 0] + R_ws[p, 0, 2] * R_ss[p, 2, 0]
        xp1 = R_ws[p, 1, 0] * R_ss[p, 0, 0] + R_ws[p, 1, 1] * R_ss[p, 1, 0] + R_ws[p, 1, 2] * R_ss[p, 2, 0]
        xc0 = R_ws[c, 0, 0] * R_ss[c, 0, 0] + R_ws[c, 0, 1] * R_ss[c, 1, 0] + R_ws[c, 0, 2] * R_ss[c, 2, 0]
        xc1 = R_ws[c, 1, 0] * R_ss[c, 0, 0] + R_ws[c, 1, 1] * R_ss[c, 1, 0] + R_ws[c, 1, 2] * R_ss[c, 2, 0]
        e = np.arctan2(xp0 * xc1 - xp1 * xc0, xp0 * xc0 + xp1 * xc1)
        w_h = min(np.hypot(xp0, xp1), np.hypot(xc0, xc1))
        dp, dc = dist[p], dist[c]
        gain = gain0 * min(max((w_h - 0.5) / 0.3, 0.0), 1.0)
        if abs(dp - dc) > 0.05:
            if dp > dc:
                turn[p] += abs(dp - dc) * gain * e
            else:
                turn[c] += abs(dp - dc) * gain * -e
    n = 0
    for i in range(turn.shape[0]):
        if turn[i] != 0.0:
            n += 1
    return n
