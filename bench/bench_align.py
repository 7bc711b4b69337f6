"""Clock alignment accuracy under the simulator's worst realistic timing.

15 devices at 100-1000 Hz, +-100 ppm drift, arbitrary clock origins, delivered by a USB latency timer
in 16 ms chunks plus 0-0.3 ms scheduling noise. Prints, per case, the error of the recovered sample
instants against the truth (p50, p99, max) after a 30 s warm-up, and the worst error during that
warm-up. Target: within 0.5 ms.

Then the limit of the information (issue #20, item 7): packs at 50 and 100 Hz delivered in 2 ms bursts,
a sample period that is a whole number of bursts. Each sample then waits the same fraction of a burst,
and that fraction moves only with the drift: by the whole burst in B / |drift| (67 s at 30 ppm). Until
it has, every (device time, receive time) pair is the same as with no drift, so no estimator can tell
the drift; the table prints the fitted drift's error at 10, 30 and 60 s beside that beat period.

Then the long run of the same commensurate delivery (100 Hz and 1 kHz, 2 and 16 ms bursts, +-30 and +-10
ppm, 300 s): the worst error of the instants in each stretch of time. The window minima saw-tooth with the
beat period; the fit finds the drift once its history (``ClockParams.history``, 240 s) spans two teeth.
``--history N`` runs it with N points (120: the 60 s of earlier releases) beside the default.

Then a restart of the same pack (power-cycled after 150 s): the instants' worst error after it, with and
without the drift of the epoch before carried over (``ClockParams.carry``); and the same when the
crystal drifts 3 or 10 ppm more after the restart (its temperature changed), which a carried drift cannot
know.

Last, its cost: microseconds per read of 8 samples (a 1 kHz pack read every 8 ms, as the I/O process
does), compiled (isptrack.kernels.align) against the Python reference in the same run.
"""

from __future__ import annotations

import numpy as np

from isptrack import kernels
from isptrack.align import ClockAligner


def run(rate_hz: float, drift_ppm: float, burst_ms: float, seconds: float = 60.0, seed: int = 0):
    rng = np.random.default_rng(seed)
    n = int(seconds * rate_hz)
    s = np.arange(n) / (rate_hz * (1 + drift_ppm * 1e-6)) + rng.normal(0, 20e-6, n)  # true instants, s
    t_us = (12345678 + np.floor(s * (1 + drift_ppm * 1e-6) * 1e6)).astype(np.int64) % (1 << 32)
    # delivery: every burst_ms the adapter releases what it holds; then 0-0.3 ms until the host reads
    if burst_ms:
        release = (np.floor(s / (burst_ms * 1e-3)) + 1) * burst_ms * 1e-3
    else:
        release = s
    recv = release + rng.uniform(0, 0.3e-3, n) + 0.05e-3
    host0 = 1_000_000_000_000
    a = ClockAligner()
    est = np.empty(n)
    # feed in the chunks the host would read
    edges = np.flatnonzero(np.diff(release) > 0) + 1
    for lo, hi in zip(np.r_[0, edges], np.r_[edges, n]):
        r_ns = host0 + recv[hi - 1] * 1e9
        est[lo:hi] = a.update(t_us[lo:hi], r_ns)
    err_ms = (est - (host0 + s * 1e9)) / 1e6
    e = np.abs(err_ms[s > 30.0])
    early = np.abs(err_ms[(s > 2.0) & (s <= 30.0)])
    return np.percentile(e, 50), np.percentile(e, 99), e.max(), a.drift_ppm, early.max()


def drift_errors(rate_hz: float, drift_ppm: float, burst_ms: float, at=(10.0, 30.0, 60.0), seed: int = 0):
    """The fitted drift's error (ppm) at the device times ``at`` (s), with the delivery of :func:`run`."""
    rng = np.random.default_rng(seed)
    n = int((max(at) + 1) * rate_hz)
    s = np.arange(n) / (rate_hz * (1 + drift_ppm * 1e-6)) + rng.uniform(0, 1 / rate_hz)
    t_us = (777 + np.floor(s * (1 + drift_ppm * 1e-6) * 1e6)).astype(np.int64) % (1 << 32)
    release = (np.floor(s / (burst_ms * 1e-3)) + 1) * burst_ms * 1e-3
    recv = release + rng.uniform(0, 0.3e-3, n) + 0.05e-3
    a = ClockAligner()
    edges = np.flatnonzero(np.diff(release) > 0) + 1
    out, want = [], list(at)
    for lo, hi in zip(np.r_[0, edges], np.r_[edges, n]):
        a.update(t_us[lo:hi], 1e12 + recv[hi - 1] * 1e9)
        while want and s[hi - 1] >= want[0]:
            out.append(a.drift_ppm - drift_ppm)
            want.pop(0)
    return out


SPANS = ((10, 30), (30, 60), (60, 120), (120, 180), (180, 300))


