"""Compiled twins of isptrack.tracker.Tracker's queue of samples: adding rows, taking them up to an instant."""

from __future__ import annotations

import numpy as np

from isptrack.kernels import _jit
from isptrack.rows import GYR0, WIDTH, T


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
