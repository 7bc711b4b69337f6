"""Compiled twin of isptrack.protocol.BinaryDecoder's frame-by-frame scan and its per-sample bookkeeping
(``_scan`` and ``_Tracker.convert``, the reference: tests feed both the same damaged streams in the same
chunks and compare every sample and counter).

A read of 15 ISPs at 1 kHz is decoded some 2,000 times a second; in Python each frame costs a few
microseconds of interpreter work (the scan, the unpacking, the seq and clock checks), which made the
reading thread most of the daemon's CPU and kept the interpreter lock from the loop.
"""

from __future__ import annotations

import numpy as np

from isptrack.kernels import _jit
from isptrack.protocol import INFO_LEN, MAX_LEN, MSG_INFO, MSG_SAMPLE, SAMPLE_LEN  # frozen in at compile time

# counters, in ``cnt``: the order BinaryDecoder._kernel_feed adds them to its Counters
C_FRAMES, C_RESYNCS, C_DISCARDED, C_BAD_LENGTH, C_FALSE_SYNC, C_CRC, C_UNKNOWN = 0, 1, 2, 3, 4, 5, 6
C_DUPLICATES, C_RESTARTS, C_GAPS, C_LOST, C_NO_INFO, C_SAMPLES, N_COUNTERS = 7, 8, 9, 10, 11, 12, 16
# res: [samples written, restart device ids written to rsdev, offset of an INFO frame's start (-1: none),
#       1 if the samples written are of more than one device, samples written that begin an epoch]


def _crc_table() -> np.ndarray:
    """CRC-16/CCITT-FALSE of each byte value shifted in: the byte-at-a-time table (256,)."""
    t = np.zeros(256, dtype=np.int64)
    for b in range(256):
        crc = b << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
        t[b] = crc
    return t


_CRC_TABLE = _crc_table()     # a global: frozen into the compiled code


@_jit
def _crc(buf, start, stop):
    """CRC-16/CCITT-FALSE of buf[start:stop], a byte at a time by table (8x fewer steps than bit by bit)."""
    crc = 0xFFFF
    for k in range(start, stop):
        crc = ((crc << 8) & 0xFFFF) ^ _CRC_TABLE[((crc >> 8) ^ np.int64(buf[k])) & 0xFF]
    return crc


@_jit
def _find_sync(buf, start, n):
    for i in range(start, n - 1):
        if buf[i] == 0xA5 and buf[i + 1] == 0x5A:
            return i
    return -1


@_jit
def _valid_frame_after(buf, start, n):
    j = _find_sync(buf, start, n)
    while 0 <= j and j + 3 <= n:
        length = np.int64(buf[j + 2])
        end = j + 5 + length
        if 0 < length <= MAX_LEN and end <= n and \
                _crc(buf, j + 2, end - 2) == (np.int64(buf[end - 2]) | (np.int64(buf[end - 1]) << 8)):
            return j
        j = _find_sync(buf, j + 1, n)
    return -1


@_jit
def _i16(buf, o):
    v = np.int64(buf[o]) | (np.int64(buf[o + 1]) << 8)
    return v - 65536 if v >= 32768 else v


