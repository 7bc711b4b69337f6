"""One tick of the daemon's pipeline (isptrack.tracker.Tracker) for 15 segments at a 1 kHz loop, one
1 kHz sample per segment per tick, with the default filter: take the samples, fuse, propagate to the
instant, pose the body. Four ways in the same run: the Kalman correction every tick or every tenth
(multi-rate, fusion.correct_hz = 100), each with the numpy code and with the compiled kernels
(isptrack.kernels); and the last without the body's travel (isptrack.locomotion). Prints the mean and
p99 cost per tick (a tight loop: warm caches) and the ratio to the first row, the pipeline as the
previous release ran it. Target: a 1 kHz loop's tick well under 1 ms.
"""

from __future__ import annotations

import time

import numpy as np

from isptrack import kernels
from isptrack.body import SEGMENTS
from isptrack.locomotion import LocomotionParams
from isptrack.rows import ACC, GYR, MAG, WIDTH, T
from isptrack.tracker import Tracker


def run(correct_hz, compiled, ticks=3000, locomotion="contacts", lock=True):
    tr = Tracker(list(SEGMENTS), "zhu2004_robust", loop_hz=1000.0, correct_hz=correct_hz, compiled=compiled,
                 locomotion=locomotion, locomotion_params=None if lock else LocomotionParams(lock_max_m=0.0))
    tr.warm_up()
    rng = np.random.default_rng(0)
    rows = np.zeros((15, 1, WIDTH))
    rows[:, 0, ACC] = [0.0, 0.0, 9.81]
    rows[:, 0, MAG] = [0.0, 21.0, -45.0]
    ones = np.ones(15, dtype=np.int64)
    cost = []
    for k in range(ticks):
        t = (k + 1) * 1_000_000
        rows[:, 0, T] = t
        rows[:, 0, GYR] = rng.normal(0, 0.5, (15, 3))
        t0 = time.perf_counter_ns()
        tr.push_many(rows, ones)
        tr.tick(t)
        cost.append(time.perf_counter_ns() - t0)
    c = np.array(cost[200:]) / 1e3
    return c.mean(), np.percentile(c, 99)


def main():
    print(__doc__.strip().splitlines()[0])
    avail = kernels.ENABLED
    if not avail:
        print(f"  compiled kernels not available: {kernels.REASON}")
    rows = []
    for correct_hz, label in ((None, "every tick"), (100.0, "every 10th")):
        for compiled in ((False, True) if avail else (False,)):
            rows.append((label, "compiled" if compiled else "numpy", *run(correct_hz, compiled)))
    if avail:   # what the body's travel (contacts, root, centre of mass: isptrack.locomotion) costs
        rows.append(("every 10th", "compiled, no foot lock", *run(100.0, True, lock=False)))
        rows.append(("every 10th", "compiled, no locomotion", *run(100.0, True, locomotion=None)))
    base = rows[0][2]
    print(f"  {'correction':<11} {'kernels':<9} {'mean us':>8} {'p99 us':>8} {'vs first':>9}")
    for label, kind, mean, p99 in rows:
        print(f"  {label:<11} {kind:<9} {mean:8.1f} {p99:8.1f} {mean / base:8.2f}x")


if __name__ == "__main__":
    main()
