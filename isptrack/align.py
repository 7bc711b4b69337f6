"""Clock alignment: map each device's clock (t_us, wrapping at 2^32) to host monotonic time.

The host stamps every read with its receive time r. A sample taken at host instant s arrives at
r = s + delay with delay >= 0, so the true mapping is the *lower envelope* of the (device time, r)
cloud, not its mean. Per device we keep, for windows of ``window_s`` device-seconds, the smallest
r - t_dev seen; a line fitted through the last ``history`` window minima gives offset and drift. Bursty
delivery (a USB latency timer holding bytes for 16 ms) only lifts points above the envelope, so it
does not bias the estimate. A restart (time jumps back, INFO changes) starts a new epoch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

WRAP_US = 1 << 32
# ClockAligner's per-sample state (one float64 array, shared with kernels.align): the newest raw t_us and the
# wraps seen (NaN: none yet), the open window's index, smallest receipt minus device time and its device
# time (ns); the fitted line y = a + d (t - t_ref) (a NaN: none yet), the newest instant, the correction
# slewing to 0 and the newest mapped sample's device time (NaN: none); the last read's largest arrival delay
ST_LAST_RAW, ST_WRAPS, ST_WIN, ST_WIN_MIN, ST_WIN_T, ST_A, ST_D, ST_TREF = 0, 1, 2, 3, 4, 5, 6, 7
ST_LAST_HOST, ST_CORR, ST_PREV_TD, ST_LATE, ST_N = 8, 9, 10, 11, 12
_NO_R = np.zeros(0)
_SCALARS = (int, float, np.integer, np.floating)


@dataclass
class ClockParams:
    window_s: float = 0.5       # device-time window whose minimum delay is one envelope point
    history: int = 480          # envelope points kept for the line fit (240 s at the default window): when
                                # delivery and sampling are commensurate the minima saw-tooth with the
                                # beat period (B / drift: 67 s for 2 ms and 30 ppm), and only a fit over two
                                # of its teeth has the drift's slope (60 s kept: 1-2 ms off for good)
    min_points: int = 3         # below this, drift is taken as 0
    drift_min_s: float = 5.0    # ... and below this span too: over a shorter one, the minima's scatter
                                # (0.1 ms under a loaded host) gives drifts of +-100 ppm; until then the
                                # offset is the lowest of the newest ``recent`` points (they follow a drift)
    recent: int = 4
    slew_ppm: float = 5000.0    # a new fit moves the mapping towards itself at this rate of device time
                                # (1 ms in 0.2 s: 25 us between samples at 200 Hz),
    slew_max_ms: float = 2.0    # ... not in one step; a change larger than this is applied at once
    max_drift_ppm: float = 150.0  # fitted drift is clipped to this (PROTOCOL.md: crystals within 100 ppm)
    converged_s: float = 30.0   # the fit spans this much device time: its drift is trustworthy
    carry: bool = True          # a restart of the same pack keeps the drift its last converged epoch fitted
                                # (the same crystal): the new epoch fits only its offset under that slope
                                # until it spans as much device time itself
    arrival_reads: int = 2048   # reads whose arrival delay is kept for its quantiles (about 10-30 s)


class ClockAligner:
    """Online device-to-host time mapping of one device. Times in ns (host) and us (device).

    Diagnostics: ``offset_ns`` (host minus device time at the newest sample), ``drift_ppm``,
    ``epochs`` (restarts seen), ``points`` (envelope points in the fit), ``span_s`` (device time they
    cover) and ``converged`` (span of at least ``converged_s``: before that the drift may be far off when
    delivery is periodic, see docs/daemon.md).

    Restarts: the drift is the crystal's, so a restart of the same pack (:meth:`restart`) carries the drift
    of the epoch before when that one had converged (``carry``): the new epoch's line then has that slope,
    only its offset fitted, until its own points span as much device time as the carried fit did, and it
    is ``converged`` once it spans ``drift_min_s``. ``carried_ppm`` is that drift (None: none carried).
    Another pack answering for the device (:meth:`swapped`, its INFO's serial changed) drops it.

    Arrival delay: for each read, how long after its oldest sample's host instant it was received (ms),
    over the last ``arrival_reads`` reads (:meth:`arrival_ms`): what a loop describing the past must wait
    for (``loop.delay_ms = "auto"``). It is kept across epochs: delivery does not change with the device.
    """

    def __init__(self, params: ClockParams = ClockParams(), compiled: bool | None = None):
        self.p = params
        from isptrack import kernels  # here: kernels.align imports this module's ST_* indices
        self.compiled = kernels.use(compiled)
        self._feed, self._kmap, self._kline = kernels.align_feed, kernels.align_map, kernels.envelope_line
        self._reads = kernels.align_reads
        self._arg = kernels.arg
        self._win_ns, self._slew = params.window_s * 1e9, params.slew_ppm * 1e-6
        self._tdev, self._closed = np.empty(64), np.empty((64, 2))
        self.epochs = 0
        self._prior: tuple[float, float] | None = None   # (slope, span s) carried from an earlier epoch
        self._no_carry = False                 # the current epoch is another pack's: its restart carries nothing
        self._arrival = np.full(params.arrival_reads, np.nan)
        self._arrival_i = 0
        self._arrival_cache: tuple[int, dict] | None = None
        self._reset()

    _ARRIVAL_Q = (50.0, 99.9)      # the quantiles health and the automatic delay ask for: computed together
    _ARRIVAL_EVERY = 32            # ... and again only after this many reads (health asks ten times a second)

    def arrival_ms(self, q: float, fresh: bool = False) -> float | None:
        """The ``q`` quantile (0-100) of the reads' arrival delays, ms; None before any read. The
        quantiles of ``_ARRIVAL_Q`` are kept from their last computation until ``_ARRIVAL_EVERY`` more
        reads came (so they depend on the reads and on when they were asked), or computed now where
        ``fresh`` (a replay's last report: those of every read)."""
        i = self._arrival_i
        if i == 0:
            return None
        a = self._arrival if i >= len(self._arrival) else self._arrival[:i]      # a view: no copy
        c = self._arrival_cache
        if (c is None or fresh and i != c[0] or i - c[0] >= self._ARRIVAL_EVERY
                or (i < self._ARRIVAL_EVERY and i != c[0])):
            c = self._arrival_cache = (i, dict(zip(self._ARRIVAL_Q, percentiles(a, self._ARRIVAL_Q))))
        v = c[1].get(q)
        return percentiles(a, (q,))[0] if v is None else v

    def _reset(self):
        st = self._st = np.zeros(ST_N)          # the per-sample loops' state (ST_*), shared with the kernel
        st[[ST_LAST_RAW, ST_WIN, ST_A, ST_PREV_TD]] = np.nan     # none yet
        st[ST_WIN_MIN] = np.inf
        st[ST_LAST_HOST] = -np.inf
        self._pts_t: list[float] = []          # device time (ns) of each closed window's minimum
        self._pts_y: list[float] = []          # r - t_dev (ns) there
        self._fitted = False                   # st[ST_A] is a line (not NaN)
        self._own = False                      # ... and its slope is this epoch's own fit (not carried)
        self.drift_ppm = 0.0
        self.points = 0
        self.span_s = 0.0

    @property
    def converged(self) -> bool:
        if self._prior is not None and not self._own:          # the carried slope: the offset needs a few s
            return self.span_s >= self.p.drift_min_s
        return self.span_s >= self.p.converged_s

    @property
    def carried_ppm(self) -> float | None:
        """The drift carried from an earlier epoch of this pack (ppm), while the line uses it; else None."""
        pr = self._prior
        return None if pr is None or self._own else -pr[0] * 1e6

    @property
    def device_ns(self) -> float | None:
        """The newest sample's device time, unwrapped (ns, as the fit counts it); None before any."""
        raw = self._st[ST_LAST_RAW]
        return None if np.isnan(raw) else float(raw + self._st[ST_WRAPS] * WRAP_US) * 1e3

    def line_ns(self, t_dev_ns: np.ndarray) -> np.ndarray | None:
        """The fitted mapping at device times t_dev_ns (unwrapped ns, as :attr:`device_ns`): host ns, without
        the correction still slewing towards it; None before the first fit. For diagnostics and benches."""
        a, d, tref = self._st[ST_A], self._st[ST_D], self._st[ST_TREF]
        if np.isnan(a):
            return None
        return t_dev_ns + a + d * (t_dev_ns - tref)

    def restart(self):
        """The device restarted: a new epoch. Its drift is carried (``ClockParams.carry``) when the old epoch's
        own fit had converged over at least as long as the one carried before."""
        self._prior, self._no_carry = self.carry_out(), False
        self.epochs += 1
        self._reset()

    def carry_out(self) -> tuple[float, float] | None:
        """What a new epoch of this pack would carry now: (the line's slope, the device time its fit spans,
        s), or None (``carry`` off, another pack, or no converged fit carried or of its own). :meth:`restart`
        takes it; so does a restarted reader (``carry_in``)."""
        pr = self._prior
        if self._no_carry or not self.p.carry:
            return None
        if self._own and self.span_s >= self.p.converged_s and (pr is None or self.span_s >= pr[1]):
            return (float(self._st[ST_D]), self.span_s)
        return pr

    def carry_in(self, prior: tuple[float, float] | None) -> None:
        """Start with a drift carried from elsewhere (:meth:`carry_out` of this pack's aligner in a reader
        that has stopped: the I/O process restarted), as if after :meth:`restart`; only before any sample."""
        if prior is not None and self.p.carry and np.isnan(self._st[ST_PREV_TD]) and np.isnan(self._st[ST_LAST_RAW]):
            self._prior = (float(prior[0]), float(prior[1]))

    def swapped(self):
        """Another pack answers for this device (its INFO's serial changed): no drift is carried to it. The
        decoder's restart flag starts its epoch; if that has happened already (the port was reopened, the new
        epoch has no sample yet), the drop applies at once."""
        self._prior = None
        self._no_carry = not np.isnan(self._st[ST_PREV_TD])

    def update(self, t_us: np.ndarray, r_ns: np.ndarray | int, restart: np.ndarray | None = None) -> np.ndarray:
        """Feed samples (raw device t_us (n,), receive times r_ns) and return their host times (n,) ns.

        ``restart`` marks samples that begin a new epoch (from the decoder); the batch is split there.
        """
        if type(t_us) is not np.ndarray or t_us.dtype != np.int64:
            t_us = np.asarray(t_us, dtype=np.int64)
        if isinstance(r_ns, _SCALARS) or np.ndim(r_ns) == 0:   # one receive time for the read (the usual case)
            r0, r = float(r_ns), _NO_R
        else:
            r0, r = 0.0, np.require(np.broadcast_to(np.asarray(r_ns, dtype=np.float64), t_us.shape), np.float64,
                                    ["C", "W"])       # the kernel's one signature: writeable, contiguous
        if restart is not None and restart.any():
            cut = np.flatnonzero(restart)
            out = []
            start = 0
            for c in list(cut) + [len(t_us)]:
                if c > start:
                    out.append(self._update(t_us[start:c], r0, r[start:c] if len(r) else r))
                if c < len(t_us):
                    self.restart()
                start = c
            return np.concatenate(out) if out else np.zeros(0)
        return self._update(t_us, r0, r)

    def update_reads(self, t_us: np.ndarray, starts: np.ndarray, r_ns: np.ndarray) -> np.ndarray:
        """:meth:`update` over m reads at once, none beginning an epoch: read i is t_us[starts[i]:starts[i + 1]]
        (t_us (N,) int64, starts (m + 1,) int64) received at r_ns[i] (m,) ns. Returns the host times (N,)
        ns, bit for bit those of m calls of :meth:`update` (a replay's records: ``service.replay``). Compiled,
        one call (``kernels.align_reads``) runs until a read closes a window, whose fit is this method's;
        else the calls themselves, its reference."""
        n_reads = len(starts) - 1
        host = np.empty(len(t_us))
        if not self.compiled:
            for i in range(n_reads):
                a, b = int(starts[i]), int(starts[i + 1])
                host[a:b] = self.update(t_us[a:b], int(r_ns[i]))
            return host
        t_us = self._arg(t_us, np.int64)
        starts = self._arg(starts, np.int64)
        r0s = self._arg(r_ns)
        longest = int(np.diff(starts).max()) if n_reads else 0     # a read closes at most one window a sample
        if len(self._closed) <= longest:
            self._closed = np.empty((2 * longest + 2, 2))
        tdev, late, res = np.empty(len(t_us)), np.empty(n_reads), np.zeros(1, dtype=np.int64)
        st = self._st
        j = 0
        while j < n_reads:
            j = self._reads(t_us, starts, r0s, j, st, self._win_ns, self._slew, self._closed, tdev, host, late, res)
            if j < n_reads:                       # a window closed, or no line yet: the fit, then the map
                a, b = int(starts[j]), int(starts[j + 1])
                self._closed_fit_map(int(res[0]), self._closed, tdev[a:b], float(r0s[j]), _NO_R, host[a:b])
                late[j] = st[ST_LATE]
                j += 1
        late = late[~np.isnan(late)] / 1e6        # the arrival ring, as note_read after each read with samples
        n, L, i0 = len(late), len(self._arrival), self._arrival_i
        if n:
            keep = late[-L:]
            self._arrival[(i0 + n - len(keep) + np.arange(len(keep))) % L] = keep
            self._arrival_i = i0 + n
        return host

    def _update(self, t_us, r0: float, r: np.ndarray) -> np.ndarray:
        """One epoch's samples: t_us (n,) raw, received at r (n,) ns, or all at r0 when r is empty."""
        n = len(t_us)
        if n == 0:
            return np.zeros(0)
        st = self._st
        host = np.empty(n)
        win_ns, slew = self._win_ns, self._slew
        if self.compiled:
            if len(self._tdev) < n:           # scratch for the kernel, kept between reads
                self._tdev, self._closed = np.empty(2 * n), np.empty((2 * n, 2))
            tdev, closed = self._tdev[:n], self._closed
            k = self._feed(self._arg(t_us, np.int64), r0, r, st, win_ns, slew, closed, tdev, host)
        else:
            tdev, closed = self._scan(t_us, r0, r, win_ns)
            k = len(closed)
        if k or not self._fitted:              # a window closed, or no line yet: fit, then map
            self._closed_fit_map(k, closed, tdev, r0, r, host)
        elif not self.compiled:
            self._map(tdev, r0, r, st, slew, host)
        self.note_read()
        return host

    def _closed_fit_map(self, k: int, closed, tdev, r0: float, r: np.ndarray, host: np.ndarray) -> None:
        for i in range(k):
            self._close(closed[i][0], closed[i][1])
        self._fit()
        (self._kmap if self.compiled else self._map)(tdev, r0, r, self._st, self._slew, host)

    # --- for kernels.read_rows (BinaryDecoder.feed_rows), which does update's part up to the fit
    def kernel_state(self, n: int) -> tuple:
        """(state, window ns, slew rate, closed (>= n, 2), tdev (>= n,)): align_feed's arguments for a read
        of up to n samples (the scratch kept between reads)."""
        if len(self._tdev) < n:
            self._tdev, self._closed = np.empty(2 * n), np.empty((2 * n, 2))
        return self._st, self._win_ns, self._slew, self._closed, self._tdev

    def after_feed(self, k: int, tdev: np.ndarray, r0: float, host: np.ndarray) -> None:
        """After align_feed closed ``k`` windows of a read (device times tdev (n,) ns, received at r0):
        their minima kept, the line fitted, the read mapped into host (n,), as :meth:`update` does."""
        self._closed_fit_map(k, self._closed, tdev, r0, _NO_R, host)

    def note_read(self) -> None:
        """The arrival delay of the read just mapped, into the quantiles' ring."""
        self._arrival[self._arrival_i % len(self._arrival)] = self._st[ST_LATE] / 1e6
        self._arrival_i += 1

    @property
    def offset_ns(self) -> float:
        """Host minus device time at the newest mapped sample, ns (0 before any)."""
        st = self._st
        return 0.0 if np.isnan(st[ST_PREV_TD]) else float(st[ST_LAST_HOST] - st[ST_PREV_TD])

    # the reference of kernels.align (plain Python per sample: a read carries a few samples, where numpy's
    # per-call cost dominates)
    def _scan(self, t_us, r0: float, r: np.ndarray, win_ns: float) -> tuple[list[float], list[tuple]]:
        """Device times (ns) of the samples, and the (time, minimum) of each window they close."""
        st = self._st
        n = len(t_us)
        tl = t_us.tolist()
        rl = r.tolist() if len(r) else [r0] * n
        tdev = [0.0] * n
        closed = []
        last_raw, wraps, win, win_min, win_t = st[ST_LAST_RAW:ST_WIN_T + 1].tolist()
        last_raw = None if last_raw != last_raw else int(last_raw)       # NaN: none yet
        wraps = int(wraps)
        win = None if win != win else win
        for i in range(n):
            raw = tl[i]
            if last_raw is not None and raw - last_raw < -(WRAP_US // 2):
                wraps += 1
            last_raw = raw
            td = float(raw + wraps * WRAP_US) * 1e3
            tdev[i] = td
            y = rl[i] - td
            w = float(td // win_ns)
            if win is None or w > win:
                if win is not None:
                    closed.append((win_t, win_min))
                win = w
                win_min = np.inf
            if w == win and y < win_min:
                win_min = y
                win_t = td
        st[ST_LAST_RAW:ST_WIN_T + 1] = (last_raw, wraps, win, win_min, win_t)
        return tdev, closed

    @staticmethod
    def _map(tdev, r0: float, r: np.ndarray, st: np.ndarray, slew: float, host: np.ndarray) -> None:
        """kernels.align_map's reference: host instants from the fitted line and its slewing correction."""
        n = len(tdev)
        rl = r.tolist() if len(r) else [r0] * n
        a, d, tref, last, corr, prev = st[ST_A:ST_PREV_TD + 1].tolist()
        late = 0.0
        for i in range(n):
            td = tdev[i]
            if corr != 0.0:
                step = slew * (td - prev)
                corr = corr - step if corr > step else (corr + step if corr < -step else 0.0)
            prev = td
            h = td + a + d * (td - tref) + corr
            if h > rl[i]:       # a sample cannot be taken after it was received
                h = rl[i]
            if h < last:
                h = last
            host[i] = last = h
            if rl[i] - h > late:
                late = rl[i] - h
        st[ST_LAST_HOST:ST_LATE + 1] = (last, corr, prev, late)

    def _close(self, t: float, y: float) -> None:
        self._pts_t.append(float(t))
        self._pts_y.append(float(y))
        if len(self._pts_t) > self.p.history:
            del self._pts_t[0], self._pts_y[0]

    def _fit(self):
        st = self._st
        win_t, win_min = float(st[ST_WIN_T]), float(st[ST_WIN_MIN])
        t = np.array(self._pts_t + ([win_t] if np.isfinite(win_min) else []))
        y = np.array(self._pts_y + ([win_min] if np.isfinite(win_min) else []))
        self.points = len(t)
        self.span_s = float(t[-1] - t[0]) * 1e-9 if len(t) else 0.0
        if len(t) == 0:
            return
        a0, d0, tref0, prev = float(st[ST_A]), float(st[ST_D]), float(st[ST_TREF]), float(st[ST_PREV_TD])
        old = None
        if not np.isnan(a0) and not np.isnan(prev):       # the mapping now, at the newest sample
            old = a0 + d0 * (prev - tref0) + float(st[ST_CORR])
        pr = self._prior
        own = pr is None or self.span_s >= pr[1]
        if not own:                         # the carried slope, the offset below every point
            d = pr[0]
            t_ref = float(t[-1])
            a = float(np.min(y - d * (t - t_ref)))
        elif len(self._pts_t) < self.p.min_points or self.span_s < self.p.drift_min_s:
            a, d, t_ref = float(y[-self.p.recent:].min()), 0.0, 0.0
        else:
            t = np.array(self._pts_t)
            y = np.array(self._pts_y)
            a, d, t_ref = lower_envelope_line(t, y, self._kline if self.compiled else None)
            # a crystal within spec drifts +-100 ppm: a steeper fit is noise over a short span
            lim = self.p.max_drift_ppm * 1e-6
            if abs(d) > lim:
                d = float(np.clip(d, -lim, lim))
                a = float(np.min(y - d * (t - t_ref)))
        st[ST_A], st[ST_D], st[ST_TREF] = a, d, t_ref
        self._fitted, self._own = True, own
        self.drift_ppm = -d * 1e6
        if old is not None:
            c = old - (a + d * (prev - t_ref))
            st[ST_CORR] = c if abs(c) <= self.p.slew_max_ms * 1e6 else 0.0


def percentiles(a: np.ndarray, qs) -> list[float]:
    """``np.percentile(a, qs).tolist()`` (its default, linear method) to the bit, from one partition of a
    (n,) (no NaN): a sixth of its cost (17 against 103 us for two quantiles of 2048 values)."""
    n = len(a)
    spec, ks = [], set()
    for q in qs:
        v = (n - 1) * (q / 100)                  # numpy's virtual index, then its neighbours and weight
        lo = math.floor(v)
        if v >= n - 1:
            lo = hi = n - 1
        else:
            hi = lo + 1
        spec.append((lo, hi, v - lo))
        ks.update((lo, hi))
    p = np.partition(a, sorted(ks))
    out = []
    for lo, hi, g in spec:
        x, y = float(p[lo]), float(p[hi])
        d = y - x
        out.append(y - d * (1 - g) if g >= 0.5 else x + d * g)     # numpy's _lerp, both of its branches
    return out


def lower_envelope_line(t: np.ndarray, y: np.ndarray, kernel=None) -> tuple[float, float, float]:
    """The line below every point (t_i, y_i) that is closest to them in sum: the edge of their lower
    convex hull above the mean of t (a linear programme whose optimum is that edge).

    Returns (a, d, t_ref) with line(t) = a + d (t - t_ref). Points must be sorted by t. ``kernel``:
    ``kernels.envelope_line``, which finds the same edge compiled (this is its reference).
    """
    t_ref = float(t.mean())
    tt = t - t_ref
    if kernel is not None:
        out = np.empty(2)
        kernel(tt, np.ascontiguousarray(y, dtype=np.float64), out)
        return float(out[0]), float(out[1]), t_ref
    if len(tt) > 2:    # no point above the chord from the first to the last is a vertex: the chain skips them
        keep = (tt[-1] - tt[0]) * (y - y[0]) - (y[-1] - y[0]) * (tt - tt[0]) <= 0.0
        keep[0] = keep[-1] = True
        tt, y = tt[keep], y[keep]
    tt, y = tt.tolist(), np.asarray(y, dtype=np.float64).tolist()   # Python floats: the loop's arithmetic
    hull: list[int] = []
    for i in range(len(tt)):   # Andrew's monotone chain, lower half
        while len(hull) >= 2:
            o, a = hull[-2], hull[-1]
            cross = (tt[a] - tt[o]) * (y[i] - y[o]) - (y[a] - y[o]) * (tt[i] - tt[o])
            if cross <= 0:
                hull.pop()
            else:
                break
        hull.append(i)
    if len(hull) == 1:
        return float(y[hull[0]]), 0.0, t_ref
    a, b = hull[-2], hull[-1]
    for lo, hi in zip(hull[:-1], hull[1:]):
        if tt[hi] >= 0.0:
            a, b = lo, hi
            break
    d = (y[b] - y[a]) / (tt[b] - tt[a]) if tt[b] != tt[a] else 0.0
    return float(y[a] - d * tt[a]), float(d), t_ref


@dataclass
class AutoDelayParams:
    """Tunables of :class:`AutoDelay` (``loop.delay_ms = "auto"``)."""

    quantile: float = 99.9       # of each ISP's arrival delays the delay covers, %
    margin_ms: float = 0.5       # on top: the reader's own hand-over and the tick's wake-up
    min_ms: float = 1.0
    max_ms: float = 4.0          # beyond it the gyro predicts (loop.delay_max_ms; bench/bench_latency.py)
    start_ms: float = 4.0        # until every ISP has been measured
    up_per_tick: float = 0.5     # the delay grows by at most this share of a period per tick, and ...
    down_per_tick: float = 0.02  # ... shrinks by at most this: the instants ticks describe still advance


class AutoDelay:
    """The loop's delay from what the clock aligners measure: the smallest that covers every ISP's arrival
    delays at ``quantile`` (plus the reader's hand-over ``extra_ms``), but at most ``max_ms``, followed as
    it changes. Samples later than the delay are not waited for: the tracker propagates each segment from
    its newest sample to the instant with its gyro, and consumes the late ones at the next tick. The delay
    moves towards its target by a bounded step per tick, so that the instants successive ticks describe
    (deadline - delay) always advance: a delay that has to grow grows within a few ticks, one that may
    shrink shrinks over a second or so. Times in ns unless named otherwise; pure (the loop calls it)."""

    def __init__(self, period_ns: int, params: AutoDelayParams = AutoDelayParams()):
        self.p = params
        self.period_ns = period_ns
        self.delay_ns = int(params.start_ms * 1e6)
        self.target_ns = self.delay_ns
        self.measured = False

    def set_target(self, arrivals_ms, extra_ms: float = 0.0) -> int:
        """``arrivals_ms``: each ISP's arrival delay at ``quantile`` (None where not measured yet; those
        wait for the start value unless every ISP is measured). Returns the target, ns."""
        known = [a for a in arrivals_ms if a is not None and np.isfinite(a)]
        p = self.p
        if not known or len(known) < len(arrivals_ms):
            ms = max([p.start_ms] + known)
        else:
            ms = max(known)
            self.measured = True
        ms = min(max(ms + p.margin_ms + extra_ms, p.min_ms), p.max_ms)
        self.target_ns = int(ms * 1e6)
        return self.target_ns

    def step(self) -> int:
        """One tick: the delay moved towards the target; returns it, ns."""
        d, t = self.delay_ns, self.target_ns
        if t > d:
            d = min(t, d + int(self.p.up_per_tick * self.period_ns))
        elif t < d:
            d = max(t, d - int(self.p.down_per_tick * self.period_ns))
        self.delay_ns = d
        return d
