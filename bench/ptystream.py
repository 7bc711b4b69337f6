"""Stream pre-encoded ISP frames on pseudo-terminals in real time (bench_real.py --live): one pty per file
of ``DIR/*.isp`` (the frames of one pack, in sample order, with each frame's sample time in ns in the
file ``DIR/<name>.t``), linked at ``DIR/<name>``. Prints ``ready``, waits for a line on stdin, prints
``t0 <monotonic ns>`` and then writes every frame whose sample time has come, in reads every ``--burst-ms``
(a USB adapter's delivery), an INFO frame a second; prints ``done`` at the end.

Usage: python bench/ptystream.py DIR [--burst-ms 2]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from isptrack import protocol as P
from service.simpty import PtyPort


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--burst-ms", type=float, default=2.0)
    ap.add_argument("--rate", type=int, default=200)
    a = ap.parse_args()
    d = Path(a.dir)
    names = sorted(p.stem for p in d.glob("*.isp"))
    ports, frames, times, info = {}, {}, {}, {}
    for i, n in enumerate(names):
        ports[n] = PtyPort(d / n)                  # the simulator's own: a raw pty linked at DIR/<name>
        frames[n] = (d / f"{n}.isp").read_bytes()
        times[n] = np.load(d / f"{n}.t.npy")
        info[n] = P.encode_info(P.Info(0, f"KIEL{i:04d}", 1, 0, a.rate, *P.REFERENCE_LSB))
    print("ready", flush=True)
    sys.stdin.readline()
    t0 = time.monotonic_ns()
    print("t0", t0, flush=True)
    sent = {n: 0 for n in names}
    for n in names:
        ports[n].write(info[n])
    burst = int(a.burst_ms * 1e6)
    last_info = t0
    end = max(t[-1] for t in times.values())
    while True:
        now = time.monotonic_ns()
        el = (now - t0) // burst * burst                     # what the last read's window closed on
        info_due = now - last_info >= 1_000_000_000
        if info_due:
            last_info = now
        for n in names:
            k = int(np.searchsorted(times[n], el, side="right"))
            ports[n].write((info[n] if info_due else b"") + frames[n][31 * sent[n]:31 * k])
            sent[n] = k
        if el > end + 500_000_000:
            break
        time.sleep(max(0.0, (burst - (time.monotonic_ns() - t0) % burst) * 1e-9))
    print("done", flush=True)
    time.sleep(1.0)
    return 0


if __name__ == "__main__":
    sys.exit(main())