@_jit
def _isp_scan(buf, n, p, known, scale, dseq, dtus, rsnext, ints, restart, vals, rsdev, cnt, res):
    """Scan buf[p:n] (uint8) frame by frame as ``BinaryDecoder._scan`` does, stopping after an INFO frame
    (its start in res[2]; the caller handles it and calls again from the returned offset). Each SAMPLE
    goes through ``_Tracker.convert``'s checks against its device's state (known (256,) uint8: its
    sensitivities are known, scale (256, 9) the counts' SI factors; dseq, dtus (256,) int64, -1 for none
    yet; rsnext (256,) uint8: the next sample begins an epoch) and, kept, into column res[0] of ints (3,
    cap): dev, seq, t_us (rows, so that each is contiguous), restart (uint8) and vals (acc xyz, gyr xyz,
    mag xyz in SI: counts times scale); restarts found append their device to rsdev[res[1]]. Counters add
    into cnt. Returns the offset up to which buf is consumed."""
    res[2] = -1
    while True:
        i = _find_sync(buf, p, n)
        if i < 0:
            keep = n - 1 if n > p and buf[n - 1] == 0xA5 else n
            if keep > p:
                cnt[C_DISCARDED] += keep - p
                cnt[C_RESYNCS] += 1
            p = keep
            break
        if i > p:
            cnt[C_DISCARDED] += i - p
            cnt[C_RESYNCS] += 1
            p = i
        if i + 3 > n:
            break
        length = np.int64(buf[i + 2])
        if length == 0 or length > MAX_LEN:
            cnt[C_BAD_LENGTH] += 1
            cnt[C_DISCARDED] += 1
            p = i + 1
            continue
        end = i + 5 + length
        if end > n:
            j = _valid_frame_after(buf, i + 1, n)
            if j < 0:
                break
            cnt[C_FALSE_SYNC] += 1
            cnt[C_DISCARDED] += j - i
            p = j
            continue
        if _crc(buf, i + 2, end - 2) != (np.int64(buf[end - 2]) | (np.int64(buf[end - 1]) << 8)):
            cnt[C_CRC] += 1
            cnt[C_DISCARDED] += 1
            p = i + 1
            continue
        cnt[C_FRAMES] += 1
        typ = buf[i + 3]
        p = end
        if typ == MSG_SAMPLE:
            if length != SAMPLE_LEN:
                cnt[C_BAD_LENGTH] += 1
                continue
            d = np.int64(buf[i + 4])
            if not known[d]:
                cnt[C_NO_INFO] += 1
                continue
            seq = np.int64(buf[i + 5]) | (np.int64(buf[i + 6]) << 8)
            t = (np.int64(buf[i + 7]) | (np.int64(buf[i + 8]) << 8) | (np.int64(buf[i + 9]) << 16)
                 | (np.int64(buf[i + 10]) << 24))
            rs = rsnext[d]
            rsnext[d] = 0
            if dseq[d] >= 0:
                ds = ((seq - dseq[d] + 0x8000) & 0xFFFF) - 0x8000
                dt = ((t - dtus[d] + 0x80000000) & 0xFFFFFFFF) - 0x80000000
                if ds == 0 and dt == 0:
                    cnt[C_DUPLICATES] += 1
                    continue
                if dt < 0 or ds < 0:
                    rs = 1
                    cnt[C_RESTARTS] += 1
                    rsdev[res[1]] = d
                    res[1] += 1
                elif ds > 1:
                    cnt[C_GAPS] += 1
                    cnt[C_LOST] += ds - 1
            dseq[d] = seq
            dtus[d] = t
            k = res[0]
            if k and ints[0, k - 1] != d:
                res[3] = 1
            ints[0, k] = d
            ints[1, k] = seq
            ints[2, k] = t
            restart[k] = rs
            res[4] += rs
            for c in range(9):
                vals[k, c] = np.float64(_i16(buf, i + 11 + 2 * c)) * scale[d, c]
            res[0] = k + 1
            cnt[C_SAMPLES] += 1
        elif typ == MSG_INFO:
            if length != INFO_LEN:
                cnt[C_BAD_LENGTH] += 1
                continue
            res[2] = i
            break
        else:
            cnt[C_UNKNOWN] += 1
    return p


@_jit
def isp_scan(buf, n, p, known, scale, dseq, dtus, rsnext, ints, restart, vals, rsdev, cnt, res):
    """:func:`_isp_scan`, the entry the library calls (the kernels here call ``_isp_scan``, so that their
    calls add no signature to it: the ahead-of-time build exports one per kernel)."""
    return _isp_scan(buf, n, p, known, scale, dseq, dtus, rsnext, ints, restart, vals, rsdev, cnt, res)
