"""The per-tick pipeline, pure: samples in, one frame per tick out.

:class:`Tracker` owns the per-segment filters, the body model and the mounting calibration. The daemon
hands it each segment's samples (host times, gyro, acc, mag) and calls :meth:`Tracker.tick` with the
instant the tick describes. Every filter consumes its samples up to that instant in device-time order
(batched over segments in "rounds": the k-th pending sample of every segment that has one), is
propagated to exactly that instant with its last gyro sample, and the body's joint angles and positions
are computed for all segments at once.

Multi-rate (``correct_hz`` below the loop rate): every tick still takes every sample up to its instant
and carries each segment's orientation through their gyro readings (``transition``, a few rotations), but
the Kalman correction runs every ``hold = round(loop_hz / correct_hz)`` ticks, over all the samples held
since the last one (one ``update_many`` step). The filter's state is then exactly that of a loop at the
correction rate, while each frame still reflects the newest gyro sample, at a fraction of the cost.

A segment with no sample for ``timeout_ns`` is invalid in that frame and holds its last pose. The same
inputs give the same frames, bit for bit (replay).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from isptrack import fusion
from isptrack.body import BodyModel, CalibrationError, MountCalibration, Pose, calibrate_npose
from isptrack.fusion.zhu2004 import Zhu2004Params


@dataclass
class TickResult:
    tick: int
    t_ns: int                   # host monotonic instant the frame describes
    pose: Pose
    valid: np.ndarray           # (S,) bool
    flags: np.ndarray           # (S,) uint8 fusion flags (FLAG_ACC, FLAG_MAG, FLAG_FADING)
    consumed: np.ndarray        # (S,) samples consumed this tick
    last_ns: np.ndarray         # (S,) host time of each segment's newest consumed sample (-1: none)


@dataclass
class _Window:
    """Ring of the last n ticks' sensor orientations and gyro, for N-pose calibration."""

    n: int
    s: int
    R: np.ndarray = field(init=False)
    w: np.ndarray = field(init=False)
    k: int = 0

    def __post_init__(self):
        self.R = np.full((self.n, self.s, 3, 3), np.nan)
        self.w = np.zeros((self.n, self.s, 3))

    def push(self, R, w):
        i = self.k % self.n
        self.R[i] = R
        self.w[i] = w
        self.k += 1

    def full(self) -> bool:
        return self.k >= self.n


