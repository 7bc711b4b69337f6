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
    # the fitted line, as diagnostics read it: at the newest device time (unwrapped past the wrap), the
    # newest sample's true instant
    assert a.device_ns == (2**32 - 5_000_000 + np.floor(s[-1] * (1 + drift) * 1e6)) * 1e3
    assert abs(float(a.line_ns(np.array([a.device_ns]))[0]) - (5e12 + s[-1] * 1e9)) < 0.5e6
    assert ClockAligner().line_ns(np.zeros(1)) is None and ClockAligner().device_ns is None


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


def _bursty(a: ClockAligner, t0_s: float, seconds: float, burst_ms: float, rate_hz: float = 1000.0):
    """Feed ``a`` samples taken from t0_s (s) at rate_hz, delivered in chunks every burst_ms."""
    s = t0_s + np.arange(int(seconds * rate_hz)) / rate_hz
    t_us = (5_000_000 + s * 1e6).astype(np.int64)
    release = (np.floor(s / (burst_ms * 1e-3)) + 1) * burst_ms * 1e-3
    edges = np.flatnonzero(np.diff(release) > 0) + 1
    for lo, hi in zip(np.r_[0, edges], np.r_[edges, len(s)]):
        a.update(t_us[lo:hi], int(1e12 + (release[hi - 1] + 1e-4) * 1e9))


def test_arrival_delays_follow_the_delivery_and_the_automatic_delay_follows_them():
    from isptrack.align import AutoDelay, AutoDelayParams
    a = ClockAligner()
    assert a.arrival_ms(99.9) is None
    _bursty(a, 0.0, 20.0, 2.0)
    calm = a.arrival_ms(99.9)
    assert 1.0 < calm < 3.0               # a 2 ms timer: the oldest sample of a chunk waited up to 2 ms
    period = int(1e9 / 240)
    auto = AutoDelay(period, AutoDelayParams(max_ms=60.0, start_ms=50.0))
    auto.set_target([calm, None])         # one ISP not measured yet: the start value
    assert auto.target_ns == int(50.5e6)
    auto.set_target([calm, 0.5], extra_ms=1.0)
    assert abs(auto.target_ns / 1e6 - (calm + 1.5)) < 1e-6
    inst = []
    for k in range(2000):                 # shrinks slowly, the instants still advance
        inst.append(k * period - auto.step())
    assert auto.delay_ns == auto.target_ns and (np.diff(inst) > 0).all()
    _bursty(a, 20.0, 5.0, 16.0)           # the adapter's latency timer goes to 16 ms
    bursty = a.arrival_ms(99.9)
    assert bursty > 14.0
    auto.set_target([bursty, calm])
    inst = [0 - auto.delay_ns]
    for k in range(1, 50):                # grows within a few ticks, the instants still advance
        inst.append(k * period - auto.step())
    assert auto.delay_ns == auto.target_ns > int(14.5e6) and (np.diff(inst) > 0).all()
    capped = AutoDelay(period)            # the default cap: beyond it the gyro predicts
    capped.set_target([bursty])
    assert capped.target_ns == int(AutoDelayParams().max_ms * 1e6)


def test_a_young_epoch_fits_no_drift_and_a_new_fit_moves_the_instants_gradually():
    # 200 Hz, a pack with no drift read with up to 1 ms of scheduling delay (and one late first read):
    # over a few seconds the window minima scatter by a tenth of a millisecond, and fitting a drift through
    # them gave +-150 ppm; each new fit then moved the instants in one step (108 us here; 0.5 ms failed a
    # CI run of tests/test_ports.py)
    rng = np.random.default_rng(3)
    rate = 200.0
    n = int(8 * rate)
    s = np.arange(n) / rate
    t_us = 1_000_000 + np.floor(s * 1e6).astype(np.int64)
    recv = s + rng.uniform(0, 1e-3, n)
    recv[:5] += 3e-3
    a = ClockAligner()
    est = np.empty(n)
    drifts = []
    for k in range(0, n, 2):                               # reads of two samples
        est[k:k + 2] = a.update(t_us[k:k + 2], 7e12 + recv[k + 1] * 1e9)
        drifts.append((s[k], a.drift_ppm))
    assert all(d == 0.0 for t, d in drifts if t < 5.0)    # drift_min_s: no drift fitted yet
    step_us = (np.diff(est) - 5e6) / 1e3
    assert np.abs(step_us[s[1:] > 0.5]).max() < 60        # the slew: 5000 ppm of 5 ms is 25 us
    err_ms = (est - (7e12 + s * 1e9)) / 1e6
    assert np.abs(err_ms[s > 2]).max() < 0.2