def long_run(rate_hz: float, drift_ppm: float, burst_ms: float, history: int | None = None, seconds: float = 300.0,
             seed: int = 0) -> list[float]:
    """The worst error (ms) of the recovered instants in each of SPANS (s), delivery as :func:`run`'s."""
    from isptrack.align import ClockParams
    rng = np.random.default_rng(seed)
    n = int(seconds * rate_hz)
    s = np.arange(n) / (rate_hz * (1 + drift_ppm * 1e-6)) + rng.normal(0, 20e-6, n)
    t_us = (12345678 + np.floor(s * (1 + drift_ppm * 1e-6) * 1e6)).astype(np.int64) % (1 << 32)
    release = (np.floor(s / (burst_ms * 1e-3)) + 1) * burst_ms * 1e-3
    recv = release + rng.uniform(0, 0.3e-3, n) + 0.05e-3
    a = ClockAligner() if history is None else ClockAligner(ClockParams(history=history))
    est = np.empty(n)
    edges = np.flatnonzero(np.diff(release) > 0) + 1
    for lo, hi in zip(np.r_[0, edges], np.r_[edges, n]):
        est[lo:hi] = a.update(t_us[lo:hi], 1e12 + recv[hi - 1] * 1e9)
    err = np.abs(est - (1e12 + s * 1e9)) / 1e6
    return [float(err[(s > lo) & (s <= hi)].max()) for lo, hi in SPANS]


RESTART_SPANS = ((1, 10), (10, 30), (30, 60), (60, 120))


def restart_run(rate_hz: float, drift_ppm: float, burst_ms: float, carry: bool, before_s: float = 150.0,
                after_s: float = 120.0, seed: int = 0, change_ppm: float = 0.0,
                spans=RESTART_SPANS) -> tuple[list[float], float]:
    """A pack that runs ``before_s``, is power-cycled (its clock starts again from near 0 after a 2 s gap)
    and runs ``after_s`` more, delivery as :func:`run`'s; after the restart its crystal drifts
    ``change_ppm`` more (warmer or colder). Returns the worst error (ms) of the instants in each of
    ``spans`` (s after the restart) and the fitted drift's error (ppm) 10 s after it."""
    from isptrack.align import ClockParams
    rng = np.random.default_rng(seed)
    k = 1 + drift_ppm * 1e-6
    k2 = 1 + (drift_ppm + change_ppm) * 1e-6
    s1 = np.arange(int(before_s * rate_hz)) / (rate_hz * k)
    t1 = 12345678 + np.floor(s1 * k * 1e6)
    s2 = before_s + 2.0 + np.arange(int(after_s * rate_hz)) / (rate_hz * k2)
    t2 = 3000 + np.floor((s2 - s2[0]) * k2 * 1e6)
    s = np.r_[s1, s2] + rng.normal(0, 20e-6, len(s1) + len(s2))
    t_us = np.r_[t1, t2].astype(np.int64) % (1 << 32)
    rs = np.zeros(len(s), dtype=bool)
    rs[len(s1)] = True                            # the decoder's flag: t_us went back
    release = (np.floor(s / (burst_ms * 1e-3)) + 1) * burst_ms * 1e-3
    recv = release + rng.uniform(0, 0.3e-3, len(s)) + 0.05e-3
    a = ClockAligner(ClockParams(carry=carry))
    est = np.empty(len(s))
    edges = np.unique(np.r_[np.flatnonzero(np.diff(release) > 0) + 1, len(s1)])
    drift_at_10 = np.nan
    for lo, hi in zip(np.r_[0, edges], np.r_[edges, len(s)]):
        est[lo:hi] = a.update(t_us[lo:hi], 1e12 + recv[hi - 1] * 1e9, rs[lo:hi])
        if np.isnan(drift_at_10) and s[hi - 1] >= s2[0] + 10.0:
            drift_at_10 = a.drift_ppm - (drift_ppm + change_ppm)
    err = np.abs(est - (1e12 + s * 1e9)) / 1e6
    after = s - s2[0]
    return [float(err[(after > lo) & (after <= hi)].max()) for lo, hi in spans], drift_at_10


CHANGE_SPANS = ((1, 10), (10, 30), (30, 60), (60, 120), (120, 240))


def change_run(rate_hz: float, drift_ppm: float, burst_ms: float, carry: bool, change_ppm: float) -> list[float]:
    """:func:`restart_run` with the drift changed by ``change_ppm`` across the restart, over 240 s after it:
    the instants' worst error (ms) in each of CHANGE_SPANS."""
    return restart_run(rate_hz, drift_ppm, burst_ms, carry, after_s=240.0, change_ppm=change_ppm,
                       spans=CHANGE_SPANS)[0]


