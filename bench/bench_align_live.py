"""Clock alignment measured end to end: 15 sim:// ISPs (drift 0 unless told, delivered in bursts) read by the real
PortManager thread, as the daemon reads them; the simulator knows every sample's true instant, so each
device's fitted mapping from device time to host time is compared with the truth at 10, 30 and 60 s.
Prints the worst and median error of the mapped instants over the newest second and the worst drift
error. `python bench/bench_align_live.py [--rate 100] [--burst-ms 2] [--seconds 61] [--io-ms 8]
[--drift-ppm 0]` (past 60 s it also reports at 120, 180 and 240 s). ``--unplug-at S``: every port unplugged at S
for 3 s, half the packs carrying their drift over the reopen, half not, compared after the replug.
Targets (issue #20): instants within 0.5 ms after 10 s and 0.2 ms after 60 s; drift within 5 ppm."""

import argparse
import time

import numpy as np

from isptrack.body import SEGMENTS
from isptrack.config import IspConfig
from service.ports import PortManager
from service.simhub import Hub


def errors(pm: PortManager, carry: bool | None = None) -> tuple[float, float, float]:
    """(worst, median error of the mapped instants over the newest second, ms; worst drift error, ppm) over
    the devices (those whose aligner carries drift over restarts or not, ``carry``; None: all)."""
    hub = Hub.get()
    errs, drifts = [], []
    for p in pm.ports:
        for d in p.devices.values():
            a = d.aligner
            if carry is not None and a.p.carry != carry:
                continue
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
    ap.add_argument("--unplug-at", type=float, default=None,
                    help="every port is unplugged this many s in, for 3 s (the packs' clocks run on); half the "
                         "packs' aligners then carry their drift over the reopen, half do not (ClockParams.carry), "
                         "compared 1-60 s after the replug")
    a = ap.parse_args()
    wrap = f"&clock0_us={2**32 - int(a.wrap_at * 1e6)}" if a.wrap_at is not None else ""
    if a.unplug_at is not None:
        wrap += f"&unplug_at={a.unplug_at:g}&unplug_s=3"
    isps = [IspConfig(segment=s, port=f"sim://{s}?rate={a.rate:g}&drift_ppm={a.drift_ppm:g}&burst_ms={a.burst_ms:g}"
                                       "&noise=0&motion=npose" + wrap) for s in SEGMENTS]
    pm = PortManager(isps, io_period_s=a.io_ms / 1e3, segments=list(SEGMENTS))
    if a.unplug_at is not None:
        import logging

        from isptrack.align import ClockParams
        logging.getLogger("isptrack.ports").setLevel(logging.ERROR)     # 15 unplugs and retries: said below
        for i, (_, d) in enumerate(pm.device_stats()):
            d.aligner.p = ClockParams(carry=i % 2 == 0)
    pm.start()
    t0 = time.monotonic()
    try:
        if a.unplug_at is not None:
            back = a.unplug_at + 3.0
            for mark in (a.unplug_at - 1.0, back + 1.0, back + 5.0, back + 10.0, back + 30.0, back + 60.0):
                while time.monotonic() - t0 < mark:
                    time.sleep(0.25)
                    pm.store.drain()
                what = "before the unplug" if mark < a.unplug_at else f"{mark - back:.0f} s after the replug"
                for carry in (True, False):
                    mx, med, dr = errors(pm, carry)
                    print(f"{a.rate:g} Hz, {a.drift_ppm:+g} ppm, {a.burst_ms:g} ms bursts, {what}, drift "
                          f"{'carried' if carry else 'not carried'}: instants max {mx:.3f} ms, median {med:.3f} ms; "
                          f"drift error max {dr:.1f} ppm", flush=True)
            return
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
