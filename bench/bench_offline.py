"""Offline speed: ``isptrack.fusion.estimate()`` over a recording, samples per second, each method with
the compiled kernels (one call for the whole recording: ``Zhu2004.run``) and with numpy (sample by
sample), and VQF's own batch update on the same samples as the baseline, in the same run (``pip install
'isptrack[bench]'`` for VQF). Target (#20): estimate() >= 300,000 samples/s compiled.

    python bench/bench_offline.py
"""

from __future__ import annotations

import time

import numpy as np

from isptrack import fusion, kernels
from isptrack.sim.motion import make_motion
from isptrack.sim.sensors import DeviceParams, EmulatedIsp, SensorParams


def recording(seconds=60.0, rate=100.0):
    e = EmulatedIsp(make_motion("walk", hold_s=1.0), "hand_r", DeviceParams(rate_hz=rate), SensorParams(), seed=1)
    _, t = e.pending(seconds)
    acc, gyr, mag = e.measure(t)
    return gyr, acc, mag


def rate_of(fn, n, repeat=3):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return n / best


def main():
    print(__doc__.strip().splitlines()[0])
    gyr, acc, mag = recording()
    n = len(gyr)
    print(f"  {n} samples at 100 Hz (a {n / 100:.0f} s walk)")
    base = None
    try:
        from vqf import offlineVQF
        g, a, m = (np.ascontiguousarray(v) for v in (gyr, acc, mag))
        base = rate_of(lambda: offlineVQF(g, a, m, 0.01), n)
        print(f"  {'vqf offlineVQF (baseline)':<34} {base:>12,.0f} /s")
    except ImportError:
        print("  vqf not installed: no baseline (pip install 'isptrack[bench]')")
    for method in fusion.METHODS:
        for compiled in ((True, False) if kernels.ENABLED else (False,)):
            if method in ("gyro", "accmag") and compiled:
                continue
            kernels.ENABLED, avail = compiled, kernels.ENABLED
            fusion.estimate(gyr[:300], acc[:300], mag[:300], 100.0, method)        # compile or load
            m_ = n if compiled else min(n, 3000)
            r = rate_of(lambda: fusion.estimate(gyr[:m_], acc[:m_], mag[:m_], 100.0, method), m_,  # noqa: B023
                        repeat=3 if compiled else 1)
            kernels.ENABLED = avail
            vs = f"  {r / base:5.2f}x vqf" if base else ""
            print(f"  {method + (' compiled' if compiled else ' numpy'):<34} {r:>12,.0f} /s{vs}", flush=True)


if __name__ == "__main__":
    main()