def test_commensurate_delivery_is_found_once_the_history_spans_two_teeth_of_its_beat():
    # 100 Hz in 2 ms bursts (a sample period of five bursts), +30 ppm: every sample waits the same fraction
    # of a burst, and that fraction slides by the drift, a whole burst in 67 s; the window minima saw-tooth
    # with that period. A fit over 60 s of them (the earlier history) stayed 1-2 ms off for good; over
    # 240 s (two teeth) it finds the drift: after 150 s the instants are within 0.3 ms
    from isptrack.align import ClockParams
    rng = np.random.default_rng(0)
    rate, drift, burst = 100.0, 30e-6, 2e-3
    n = int(240 * rate)
    s = np.arange(n) / (rate * (1 + drift)) + rng.normal(0, 20e-6, n)
    t_us = (12345678 + np.floor(s * (1 + drift) * 1e6)).astype(np.int64)
    release = (np.floor(s / burst) + 1) * burst
    recv = release + rng.uniform(0, 0.3e-3, n) + 0.05e-3
    edges = np.flatnonzero(np.diff(release) > 0) + 1
    errs = {}
    for history in (120, ClockParams().history):
        a = ClockAligner(ClockParams(history=history))
        est = np.empty(n)
        for lo, hi in zip(np.r_[0, edges], np.r_[edges, n]):
            est[lo:hi] = a.update(t_us[lo:hi], 1e12 + recv[hi - 1] * 1e9)
        errs[history] = np.abs(est - (1e12 + s * 1e9))[s > 150] / 1e6
    assert errs[ClockParams().history].max() < 0.3
    assert errs[120].max() > 1.0            # what the test stands on: the short history does not see it


def _power_cycled(rate=100.0, drift=-60e-6, burst=2e-3, before=60.0, after=40.0, seed=1):
    """A pack sampling at rate_hz with a clock ``drift`` off, delivered in ``burst`` s chunks, power-cycled
    after ``before`` s (its clock starts again from near 0, 2 s later) and running ``after`` s more. Returns
    (t_us, restart flags, true instants s, receive times s, index of the first sample after the cycle)."""
    rng = np.random.default_rng(seed)
    k = 1 + drift
    s1 = np.arange(int(before * rate)) / (rate * k)
    s2 = before + 2.0 + np.arange(int(after * rate)) / (rate * k)
    t_us = np.r_[777_000 + np.floor(s1 * k * 1e6), 3000 + np.floor((s2 - s2[0]) * k * 1e6)].astype(np.int64)
    s = np.r_[s1, s2] + rng.normal(0, 20e-6, len(s1) + len(s2))
    rs = np.zeros(len(s), dtype=bool)
    rs[len(s1)] = True
    recv = (np.floor(s / burst) + 1) * burst + rng.uniform(0.05e-3, 0.35e-3, len(s))
    return t_us, rs, s, recv, len(s1)


def _feed_each(a: ClockAligner, t_us, rs, recv, lo: int, hi: int, each=None) -> np.ndarray:
    """Feed samples lo:hi one read each (a burst holds at most one at 100 Hz): their host instants, s.
    ``each(i)`` is called after sample i."""
    out = np.empty(hi - lo)
    for i in range(lo, hi):
        out[i - lo] = a.update(t_us[i:i + 1], 1e12 + recv[i] * 1e9, rs[i:i + 1])[0]
        if each is not None:
            each(i)
    return (out - 1e12) / 1e9


