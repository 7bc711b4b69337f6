"""One tick of the daemon's pipeline (isptrack.tracker.Tracker) for 15 segments at a 1 kHz loop, one
1 kHz sample per segment per tick, with the default filter: take the samples, fuse, propagate to the
instant, pose the body. Four ways in the same run: the Kalman correction every tick or every tenth
(multi-rate, fusion.correct_hz = 100), each with the numpy code and with the compiled kernels
(isptrack.kernels); and the last without the body's travel (isptrack.locomotion). Prints the mean and
p99 cost per tick (a tight loop: warm caches) and the ratio to the first row, the pipeline as the
previous release ran it. Target: a 1 kHz loop's tick well under 1 ms.

Then the daemon's 240 Hz case on a walk (``--walk``, isptrack.sim: 15 askew packs at 1 kHz with realistic
sensor errors, a correction every other tick, the N-pose at 1.9 s): mean and p50 per tick after 3 s,
numpy and compiled, in the same run. What a tick costs there is what the loop's thread spends at 240 Hz.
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


def walk(compiled: bool, seconds: float = 15.0, loop_hz: float = 240.0, feed: list | None = None):
    """(mean us, p50 us, the feed) of the 240 Hz ticks of a simulated walk (the feed: what each tick's
    packs delivered, simulated once and reused)."""
    from isptrack.body import BodyModel
    from isptrack.sim.gait import Course
    from isptrack.sim.sensors import BodySim, DeviceParams, EmulatedIsp, SensorParams, random_mounts
    motion = Course(hold_s=2.0, heading_deg=30.0, seed=1)
    if feed is None:
        mounts = random_mounts(1, 30.0, root="any")
        isps = [EmulatedIsp(motion, s, DeviceParams(dev=i, rate_hz=1000.0), SensorParams(), seed=1, mounts=mounts)
                for i, s in enumerate(SEGMENTS)]
        sim = BodySim(isps)
        feed = []
        for k in range(1, int(seconds * loop_hz)):
            sim.step(k / loop_hz)
            feed.append([(i, e.last_rows.copy()) for i, e in enumerate(isps)
                         if e.last_rows is not None and len(e.last_rows)])
    tr = Tracker(list(SEGMENTS), "zhu2004_robust", body=BodyModel(list(SEGMENTS), motion.geometry), rate_hz=1000.0,
                 loop_hz=loop_hz, still_s=0.5, correct_hz=100.0, compiled=compiled)
    cost = []
    for k, f in enumerate(feed, start=1):
        for i, rows in f:           # outside the timing: the daemon's I/O hands the samples over
            tr.push(i, rows)
        t0 = time.perf_counter_ns()
        tr.tick(int(round(k / loop_hz * 1e9)))
        cost.append(time.perf_counter_ns() - t0)
        if k == int(1.9 * loop_hz):
            tr.calibrate(None)
    c = np.array(cost[int(3 * loop_hz):]) / 1e3
    return c.mean(), np.median(c), feed


def main():
    import sys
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
    if "--walk" in sys.argv[1:]:
        print("a 240 Hz tick of a simulated walk (15 packs at 1 kHz, correction every other tick)")
        print(f"  {'kernels':<9} {'mean us':>8} {'p50 us':>8}")
        feed = None
        for compiled in ((False, True) if avail else (False,)):
            mean, p50, feed = walk(compiled, feed=feed)
            print(f"  {'compiled' if compiled else 'numpy':<9} {mean:8.1f} {p50:8.1f}")


if __name__ == "__main__":
    main()
