"""Simulator cost: CPU to generate 15 ISPs at 1,000 Hz (truth, sensor models, frames), in 4 ms steps
as the real-time emitters run it, and in 10 ms steps. Target: real time in under a quarter of one core.
Also at 100 Hz, and the whole `isptrack sim` process in real time (pseudo-terminals, drained by a reader
here), which adds the writes.
"""

from __future__ import annotations

import os
import selectors
import subprocess
import sys
import tempfile
import time
import tty
from pathlib import Path

from isptrack.body import SEGMENTS
from isptrack.sim.motion import make_motion
from isptrack.sim.sensors import BodySim, DeviceParams, EmulatedIsp


def cost(rate, seconds=5.0, step=0.004):
    m = make_motion("walk")
    sim = BodySim([EmulatedIsp(m, s, DeviceParams(rate_hz=rate, drift_ppm=(i - 7) * 12.0), seed=1)
                   for i, s in enumerate(SEGMENTS)])
    n = int(seconds / step)
    t0 = time.process_time()
    nbytes = 0
    for k in range(1, n + 1):
        nbytes += sum(len(d) for d, _ in sim.step(k * step).values())
    return (time.process_time() - t0) / seconds, nbytes / seconds


def process_cost(seconds: float = 8.0) -> tuple[float, float]:
    """CPU share of a real-time `isptrack sim --rate 1000` process (15 ptys) and the bytes/s read."""
    tick = os.sysconf("SC_CLK_TCK")

    def cpu(pid):
        f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
        return (int(f[11]) + int(f[12])) / tick
    d = tempfile.mkdtemp()
    p = subprocess.Popen([str(Path(sys.executable).parent / "isptrack"), "sim", "--dir", d, "--rate", "1000",
                          "--motion", "walk"], stderr=subprocess.DEVNULL)
    try:
        while not all((Path(d) / s).exists() for s in SEGMENTS):
            time.sleep(0.05)
        sel = selectors.DefaultSelector()
        for s in SEGMENTS:
            fd = os.open(os.path.join(d, s), os.O_RDONLY | os.O_NONBLOCK)
            tty.setraw(fd)
            sel.register(fd, selectors.EVENT_READ)

        def drain(until):
            n = 0
            while time.monotonic() < until:
                for k, _ in sel.select(0.1):
                    try:
                        n += len(os.read(k.fd, 65536))
                    except OSError:
                        pass
                time.sleep(0.004)
            return n
        drain(time.monotonic() + 2.0)
        c0, t0 = cpu(p.pid), time.monotonic()
        n = drain(t0 + seconds)
        c1, t1 = cpu(p.pid), time.monotonic()
    finally:
        p.terminate()
        p.wait(10)
    return (c1 - c0) / (t1 - t0), n / (t1 - t0)


def main():
    print(__doc__.strip().splitlines()[0])
    for rate in (100, 1000):
        for step in (0.004, 0.010):
            frac, bps = cost(rate, step=step)
            verdict = "" if rate != 1000 else f"  target < 25 %: {'PASS' if frac < 0.25 else 'FAIL'}"
            print(f"15 ISPs at {rate:5d} Hz, {step * 1e3:4.0f} ms steps: {100 * frac:5.1f} % of one core "
                  f"({bps / 1e3:.0f} kB/s){verdict}")
    frac, bps = process_cost()
    print(f"isptrack sim process, 15 ISPs at 1000 Hz on ptys in real time: {100 * frac:5.1f} % of one core "
          f"({bps / 1e3:.0f} kB/s read)  target < 25 %: {'PASS' if frac < 0.25 else 'FAIL'}")


if __name__ == "__main__":
    main()