class Tracker:
    """Fusion + body model for the configured segments (model order)."""

    def __init__(self, segments: list[str], method: str = "zhu2004_fading", rate_hz: float = 100.0,
                 timeout_s: float = 0.25, params: Zhu2004Params | None = None,
                 body: BodyModel | None = None, calibration: MountCalibration | None = None,
                 still_s: float = 1.0, loop_hz: float = 100.0, reference: str = "lower_trunk",
                 batched: bool = True, correct_hz: float | None = None):
        self._args = dict(method=method, rate_hz=rate_hz, timeout_s=timeout_s, params=params, body=body,
                          still_s=still_s, loop_hz=loop_hz, reference=reference, batched=batched,
                          correct_hz=correct_hz)
        self.segments = list(segments)
        self.S = len(self.segments)
        self.filter = fusion.make_filter(method, self.S, params, rate_hz)
        self.body = body or BodyModel(self.segments)
        self.calibration = calibration or MountCalibration.identity(self.segments)
        self.calibrated = calibration is not None
        self.timeout_ns = int(timeout_s * 1e9)
        self.reference = reference
        self.batched = batched      # several samples of a segment in one tick: one Kalman step (update_many)
        self.tick_no = 0
        self.last_ns = np.full(self.S, -1, dtype=np.int64)
        self.last_R = np.repeat(np.eye(3)[None], self.S, axis=0)   # last valid segment orientation
        self.window = _Window(max(2, int(round(still_s * loop_hz))), self.S)
        # queued samples: segment i's are _pend[i, _p0[i]:_p1[i]]
        self._pend = np.zeros((self.S, 256, 10))
        self._p0 = np.zeros(self.S, dtype=np.int64)
        self._p1 = np.zeros(self.S, dtype=np.int64)
        self._ar = np.arange(256)
        self._seg = np.arange(self.S)
        self._zeros = np.zeros(self.S, dtype=np.int64)
        self.gyr = np.zeros((self.S, 3))        # each segment's newest gyro sample taken, rad/s
        # multi-rate fusion: the Kalman correction every ``hold`` ticks, the gyro prediction every tick
        self.hold = 1
        if correct_hz and hasattr(self.filter, "transition") and batched:
            self.hold = max(1, int(round(loop_hz / correct_hz)))
        self._held: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._pre: np.ndarray | None = None     # transition of the held samples (S, 3, 3)
        self._pre_gyr = self.gyr                # the gyro sample before the next to be held

    def push(self, i: int, rows: np.ndarray) -> None:
        """Queue samples of segment ``i``: rows (n, 10) = [t_host_ns, gyr xyz, acc xyz, mag xyz]."""
        n = len(rows)
        if n:
            self._room(n)
            e = int(self._p1[i])
            self._pend[i, e:e + n] = rows
            self._p1[i] = e + n

    def push_many(self, rows: np.ndarray, counts: np.ndarray) -> None:
        """Queue samples of every segment at once: rows (S, K, 10) as :meth:`push`'s, of which the first
        counts[i] (S,) of segment i are samples (the rest is padding)."""
        K = rows.shape[1]
        if K == 0:
            return
        self._room(K)
        if (counts == K).all():
            self._pend[self._seg[:, None], self._p1[:, None] + self._ar[:K]] = rows
        else:
            si, ki = np.nonzero(self._ar[:K] < counts[:, None])
            self._pend[si, self._p1[si] + ki] = rows[si, ki]
        self._p1 += counts

    def pending(self) -> int:
        """Samples queued and not yet taken by a tick, over all segments."""
        return int((self._p1 - self._p0).sum())

    def _room(self, n: int) -> None:
        """Make room for n more rows in every segment's queue: move the queues to the front, or grow."""
        cap = self._pend.shape[1]
        if int(self._p1.max()) + n <= cap:
            return
        L = int((self._p1 - self._p0).max())
        if L + n > cap:                       # grow: the loop fell behind or the delay is long
            cap = max(2 * cap, L + n)
            self._ar = np.arange(cap)
        idx = np.minimum(self._p0[:, None] + self._ar[:L], self._pend.shape[1] - 1)
        moved = self._pend[self._seg[:, None], idx]
        if cap != self._pend.shape[1]:
            self._pend = np.zeros((self.S, cap, 10))
        self._pend[:, :L] = moved
        self._p1 -= self._p0
        self._p0[:] = 0

    def _take(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Queued samples up to t_ns (each segment's in order, up to its first later one) as a padded
        (S, K, 10) array (zeros past each count) and counts (S,)."""
        n = self._p1 - self._p0
        K = int(n.max()) if self.S else 0
        if K == 0:
            return np.zeros((self.S, 0, 10)), self._zeros
        ar = self._ar[:K]
        idx = np.minimum(self._p0[:, None] + ar, self._pend.shape[1] - 1)
        win = self._pend[self._seg[:, None], idx]                       # (S, K, 10), a copy
        ok = (ar < n[:, None]) & (win[:, :, 0] <= t_ns)
        counts = np.where(ok.all(1), K, np.argmin(ok, axis=1))          # up to the first sample not due
        Kc = int(counts.max())
        rows = win[:, :Kc]
        if Kc and not (counts == Kc).all():
            rows[ar[:Kc] >= counts[:, None]] = 0.0
        self._p0 += counts
        return rows, counts

    def _intervals(self, rows: np.ndarray, counts: np.ndarray) -> np.ndarray:
        """Each taken sample's interval since the segment's previous one (S, K), s; advances ``last_ns``."""
        if rows.shape[1] == 0:
            return np.zeros((self.S, 0))
        t = rows[:, :, 0]
        prev = np.concatenate([self.last_ns.astype(np.float64)[:, None], t[:, :-1]], axis=1)
        dt = np.clip(np.where(prev >= 0, (t - prev) * 1e-9, 0.0), 1e-6, 1.0)
        last = t[self._seg, np.maximum(counts - 1, 0)].astype(np.int64)
        have = counts > 0
        self.last_ns = np.where(have, last, self.last_ns)
        self.gyr = np.where(have[:, None], rows[self._seg, np.maximum(counts - 1, 0), 1:4], self.gyr)
        return dt

    def _update(self, rows: np.ndarray, dt: np.ndarray, counts: np.ndarray) -> None:
        """The filter's Kalman steps over taken samples: one per segment (update_many), or one per sample."""
        f = self.filter
        K = rows.shape[1]
        if K > 1 and self.batched and hasattr(f, "update_many"):
            # several samples per segment: one Kalman step each (gyro integrated exactly)
            f.update_many(rows[:, :, 1:4], rows[:, :, 4:7], rows[:, :, 7:10], dt, counts)
            return
        for r in range(K):
            x = rows[:, r]
            f.update(x[:, 1:4], x[:, 4:7], x[:, 7:10], dt[:, r], counts > r)

    def _merge_held(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The samples held since the last correction as one padded (S, K, 10) array, intervals, counts."""
        held = [h for h in self._held if h[0].shape[1]]
        self._held = []
        if len(held) <= 1:
            return held[0] if held else (np.zeros((self.S, 0, 10)), np.zeros((self.S, 0)), self._zeros)
        counts = sum(h[2] for h in held)
        K = int(counts.max())
        rows, dts = np.zeros((self.S, K, 10)), np.ones((self.S, K))
        off = np.zeros(self.S, dtype=np.int64)
        for r, dt, c in held:
            si, ki = np.nonzero(np.arange(r.shape[1])[None, :] < c[:, None])
            rows[si, off[si] + ki] = r[si, ki]
            dts[si, off[si] + ki] = dt[si, ki]
            off += c
        return rows, dts, counts

    def tick(self, t_ns: int) -> TickResult:
        """Advance every segment to host instant ``t_ns`` and compute the body there."""
        t_ns = int(t_ns)
        rows, counts = self._take(t_ns)
        f = self.filter
        dt = self._intervals(rows, counts)
        if self.hold > 1:
            # multi-rate: the gyro carries every segment through every sample up to the instant each tick;
            # the Kalman correction runs every ``hold`` ticks over the samples held since the last one
            self._held.append((rows, dt, counts))
            if (self.tick_no + 1) % self.hold == 0:
                self._update(*self._merge_held())
                self._pre = None
            elif rows.shape[1]:
                C = f.transition(rows[:, :, 1:4], dt, counts, self._pre_gyr)
                self._pre = C if self._pre is None else C @ self._pre
                self._pre_gyr = self.gyr
        else:
            self._update(rows, dt, counts)
        if self._pre is None:
            self._pre_gyr = self.gyr
        have = self.last_ns >= 0
        age = np.where(have, t_ns - self.last_ns, np.iinfo(np.int64).max)
        valid = have & (age <= self.timeout_ns) & f.initialised
        ahead = np.where(valid, age * 1e-9, 0.0)
        R_ws = f.matrix(ahead, self._pre, self.gyr)
        R_seg = self.calibration.apply(R_ws)
        R_seg = np.where(valid[:, None, None], R_seg, self.last_R)
        self.last_R = R_seg
        self.window.push(np.where(valid[:, None, None], R_ws, np.nan), self.gyr)
        pose = self.body.pose(R_seg)
        res = TickResult(self.tick_no, t_ns, pose, valid, f.flags.copy(), counts, self.last_ns.copy())
        self.tick_no += 1
        return res

    def warm_up(self) -> None:
        """Run a twin of this tracker (same segments, method and rates; this one untouched) over a few ticks
        of still synthetic samples, one and several per tick, so that the compiled kernels
        (isptrack.kernels) are compiled, or loaded from their cache, before the first real tick."""
        twin = Tracker(self.segments, **self._args)
        rows = np.zeros((self.S, 3, 10))
        rows[:, :, 6], rows[:, :, 8], rows[:, :, 9] = 9.80665, 21.0, -45.0
        t = 1_000_000
        for k in range(2 * twin.hold + 2):
            n = 1 + k % 3
            rows[:, :n, 0] = t + np.arange(1, n + 1) * 1_000_000
            twin.push_many(rows[:, :n], np.full(self.S, n))
            t += n * 1_000_000
            twin.tick(t)

    def calibrate(self, heading_rad: float | None = None, pose: str = "npose") -> MountCalibration:
        """N-pose calibration from the last ``still_s`` of ticks; raises CalibrationError with a reason."""
        if not self.window.full():
            raise CalibrationError("not enough data yet: wait until every ISP has streamed for a moment")
        missing = [s for s, ok in zip(self.segments, np.isfinite(self.window.R).all(axis=(0, 2, 3))) if not ok]
        if missing:
            raise CalibrationError(f"ISP missing or late: {', '.join(missing)}")
        cal = calibrate_npose(self.segments, self.window.R, self.window.w, reference=self.reference,
                              heading_rad=heading_rad, pose=pose)
        self.calibration = cal
        self.calibrated = True
        return cal

