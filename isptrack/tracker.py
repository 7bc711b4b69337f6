"""The per-tick pipeline, pure: samples in, one frame per tick out.

:class:`Tracker` owns the per-segment filters, the body model and the mounting calibration. The daemon
hands it each segment's samples (host times, gyro, acc, mag) and calls :meth:`Tracker.tick` with the
instant the tick describes. Every filter consumes its samples up to that instant in device-time order
(batched over segments in "rounds": the k-th pending sample of every segment that has one), is
propagated to exactly that instant with its last gyro sample, and the body's joint angles and positions
are computed for all segments at once. A segment with no sample for ``timeout_ns`` is invalid in that
frame and holds its last pose. The same inputs give the same frames, bit for bit (replay).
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
                 batched: bool = True):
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
        self._pending: list[list[np.ndarray]] = [[] for _ in range(self.S)]

    def push(self, i: int, rows: np.ndarray) -> None:
        """Queue samples of segment ``i``: rows (n, 10) = [t_host_ns, gyr xyz, acc xyz, mag xyz]."""
        if len(rows):
            self._pending[i].append(rows)

    def _take(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """Pending samples up to t_ns as a padded (S, K, 10) array and counts (S,)."""
        per = []
        counts = np.zeros(self.S, dtype=np.int64)
        for i, chunks in enumerate(self._pending):
            if not chunks:
                per.append(None)
                continue
            rows = chunks[0] if len(chunks) == 1 else np.concatenate(chunks)
            k = int(np.searchsorted(rows[:, 0], t_ns, side="right"))
            per.append(rows[:k])
            counts[i] = k
            self._pending[i] = [rows[k:]] if k < len(rows) else []
        K = int(counts.max()) if self.S else 0
        out = np.zeros((self.S, K, 10))
        for i, rows in enumerate(per):
            if rows is not None and len(rows):
                out[i, :len(rows)] = rows
        return out, counts

    def tick(self, t_ns: int) -> TickResult:
        """Advance every segment to host instant ``t_ns`` and compute the body there."""
        t_ns = int(t_ns)
        rows, counts = self._take(t_ns)
        f = self.filter
        K = rows.shape[1]
        if K > 1 and self.batched and hasattr(f, "update_many"):
            # several samples per segment this tick: one Kalman step each (gyro integrated exactly)
            t = rows[:, :, 0]
            prev = np.concatenate([self.last_ns.astype(np.float64)[:, None], t[:, :-1]], axis=1)
            dt = np.clip(np.where(prev >= 0, (t - prev) * 1e-9, 0.0), 1e-6, 1.0)
            f.update_many(rows[:, :, 1:4], rows[:, :, 4:7], rows[:, :, 7:10], dt, counts)
            have = counts > 0
            last = t[np.arange(self.S), np.maximum(counts - 1, 0)].astype(np.int64)
            self.last_ns = np.where(have, last, self.last_ns)
            K = 0
        for r in range(K):
            m = counts > r
            x = rows[:, r]
            t = x[:, 0]
            prev = self.last_ns.astype(np.float64)
            dt = np.where(prev >= 0, (t - prev) * 1e-9, 0.0)
            dt = np.clip(dt, 1e-6, 1.0)
            f.update(x[:, 1:4], x[:, 4:7], x[:, 7:10], dt, m)
            self.last_ns = np.where(m, t.astype(np.int64), self.last_ns)
        have = self.last_ns >= 0
        age = np.where(have, t_ns - self.last_ns, np.iinfo(np.int64).max)
        valid = have & (age <= self.timeout_ns) & f.initialised
        ahead = np.where(valid, age * 1e-9, 0.0)
        R_ws = f.matrix(ahead)
        R_seg = self.calibration.apply(R_ws)
        R_seg = np.where(valid[:, None, None], R_seg, self.last_R)
        self.last_R = R_seg
        self.window.push(np.where(valid[:, None, None], R_ws, np.nan), f.last_gyr)
        pose = self.body.pose(R_seg)
        res = TickResult(self.tick_no, t_ns, pose, valid, f.flags.copy(), counts, self.last_ns.copy())
        self.tick_no += 1
        return res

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

