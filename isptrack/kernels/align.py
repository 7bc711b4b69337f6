"""Compiled twin of isptrack.align.ClockAligner's per-sample loops (``ClockAligner._scan`` and ``_map``, the
reference: tests feed both the same reads, bursts, wraps and restarts and compare every instant).

The I/O process maps some 2,000 reads a second (15 ISPs at 1 kHz, a read every 8 ms per port), a few
samples each; in Python every sample costs a couple of microseconds of interpreter work in each loop.
The state lives in one float64 array shared with the reference (``isptrack.align.ST_*`` indices), so the
window minima and the fit (rare: a window closes every 0.5 s) stay in Python.
"""

from __future__ import annotations

import numpy as np

from isptrack.align import (
    ST_A,
    ST_CORR,
    ST_D,
    ST_LAST_HOST,
    ST_LAST_RAW,
    ST_LATE,
    ST_PREV_TD,
    ST_TREF,
    ST_WIN,
    ST_WIN_MIN,
    ST_WIN_T,
    ST_WRAPS,
    WRAP_US,
)
from isptrack.kernels import _jit


@_jit
def _align_map(tdev, r0, r, st, slew, host):
    """Host instants host (n,) ns of the samples at device times tdev (n,) ns received at r (n,) ns (r0 for
    all when r is empty): the fitted line of ``st`` plus its slewing correction, never after a sample's
    receipt nor before the previous instant. Leaves the largest receipt minus instant in st[ST_LATE]."""
    n = tdev.shape[0]
    a, d, tref, last = st[ST_A], st[ST_D], st[ST_TREF], st[ST_LAST_HOST]
    corr, prev = st[ST_CORR], st[ST_PREV_TD]
    one = r.shape[0] == 0
    late = 0.0
    for i in range(n):
        td = tdev[i]
        ri = r0 if one else r[i]
        if corr != 0.0:
            step = slew * (td - prev)
            corr = corr - step if corr > step else (corr + step if corr < -step else 0.0)
        prev = td
        h = td + a + d * (td - tref) + corr
        if h > ri:
            h = ri
        if h < last:
            h = last
        host[i] = h
        last = h
        if ri - h > late:
            late = ri - h
    st[ST_LAST_HOST], st[ST_CORR], st[ST_PREV_TD], st[ST_LATE] = last, corr, prev, late


@_jit
def align_map(tdev, r0, r, st, slew, host):
    """:func:`_align_map`, the entry the library calls (the kernels here call ``_align_map``, so that their
    calls add no signature to it: the ahead-of-time build exports one per kernel)."""
    return _align_map(tdev, r0, r, st, slew, host)


@_jit
def _align_feed(t_us, r0, r, st, win_ns, slew, closed, tdev, host):
    """One read of one epoch: unwrap t_us (n,) into device times tdev (n,) ns, keep each window's smallest
    receipt minus device time (st[ST_WIN_MIN] at st[ST_WIN_T]), and write the (time, minimum) of each window
    the read closes into closed (n, 2). Returns how many it closed; when none and a line is fitted, also
    maps the samples into host (:func:`align_map`), else the caller fits first and maps then."""
    n = t_us.shape[0]
    one = r.shape[0] == 0
    have_last = not np.isnan(st[ST_LAST_RAW])
    last_raw = np.int64(st[ST_LAST_RAW]) if have_last else np.int64(0)
    wraps = np.int64(st[ST_WRAPS])
    win, win_min, win_t = st[ST_WIN], st[ST_WIN_MIN], st[ST_WIN_T]
    k = 0
    for i in range(n):
        raw = t_us[i]
        if have_last and raw - last_raw < -(WRAP_US // 2):
            wraps += 1
        last_raw = raw
        have_last = True
        td = float(raw + wraps * WRAP_US) * 1e3
        tdev[i] = td
        y = (r0 if one else r[i]) - td
        w = td // win_ns
        if np.isnan(win) or w > win:
            if not np.isnan(win):
                closed[k, 0] = win_t
                closed[k, 1] = win_min
                k += 1
            win = w
            win_min = np.inf
        if w == win and y < win_min:
            win_min = y
            win_t = td
    st[ST_LAST_RAW], st[ST_WRAPS] = float(last_raw), float(wraps)
    st[ST_WIN], st[ST_WIN_MIN], st[ST_WIN_T] = win, win_min, win_t
    if k == 0 and not np.isnan(st[ST_A]):
        _align_map(tdev, r0, r, st, slew, host)
    return k


@_jit
def align_feed(t_us, r0, r, st, win_ns, slew, closed, tdev, host):
    """:func:`_align_feed`, the entry the library calls (the kernels here call ``_align_feed``, so that their
    calls add no signature to it: the ahead-of-time build exports one per kernel)."""
    return _align_feed(t_us, r0, r, st, win_ns, slew, closed, tdev, host)


@_jit
def align_reads(t_us, starts, r0s, j, st, win_ns, slew, closed, tdev, host, late, res):
    """Reads j, j + 1, ... of one epoch in one call (a replay's reads, ``ClockAligner.update_reads``): read
    i is t_us[starts[i]:starts[i + 1]] (int64, starts (m + 1,)) received at r0s[i] ns, fed as
    :func:`align_feed` with tdev and host (N,) written at its place and late[i] = st[ST_LATE] once it is
    mapped (NaN for a read without samples: none noted). Stops at the first read that closed windows or
    found no line yet, with res[0] = the windows it closed: returns its index, for the caller to fit and
    map it, then to go on from the next; returns m when every read is done."""
    m = starts.shape[0] - 1
    while j < m:
        a, b = starts[j], starts[j + 1]
        if b == a:
            late[j] = np.nan
            j += 1
            continue
        k = _align_feed(t_us[a:b], r0s[j], np.empty(0), st, win_ns, slew, closed, tdev[a:b], host[a:b])
        if k != 0 or np.isnan(st[ST_A]):
            res[0] = k
            return j
        late[j] = st[ST_LATE]
        j += 1
    res[0] = 0
    return m


@_jit
def envelope_line(tt, y, out):
    """``isptrack.align.lower_envelope_line`` on times tt (n,) already taken relative to their mean, and
    y (n,): the lower convex hull's edge above tt = 0, as out[0] = a (its value there) and out[1] = d."""
    n = tt.shape[0]
    hull = np.empty(n, dtype=np.int64)
    h = 0
    dt, dy = tt[n - 1] - tt[0], y[n - 1] - y[0]
    for i in range(n):   # Andrew's monotone chain, lower half
        if 0 < i < n - 1 and dt * (y[i] - y[0]) - dy * (tt[i] - tt[0]) > 0.0:
            continue     # above the chord from the first point to the last: never a vertex (as the reference)
        while h >= 2:
            o, a = hull[h - 2], hull[h - 1]
            cross = (tt[a] - tt[o]) * (y[i] - y[o]) - (y[a] - y[o]) * (tt[i] - tt[o])
            if cross <= 0:
                h -= 1
            else:
                break
        hull[h] = i
        h += 1
    if h == 1:
        out[0], out[1] = y[hull[0]], 0.0
        return
    a, b = hull[h - 2], hull[h - 1]
    for j in range(h - 1):
        if tt[hull[j + 1]] >= 0.0:
            a, b = hull[j], hull[j + 1]
            break
    d = (y[b] - y[a]) / (tt[b] - tt[a]) if tt[b] != tt[a] else 0.0
    out[0], out[1] = y[a] - d * tt[a], d
