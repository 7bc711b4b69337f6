import numpy as np

from isptrack.align import ClockAligner, lower_envelope_line


def test_recovers_offset_and_drift_through_bursts_and_wrap():
    rng = np.random.default_rng(3)
    rate, drift = 200.0, 70e-6
    n = int(60 * rate)
    s = np.arange(n) / (rate * (1 + drift))
    t_us = (2**32 - 5_000_000 + np.floor(s * (1 + drift) * 1e6).astype(np.int64)) % 2**32   # wraps at 5 s
    release = (np.floor(s / 0.016) + 1) * 0.016
    recv = release + rng.uniform(0, 3e-4, n)
    a = ClockAligner()
    est = np.empty(n)
    edges = np.flatnonzero(np.diff(release) > 0) + 1
    for lo, hi in zip(np.r_[0, edges], np.r_[edges, n]):
        est[lo:hi] = a.update(t_us[lo:hi], 5e12 + recv[hi - 1] * 1e9)
    err_ms = (est - (5e12 + s * 1e9)) / 1e6
    assert np.all(err_ms >= -1e-6)                       # never before the true instant
    assert np.abs(err_ms[s > 30]).max() < 0.5
    assert abs(a.drift_ppm - 70) < 3
    assert np.all(np.diff(est) > 0)


def test_restart_starts_a_new_epoch():
    a = ClockAligner()
    for k in range(200):
        a.update(np.array([k * 10_000]), 1e9 + k * 1e7)
    h = a.update(np.array([50]), 1e9 + 200 * 1e7, restart=np.array([True]))
    assert a.epochs == 1 and abs(h[0] - (1e9 + 200 * 1e7)) < 1e3


def test_lower_envelope_line():
    t = np.arange(10.0)
    y = 2 + 0.5 * t + np.array([0, 1, 3, 0, 2, 2, 0, 5, 1, 0.0])
    a, d, tr = lower_envelope_line(t, y)
    line = a + d * (t - tr)
    assert np.all(line <= y + 1e-12) and np.isclose(d, 0.5)


def test_converged_only_after_the_fit_spans_thirty_seconds():
    a = ClockAligner()
    rate = 100
    for k in range(0, 40 * rate, 10):                  # reads of 10 samples, 40 s
        t_us = (np.arange(k, k + 10) * 10_000).astype(np.int64)
        a.update(t_us, 5_000_000_000 + (k + 10) * 10_000_000)
        if k == 20 * rate:
            assert not a.converged and 15 < a.span_s < 25
    assert a.converged and a.span_s >= 30
    a.restart()
    assert not a.converged
