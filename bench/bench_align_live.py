"""Clock alignment measured end to end: 15 sim:// ISPs (drift 0 unless told, delivered in bursts) read by the real
PortManager thread, as the daemon reads them; the simulator knows every sample's true instant, so each
device's fitted mapping from device time to host time is compared with the truth at 10, 30 and 60 s.
Prints the worst and median error of the mapped instants over the newest second and the worst drift
error. `python bench/bench_align_live.py [--rate 100] [--burst-ms 2] [--seconds 61] [--io-ms 8]
[--drift-ppm 0]` (past 60 s it also reports at 120, 180 and 240 s).
Targets (issue #20): instants within 0.5 ms after 10 s and 0.2 ms after 60 s; drift within 5 ppm."""

import argparse
import time

import numpy as np

from isptrack.body import SEGMENTS
from isptrack.config import IspConfig
from service.ports import PortManager
from service.simhub import Hub


def errors(pm: PortManager) -> tuple[float, float, float]:
    hub = Hub.get()
    errs, drifts = [], []
    for p in pm.ports:
        for d in p.devices.values():
            a = d.aligner
            if a.device_ns is None or a.line_ns(np.zeros(1)) is None:
                continue
            dev = [s for _, ss in hub.bodies.values() for s in ss if s.isp.segment == d.segment][0].isp.dev
            last = a.device_ns / 1e3                     # unwrapped, as the aligner counts
            tus = np.arange(last - 1_000_000, last, 10_000, dtype=np.float64)
            td = tus * 1e3
            est = a.line_ns(td)
            true = hub.t0_ns + (tus - dev.clock0_us) / (1 + dev.drift_ppm * 1e-6) * 1e3
            errs.append(np.abs(est - true).max() / 1e6)
            drifts.append(abs(a.drift_ppm - dev.drift_ppm))
    return max(errs), float(np.median(errs)), max(drifts)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--burst-ms", type=float, default=2.0)
    ap.add_argument("--seconds", type=float, default=61.0)
    ap.add_argument("--io-ms", type=float, default=8.0)
    ap.add_argument("--drift-ppm", type=float, default=0.0, help="every pack's clock drift")
    ap.add_argument("--wrap-at", type=float, default=None, help="every pack's t_us wraps this many s in")
    a = ap.parse_args()
    wrap = f"&clock0_us={2**32 - int(a.wrap_at * 1e6)}" if a.wrap_at is not None else ""
    isps = [IspConfig(segment=s, port=f"sim://{s}?rate={a.rate:g}&drift_ppm={a.drift_ppm:g}&burst_ms={a.burst_ms:g}"
                                       "&noise=0&motion=npose" + wrap) for s in SEGMENTS]
    pm = PortManager(isps, io_period_s=a.io_ms / 1e3, segments=list(SEGMENTS))
    pm.start()
    t0 = time.monotonic()
    try:
        for mark in (10.0, 30.0, 60.0, 120.0, 180.0, 240.0):
            if mark > a.seconds:
                break
            while time.monotonic() - t0 < mark:
                time.sleep(0.25)
                pm.store.drain()
            mx, med, dr = errors(pm)
            w = "" if a.wrap_at is None else f", wrap at {a.wrap_at:g} s"
            print(f"{a.rate:g} Hz, {a.drift_ppm:+g} ppm, {a.burst_ms:g} ms bursts{w}, {a.io_ms:g} ms I/O cycle, "
                  f"{mark:.0f} s: instants "
                  f"max {mx:.3f} ms, median {med:.3f} ms; drift error max {dr:.1f} ppm", flush=True)
    finally:
        pm.stop()


if __name__ == "__main__":
    main()