def test_a_restart_of_the_same_pack_carries_its_drift_and_a_swapped_pack_gets_none():
    # 100 Hz in 2 ms bursts at -60 ppm: the commensurate case, where a new epoch's own fit cannot see the
    # drift for a beat period (33 s). Power-cycled after 60 s, the pack has the same crystal: the new epoch
    # keeps the drift fitted before and fits its offset under it
    from isptrack.align import ClockParams
    t_us, rs, s, recv, cut = _power_cycled()
    n = len(s)
    errs, seen = {}, {}
    for carry in (True, False):
        a = ClockAligner(ClockParams(carry=carry))
        _feed_each(a, t_us, rs, recv, 0, cut)
        assert a.converged and a.carried_ppm is None and abs(a.drift_ppm + 60) < 3

        def look(i, a=a, carry=carry):
            if s[i] - s[cut] >= 6.0 and carry not in seen:
                seen[carry] = (a.carried_ppm, a.converged, a.drift_ppm)
        h = _feed_each(a, t_us, rs, recv, cut, n, look)
        assert a.epochs == 1
        errs[carry] = np.abs(h - s[cut:]) * 1e3
    after = s[cut:] - s[cut]
    assert errs[True][after > 1.0].max() < 0.3
    assert errs[False][(after > 10) & (after < 30)].max() > 0.5    # what the test stands on
    carried, converged, drift = seen[True]
    assert abs(carried + 60) < 3 and drift == carried and converged        # converged after drift_min_s (5 s)
    assert seen[False][0] is None and not seen[False][1]
    # the carried slope holds until the epoch spans as much device time as the fit it came from (60 s)
    a = ClockAligner()
    _feed_each(a, t_us, rs, recv, 0, cut)
    a.restart()
    t2 = (3000 + np.arange(int(70 * 100)) * 10_000).astype(np.int64)
    for i in range(len(t2)):
        a.update(t2[i:i + 1], 2e12 + i * 1e7 + 1e5)
        if i == 50 * 100:
            assert a.carried_ppm is not None
    assert a.carried_ppm is None and abs(a.drift_ppm) < 1        # its own fit now: this pack has no drift
    # a restart after that carries the newer epoch's drift
    a.restart()
    a.update(t2[:1], 3e12)
    assert abs(a.carried_ppm) < 1
    # another pack: its INFO's serial changed before its first sample (the decoder's restart flag follows)
    a = ClockAligner()
    _feed_each(a, t_us, rs, recv, 0, cut)
    a.swapped()
    _feed_each(a, t_us, rs, recv, cut, cut + 400)
    assert a.epochs == 1 and a.carried_ppm is None and a.drift_ppm == 0.0
    # ... or after the port was reopened (the reopen restarted the aligners; the INFO came next)
    a = ClockAligner()
    _feed_each(a, t_us, rs, recv, 0, cut)
    a.restart()
    a.swapped()
    _feed_each(a, t_us, np.zeros(n, dtype=bool), recv, cut, cut + 400)
    assert a.carried_ppm is None and a.drift_ppm == 0.0
    # a young epoch (under converged_s) has nothing to carry, and does not drop what was carried before
    a = ClockAligner()
    _feed_each(a, t_us, rs, recv, 0, cut)
    _feed_each(a, t_us, rs, recv, cut, cut + 1000)          # 10 s of the new epoch, on the carried drift
    a.restart()
    a.update(t2[:1], 3e12)
    assert abs(a.carried_ppm + 60) < 3


def test_the_arrival_quantiles_are_numpys_percentiles_to_the_bit():
    # health and the automatic delay read them ten times a second for every ISP: one partition instead of
    # np.percentile, which must not move a bit (replays and the delay would change)
    from isptrack.align import percentiles
    rng = np.random.default_rng(1)
    qs = (50.0, 99.9, 0.0, 100.0, 25.0, 99.0, 12.5)
    for n in list(range(1, 40)) + [2047, 2048]:
        for trial in range(6):
            a = rng.uniform(0, 3, n) if trial % 2 else np.round(rng.uniform(0, 3, n), 1)     # ties too
            assert percentiles(a, qs) == np.percentile(a, qs).tolist(), (n, trial)
