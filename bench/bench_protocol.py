"""Decoder throughput: decoded SAMPLE frames per second on one core, from one large buffer and from
small reads (2 frames, as the I/O thread sees a 1 kHz ISP), clean and with 1 % of frames corrupted.
Target: >= 150,000 frames/s (ten times what 15 ISPs at 1 kHz need). Baseline in the same run: CRC alone
(binascii.crc_hqx over every frame), the floor any decoder of this protocol pays.
"""

from __future__ import annotations

import time
from binascii import crc_hqx

import numpy as np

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
    d = P.BinaryDecoder()
    d.feed(info)
    t0 = time.perf_counter()
    n = len(d.feed(frames).samples)
    big = n / (time.perf_counter() - t0)
    bad = bytearray(frames)
    hit = rng.choice(N, N // 100, replace=False)
    for k in hit:
        bad[31 * k + 10] ^= 0x40
    d = P.BinaryDecoder()
    d.feed(info)
    t0 = time.perf_counter()
    n_bad = len(d.feed(bytes(bad)).samples)
    corrupt = n_bad / (time.perf_counter() - t0)
    d = P.BinaryDecoder()
    d.feed(info)
    m = 50_000
    t0 = time.perf_counter()
    for k in range(0, m, 2):
        d.feed(frames[31 * k:31 * (k + 2)])
    small = m / (time.perf_counter() - t0)
    print(f"CRC only (baseline)        {base:10,.0f} frames/s")
    print(f"one large buffer           {big:10,.0f} frames/s  ({big / base:.2f}x baseline)  target 150,000: "
          f"{'PASS' if big >= 150_000 else 'FAIL'}")
    print(f"1 % corrupted frames       {corrupt:10,.0f} frames/s  ({n_bad} of {N} delivered, {N - len(hit)} intact)")
    print(f"reads of 2 frames          {small:10,.0f} frames/s  (15 ISPs at 1 kHz need 15,000)")


if __name__ == "__main__":
    main()
