"""Decoder throughput: decoded SAMPLE frames per second on one core, from one large buffer and from
small reads (2 and 8 frames: a 1 kHz ISP read every 2 or 8 ms, the I/O cycle), clean and with 1 % of
frames corrupted; with the compiled scan (isptrack.kernels.isp_scan, the default), with the Python
scan it mirrors (runs of intact samples taken at once: ``fast``) and with that scan frame by frame
(``fast=False``: "loop"). Target: >= 150,000 frames/s (ten times what 15 ISPs at 1 kHz need). Baseline in the
same run: CRC alone (binascii.crc_hqx over every frame), what a decoder in Python pays at least.
"""

from __future__ import annotations

import time
from binascii import crc_hqx

import numpy as np

from isptrack import kernels
from isptrack import protocol as P

N = 300_000


def main():
    print(__doc__.strip().splitlines()[0])
    rng = np.random.default_rng(0)
    info = P.encode_info(P.Info(0, "BENCH", 1, 0, 1000, *P.REFERENCE_LSB))
    frames = P.encode_samples(0, np.arange(N), np.arange(N) * 1000, rng.integers(-3000, 3000, (N, 9)))
    t0 = time.perf_counter()
    mv = memoryview(frames)
    for k in range(N):
        crc_hqx(mv[31 * k + 2:31 * k + 29], 0xFFFF)
    base = N / (time.perf_counter() - t0)
    bad = bytearray(frames)
    hit = rng.choice(N, N // 100, replace=False)
    for k in hit:
        bad[31 * k + 10] ^= 0x40
    bad = bytes(bad)
    rows = []
    for compiled, fast in ((True, True), (False, True), (False, False)):
        if compiled and not kernels.ENABLED:
            continue
        d = P.BinaryDecoder(compiled=compiled, fast=fast)
        d.feed(info)
        t0 = time.perf_counter()
        n = len(d.feed(frames).samples)
        big = n / (time.perf_counter() - t0)
        d = P.BinaryDecoder(compiled=compiled, fast=fast)
        d.feed(info)
        t0 = time.perf_counter()
        n_bad = len(d.feed(bad).samples)
        corrupt = n_bad / (time.perf_counter() - t0)
        small = {}
        for per in (2, 8):
            d = P.BinaryDecoder(compiled=compiled, fast=fast)
            d.feed(info)
            m = 48_000
            t0 = time.perf_counter()
            for k in range(0, m, per):
                d.feed(frames[31 * k:31 * (k + per)])
            small[per] = m / (time.perf_counter() - t0)
        rows.append(("compiled" if compiled else "python" if fast else "loop", big, corrupt, n_bad, small))
    print(f"CRC only (baseline)                 {base:10,.0f} frames/s")
    for kind, big, corrupt, n_bad, small in rows:
        print(f"{kind:<9} one large buffer         {big:10,.0f} frames/s  ({big / base:.2f}x baseline) target 150,000: "
              f"{'PASS' if big >= 150_000 else 'FAIL'}")
        print(f"{kind:<9} 1 % corrupted frames     {corrupt:10,.0f} frames/s  ({n_bad} of {N} delivered, "
              f"{N - len(hit)} intact)")
        for per, v in small.items():
            print(f"{kind:<9} reads of {per} frames        {v:10,.0f} frames/s  (15 ISPs at 1 kHz need 15,000)")


if __name__ == "__main__":
    main()
