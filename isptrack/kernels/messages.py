"""A tick's frame written into its msgpack template in one compiled call (``FramePacker.pack``'s dozen
numpy assignments into strided big-endian views: the reference, which runs without the kernels and
whenever this one declines; tests/test_messages.py holds both to msgpack's bytes).

Every float is msgpack's float 64 (0xcb and 8 bytes, big-endian), every bool one byte (0xc2 false, 0xc3
true) and every flag a positive fixint (one byte < 128), so each value has its place in the template:
``off`` gives where each field's first value starts, and the fields' shapes give the rest (a row of w
floats is an array header and w times 9 bytes; the next row follows it).
"""

from __future__ import annotations

import numpy as np

from isptrack.kernels import _jit


@_jit
def _floats(buf, o, a, tmp, tmp8):
    """The floats of a (n, w) at buf[o:], row after row (1 + 9 w bytes a row: its header, then 0xcb and 8
    bytes a value); the 0xcb and headers are the template's."""
    n, w = a.shape
    for r in range(n):
        p = o + r * (1 + 9 * w)
        for c in range(w):
            tmp[0] = a[r, c]
            for k in range(8):                    # big-endian: the host's (little-endian) bytes reversed
                buf[p + 9 * c + k] = tmp8[7 - k]


@_jit
def _floats1(buf, o, a, tmp, tmp8):
    """The floats of a (n,) at buf[o:], 9 bytes each."""
    for r in range(a.shape[0]):
        tmp[0] = a[r]
        for k in range(8):
            buf[o + 9 * r + k] = tmp8[7 - k]


@_jit
def frame_fill(buf, off, q, p_prox, p_dist, valid, flags, angle, axis, joint_valid, limit, contact,
               contact_conf, com):
    """FramePacker.pack's values into its template buf (uint8): q (S, 4), p_prox and p_dist (S, 3) float64,
    valid (S,) bool, flags (S,) uint8, angle (J,) float64, axis (J, 3) float64, joint_valid and limit (J,)
    bool, contact (2,) bool, contact_conf (2,) float64 (rounded here to 3 decimals as numpy's round does),
    com (3,) float64; ``off`` (12,) int64 where each field's first value starts in that order, -1 for a
    field the template has not (contact, contact_conf, com: then given empty). Returns False, having written
    nothing, when a flag is 128 or more (it packs in two bytes: the caller packs the general way)."""
    for i in range(flags.shape[0]):
        if flags[i] >= 128:
            return False
    tmp = np.empty(1)
    tmp8 = tmp.view(np.uint8)
    _floats(buf, off[0], q, tmp, tmp8)
    _floats(buf, off[1], p_prox, tmp, tmp8)
    _floats(buf, off[2], p_dist, tmp, tmp8)
    for i in range(valid.shape[0]):
        buf[off[3] + i] = 0xc3 if valid[i] else 0xc2
    for i in range(flags.shape[0]):
        buf[off[4] + i] = flags[i]
    _floats1(buf, off[5], angle, tmp, tmp8)
    _floats(buf, off[6], axis, tmp, tmp8)
    for i in range(joint_valid.shape[0]):
        buf[off[7] + i] = 0xc3 if joint_valid[i] else 0xc2
    for i in range(limit.shape[0]):
        buf[off[8] + i] = 0xc3 if limit[i] else 0xc2
    if off[9] >= 0:
        for i in range(contact.shape[0]):
            buf[off[9] + i] = 0xc3 if contact[i] else 0xc2
        r = np.empty(contact_conf.shape[0])
        for i in range(contact_conf.shape[0]):    # numpy's round(x, 3): rint(x * 1000) / 1000
            r[i] = np.rint(contact_conf[i] * 1000.0) / 1000.0
        _floats1(buf, off[10], r, tmp, tmp8)
    if off[11] >= 0:
        _floats1(buf, off[11], com, tmp, tmp8)
    return True