def main():
    import sys
    hist = [None]
    if "--history" in sys.argv[1:]:
        hist.append(int(sys.argv[sys.argv.index("--history") + 1]))
    print("errors of recovered sample instants after 30 s; 'early' is the worst in 2-30 s")
    print(f"{'rate':>6} {'drift':>7} {'burst':>6} | {'p50 ms':>7} {'p99 ms':>7} {'max ms':>7} | drift est"
          f" | early ms")
    worst = 0.0
    for rate in (100.0, 1000.0):
        for drift in (-100.0, 0.0, 100.0):
            for burst in (0.0, 1.0, 16.0):
                p50, p99, mx, d, early = run(rate, drift, burst, seconds=90.0)
                worst = max(worst, mx)
                print(f"{rate:6.0f} {drift:+7.0f} {burst:6.0f} | {p50:7.3f} {p99:7.3f} {mx:7.3f} | {d:+8.1f} ppm"
                      f" | {early:7.3f}")
    print(f"worst error after 30 s: {worst:.3f} ms (target 0.5 ms): {'PASS' if worst <= 0.5 else 'FAIL'}")
    print("\ncommensurate delivery (2 ms bursts): the fitted drift's error, ppm, at 10 / 30 / 60 s")
    print(f"{'rate':>6} {'drift':>7} | {'beat s':>7} | {'10 s':>7} {'30 s':>7} {'60 s':>7}")
    for rate in (50.0, 100.0):
        for drift in (-80.0, -30.0, 10.0, 30.0, 60.0):
            e = drift_errors(rate, drift, 2.0)
            print(f"{rate:6.0f} {drift:+7.0f} | {2e-3 / abs(drift * 1e-6):7.0f} | " + " ".join(f"{x:+7.1f}" for x in e))
    print("after its beat period the drift is found; before it, what the aligner reports is not the drift "
          "(clock_converged says only that the fit spans 30 s)")
    print("\ncommensurate delivery, the long run: the instants' worst error, ms, in each stretch (s)")
    print(f"{'history':>8} {'rate':>6} {'drift':>7} {'burst':>6} | " + " ".join(f"{f'{a}-{b}':>7}" for a, b in SPANS))
    for h in hist:
        for rate in (100.0, 1000.0):
            for drift in (-30.0, -10.0, 10.0, 30.0):
                for burst in (2.0, 16.0):
                    e = long_run(rate, drift, burst, history=h)
                    print(f"{h or ClockAligner().p.history:8d} {rate:6.0f} {drift:+7.0f} {burst:6.0f} | "
                          + " ".join(f"{x:7.3f}" for x in e))
    print("\na restart of the same pack after 150 s (power-cycled: its clock starts again), the instants' worst"
          " error, ms, in each stretch after it (s), without and with its drift carried over")
    print(f"{'rate':>6} {'drift':>7} {'burst':>6} {'carry':>6} | "
          + " ".join(f"{f'{a}-{b}':>7}" for a, b in RESTART_SPANS) + " | drift err at 10 s")
    for rate in (100.0, 1000.0):
        for drift in (-80.0, 30.0):
            for burst in (1.0, 2.0, 16.0):
                for carry in (False, True):
                    e, d10 = restart_run(rate, drift, burst, carry)
                    print(f"{rate:6.0f} {drift:+7.0f} {burst:6.0f} {'yes' if carry else 'no':>6} | "
                          + " ".join(f"{x:7.3f}" for x in e) + f" | {d10:+8.1f} ppm")
    print("\nthe same, the crystal drifting 3 or 10 ppm more after the restart (warmer or colder: what a carried"
          " drift cannot know), 240 s after it")
    print(f"{'rate':>6} {'drift':>7} {'change':>7} {'burst':>6} {'carry':>6} | "
          + " ".join(f"{f'{a}-{b}':>7}" for a, b in CHANGE_SPANS))
    for rate in (100.0, 1000.0):
        for change in (3.0, -10.0):
            for burst in (2.0, 16.0):
                for carry in (False, True):
                    e = change_run(rate, 30.0, burst, carry, change)
                    print(f"{rate:6.0f} {30.0:+7.0f} {change:+7.0f} {burst:6.0f} {'yes' if carry else 'no':>6} | "
                          + " ".join(f"{x:7.3f}" for x in e))
    print(f"\ncost per read of 8 samples (kernels: {kernels.describe(kernels.status())})")
    print(f"{'path':>10} | {'us/read':>8} | reads/s")
    for compiled in ([True] if kernels.ENABLED else []) + [False]:
        us = cost_us(compiled)
        print(f"{'compiled' if compiled else 'python':>10} | {us:8.2f} | {1e6 / us:,.0f}")


def cost_us(compiled: bool, reads: int = 30000) -> float:
    """Microseconds per ClockAligner.update of one read (8 samples at 1 kHz, received 0-3 ms late), the fits
    included (a window closes every 62 reads), best of three runs."""
    import time
    rng = np.random.default_rng(0)
    t = [np.arange(k * 8, k * 8 + 8, dtype=np.int64) * 1000 for k in range(reads)]
    r = (1e12 + np.arange(reads) * 8e6 + rng.uniform(0, 3e6, reads)).tolist()
    best = np.inf
    for _ in range(3):
        c = ClockAligner(compiled=compiled)
        t0 = time.perf_counter()
        for k in range(reads):
            c.update(t[k], r[k])
        best = min(best, time.perf_counter() - t0)
    return best / reads * 1e6


if __name__ == "__main__":
    main()
