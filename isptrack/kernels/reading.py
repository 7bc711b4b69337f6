"""The reading path's usual read in one compiled call: a port's bytes decoded (``kernels.isp_scan``),
their device's clock mapped (``kernels.align_feed``) and the rows made, as ``service.ports.PortManager``
does in three steps with Python between them (``BinaryDecoder.feed``, ``ClockAligner.update``,
``isptrack.rows.make``: the reference, which runs whenever this one declines; tests/test_ports.py holds
the two to the same rows, counters and clock state).

The I/O process makes some 1,900 reads a second (15 ISPs at 1 kHz, a read every 8 ms per port); most of
what each cost was the interpreter work between the two kernels. Only the usual read is taken here: one
device's samples, none beginning an epoch, no INFO among them. Anything else, and the closing of a clock
window (every 0.5 s: the line fit is Python's), is handed back at the point where it arose.
"""

from __future__ import annotations

import numpy as np

from isptrack.align import ST_A
from isptrack.kernels import _jit
from isptrack.kernels.align import _align_feed
from isptrack.kernels.protocol import _isp_scan
from isptrack.protocol import R_CLOSED, R_DONE  # res after isp_scan's five slots: what read_rows did
from isptrack.rows import ACC0, GYR0, MAG0, WIDTH, T


@_jit
def read_rows(buf, n, p, known, scale, dseq, dtus, rsnext, ints, restart, vals, rsdev, cnt, res, dev, r0, st,
              win_ns, slew, closed, tdev, host, rows):
    """Decode buf[p:n] (uint8; p an int64, as isp_scan's) with the decoder's state (isp_scan's arguments
    from ``known`` to ``res``, res of at least 7) up to its first INFO. Then, if what came is samples of
    device ``dev`` alone, none beginning an epoch: feed their t_us to the clock state ``st`` at receive
    time r0 ns (align_feed's arguments; closed (cap, 2), tdev and host (cap,)) and write rows (cap, WIDTH),
    the three sensors and, once mapped, the host instants. res[R_DONE] says how far it went (1: rows
    made; 2: the clock closed res[R_CLOSED] windows: the caller fits, maps and writes the instants).
    Returns the bytes consumed."""
    p = _isp_scan(buf, n, p, known, scale, dseq, dtus, rsnext, ints, restart, vals, rsdev, cnt, res)
    res[R_DONE] = 0
    k = res[0]
    if res[2] >= 0 or res[1] != 0 or res[3] != 0 or res[4] != 0 or k == 0 or ints[0, 0] != dev:
        return p
    kc = _align_feed(ints[2, :k], r0, np.empty(0), st, win_ns, slew, closed, tdev[:k], host[:k])
    for i in range(k):
        for c in range(3):
            rows[i, ACC0 + c] = vals[i, c]
            rows[i, GYR0 + c] = vals[i, 3 + c]
            rows[i, MAG0 + c] = vals[i, 6 + c]
    if kc == 0 and not np.isnan(st[ST_A]):
        for i in range(k):
            rows[i, T] = host[i]
        res[R_DONE] = 1
    else:
        res[R_DONE] = 2
        res[R_CLOSED] = kc
    return p


@_jit
def replay_due(keys, seg_key, until, cursor, end, counts):
    """A replay's due rows (``service.replay.ReplayFeeder.feed``): segment i's rows are keys[cursor[i]:end[i]]
    (int64, sorted), keyed seg_key[i] + their due time; counts[i] (S,) becomes how many of them are due by
    ``until`` ns (a binary search: numpy's searchsorted on the right). Returns the largest count."""
    K = 0
    for i in range(cursor.shape[0]):
        lo, hi = cursor[i], end[i]
        target = seg_key[i] + until
        while lo < hi:
            mid = (lo + hi) // 2
            if keys[mid] <= target:
                lo = mid + 1
            else:
                hi = mid
        counts[i] = lo - cursor[i]
        if counts[i] > K:
            K = counts[i]
    return K


@_jit
def replay_gather(flat, cursor, counts, out):
    """Segment i's counts[i] due rows from flat[cursor[i]:] (M, WIDTH) into out[i, :counts[i]] (S, K, WIDTH;
    the rest of out left as it is), and cursor[i] advanced past them."""
    for i in range(cursor.shape[0]):
        c = cursor[i]
        for k in range(counts[i]):
            for j in range(WIDTH):
                out[i, k, j] = flat[c + k, j]
        cursor[i] = c + counts[i]
