"""Simulator cost: CPU to generate 15 ISPs at 1,000 Hz (truth, sensor models, frames), in 4 ms steps
as the real-time emitters run it, and in 10 ms steps. Target: real time in under a quarter of one core.
Also at 100 Hz.
"""

from __future__ import annotations

import time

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


def main():
    print(__doc__.strip().splitlines()[0])
    for rate in (100, 1000):
        for step in (0.004, 0.010):
            frac, bps = cost(rate, step=step)
            verdict = "" if rate != 1000 else f"  target < 25 %: {'PASS' if frac < 0.25 else 'FAIL'}"
            print(f"15 ISPs at {rate:5d} Hz, {step * 1e3:4.0f} ms steps: {100 * frac:5.1f} % of one core "
                  f"({bps / 1e3:.0f} kB/s){verdict}")


if __name__ == "__main__":
    main()
