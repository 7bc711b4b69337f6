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

from isptrack import fusion, kernels
from isptrack import rotations as rot
from isptrack.body import BodyModel, CalibrationError, MountCalibration, Pose, calibrate_npose
from isptrack.functional import HINGES as HINGES_SIGNED
from isptrack.functional import JOINTS, AxisStats, FunctionalParams, FunctionalResult
from isptrack.fusion.zhu2004 import Zhu2004, Zhu2004Params
from isptrack.locomotion import AccelAid, Locomotion, LocomotionParams
from isptrack.rows import ACC, GYR, MAG, WIDTH, T

MAX_STEP = 32          # samples per segment in one Kalman step at most (320 ms at 100 Hz, 32 ms at 1 kHz)
FLAG_RECOVERING = 8    # the filter lost track (gyro saturated, or disagreed with acc/mag) and is recovering
FLAG_MOUNT_UNCERTAIN = 16   # the pack's turn about its segment's long axis is not yet confirmed by motion
FLAG_HEADING_HELD = 32      # the segment's heading is held by its joints (its magnetometer is disturbed)
FLAG_HEADING_UNKNOWN = 64   # the body's heading from motion is not yet known (functional online, since the
                            # N-pose): the frame may turn about the segments' long axes when it is found
HEADING_SETTLED_DEG = 5.0   # the heading from motion is found once HEADING_SETTLED_FITS refits in a row
HEADING_SETTLED_FITS = 4    # agree within this
HEADING_CONFIDENCE = 0.5   # ... from hinges excited this much (1: FunctionalParams.full_excitation)
HEADING_SEARCH_S = 0.25     # until then, a refit this often (later every FunctionalParams.update_s)
HEADING_LAND_DPS = 180.0    # when it is found, the correction is blended in at this rate (a 180 deg turn
                            # in 1 s, still flagged), never as a jump of every joint's axes
HEADING_RATE_DPS = 0.5      # once known and landed, a segment's turn follows later refits this fast, or
HEADING_FOLLOW_DEG = 10.0   # where they differ by more than this in HEADING_FOLLOW_FITS refits in a row (a
HEADING_FOLLOW_FITS = 2     # passing misfit is not followed fast)
HEADING_FOLLOW_S = 2.0      # with this time constant (a blend, not a jump)
RECOVER_AFTER_S = 0.03  # a lost segment moving recovers this long after its gyro's last saturated sample
FUNCTIONAL_HZ = 50.0   # rate at which ticks feed the functional calibration's statistics
_NEVER = np.iinfo(np.int64).max   # the age of a segment without a sample (np.iinfo costs microseconds a call)


@dataclass
class TickResult:
    tick: int
    t_ns: int                   # host monotonic instant the frame describes
    pose: Pose
    valid: np.ndarray           # (S,) bool
    flags: np.ndarray           # (S,) uint8 fusion flags (FLAG_ACC, FLAG_MAG, FLAG_FADING)
    consumed: np.ndarray        # (S,) samples consumed this tick
    last_ns: np.ndarray         # (S,) host time of each segment's newest consumed sample (-1: none)
    contact: np.ndarray | None = None       # (2,) bool, foot_r and foot_l on the floor (None: no feet)
    contact_conf: np.ndarray | None = None  # (2,) 0..1
    com: np.ndarray | None = None           # (3,) centre of mass, world, m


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
                 batched: bool = True, correct_hz: float | None = None, functional: str = "online",
                 functional_params: FunctionalParams | None = None, gyr_range_rps=32.767,
                 recover_deg: float = 10.0, recover_s: float = 0.5, hold_heading: bool = True,
                 compiled: bool | None = None, locomotion: str | None = "contacts",
                 locomotion_params: LocomotionParams | None = None, accel_aid: bool = True):
        self._args = dict(method=method, rate_hz=rate_hz, timeout_s=timeout_s, params=params, body=body,
                          still_s=still_s, loop_hz=loop_hz, reference=reference, batched=batched,
                          correct_hz=correct_hz, functional=functional, functional_params=functional_params,
                          gyr_range_rps=gyr_range_rps, recover_deg=recover_deg, recover_s=recover_s,
                          hold_heading=hold_heading, compiled=compiled, locomotion=locomotion,
                          locomotion_params=locomotion_params, accel_aid=accel_aid)
        self.compiled = kernels.use(compiled)
        self.segments = list(segments)
        self.S = len(self.segments)
        self.filter = fusion.make_filter(method, self.S, params, rate_hz, self.compiled)
        self._orient_compiled = self.compiled and isinstance(self.filter, Zhu2004) and self.filter.compiled
        self.body = body or BodyModel(self.segments, compiled=self.compiled)
        self.calibration = calibration or MountCalibration.identity(self.segments)
        self.calibrated = calibration is not None
        self.timeout_ns = int(timeout_s * 1e9)
        self.reference = reference
        self.batched = batched      # several samples of a segment in one tick: one Kalman step (update_many)
        self.tick_no = 0
        self.last_ns = np.full(self.S, -1, dtype=np.int64)
        self.last_R = np.repeat(np.eye(3)[None], self.S, axis=0)   # last valid segment orientation
        self.window = _Window(max(2, int(round(still_s * loop_hz))), self.S)
        # queued samples of segment i: _pend[i, _p0[i]:_p1[i]]; those before _pp[i] were taken by ticks
        # between corrections (multi-rate) and wait for the next one; _last_f: the filter's newest sample
        self._pend = np.zeros((self.S, 256, WIDTH))
        self._p0 = np.zeros(self.S, dtype=np.int64)
        self._pp = np.zeros(self.S, dtype=np.int64)
        self._p1 = np.zeros(self.S, dtype=np.int64)
        self._last_f = np.full(self.S, -1, dtype=np.int64)
        self._ar = np.arange(256)
        self._seg = np.arange(self.S)
        self._zeros = np.zeros(self.S, dtype=np.int64)
        self.gyr = np.zeros((self.S, 3))        # each segment's newest gyro sample taken, rad/s
        # multi-rate fusion: the Kalman correction every ``hold`` ticks, the gyro prediction every tick
        self.hold = 1
        if correct_hz and hasattr(self.filter, "transition") and batched:
            self.hold = max(1, int(round(loop_hz / correct_hz)))
        self._pre: np.ndarray | None = None     # transition of the samples taken since the correction
        # functional calibration (isptrack.functional): hinge statistics in the N-pose calibration's frames,
        # fed every ``_fn_every`` ticks, refitted every ``update_s``
        if functional not in ("online", "off"):
            raise ValueError(f"functional must be 'online' or 'off', not {functional!r}")
        self.functional = functional
        self.hinges = AxisStats(self.segments, functional_params or FunctionalParams(), self.compiled)
        self.functional_result: FunctionalResult | None = None
        self._fn_every = max(1, int(round(loop_hz / FUNCTIONAL_HZ)))
        self._fn_dt = self._fn_every / loop_hz
        self._fn_fit_every = max(1, int(round(self.hinges.params.update_s * loop_hz)))
        self._fn_search_every = self._fn_every * max(1, int(round(HEADING_SEARCH_S * loop_hz / self._fn_every)))
        self._mount_flags = np.zeros(self.S, dtype=np.uint8)
        # the heading from motion: unknown (frames flagged) until refits settle, then followed slowly
        self.heading_known = False
        self._heading_fits: list[float] = []
        self._d_applied = np.zeros(self.S)   # the turns (S,) and heading correction applied, rad, and the
        self._h_applied = 0.0                # newest refit's, towards which they slew (_slew)
        self._d_target, self._h_target, self._conf_target = np.zeros(self.S), 0.0, np.zeros(self.S)
        self._slewing = False
        self._landing = False
        self._fn_info: dict | None = None
        self._fast = False
        self._big_fits = 0
        self._slew_rate = np.radians(HEADING_LAND_DPS)
        # the body through the room (isptrack.locomotion): contacts, the root's travel, centre of mass
        self.locomotion = (Locomotion(self.body, locomotion_params, locomotion, self.compiled) if locomotion is not None
                           else None)
        # the feet's rows (the body model's order is the tracker's): none unless both are there
        lo = self.locomotion
        self._feet = lo.feet.astype(np.int64) if lo is not None and lo.has_feet else np.zeros(0, dtype=np.int64)
        self._foot_gyr = np.full(2, np.nan)     # the tick's largest foot gyro rate, rad/s
        self._foot_acc = np.full(2, np.nan)     # and accelerometer departure from 1 g, m/s^2
        self._tick_s = 1.0 / loop_hz
        # the body's own acceleration from the root's path, taken out of every accelerometer before the
        # fusion (isptrack.locomotion.AccelAid), turned into each pack's frame with last tick's orientation
        self.aid = AccelAid() if accel_aid and self.locomotion is not None else None
        self._aid_R = None
        self.locomotion_errors = 0              # updates that raised (the state is reset; health shows it)
        self.locomotion_error: str | None = None
        self._set_mount_flags()
        # recovery after a lost track: a gyro sample at its range (saturated), or the filter's gravity more
        # than recover_deg from a quasi-static accelerometer for recover_s, restarts the segment's filter
        # from its accelerometer and magnetometer at the next quasi-static sample (bias kept)
        self.gyr_sat = 0.99 * np.broadcast_to(np.asarray(gyr_range_rps, dtype=float), (self.S,)).copy()
        self.recover_cos = np.cos(np.radians(recover_deg))
        self.recover_s = recover_s
        self._lost = np.zeros(self.S, dtype=bool)          # saturated: waiting for a sample to restart on
        self._disagree = np.zeros(self.S)                  # s of quasi-static disagreement so far
        self._quiet = np.zeros(self.S)                     # s quasi-static without a break
        self._since = np.zeros(self.S)                     # s of samples since the last full watch
        self._loop_hz = loop_hz
        # flags raised for a number of ticks: rows FLAG_RECOVERING, FLAG_HEADING_HELD; ticks left per segment
        self._timed_bits = np.array([FLAG_RECOVERING, FLAG_HEADING_HELD], dtype=np.uint8)[:, None]
        self._timed = np.zeros((2, self.S), dtype=np.int64)
        self._recover_ticks, self._held_ticks = self._timed      # views: each watch writes its own row
        self._timed_on = False            # whether any may be set: a Python bool, where _timed.any() costs 1 us
        self.recoveries = np.zeros(self.S, dtype=np.int64)
        self.recoveries_moving = np.zeros(self.S, dtype=np.int64)   # of them, without waiting for stillness
        # while lost: the saturated samples' signs per gyro axis (S, 3): the axis the gyro lost angle about,
        # and the time since the last saturated sample, s
        self._sat_axis = np.zeros((self.S, 3))
        self._since_sat = np.zeros(self.S)
        self._rest_reset = np.zeros(self.S, dtype=bool)   # recovered moving: start afresh at the next stillness
        # relative heading held by the knees: a pack whose field departs from the one it learned (a magnet
        # near the thigh) takes its heading from its hinge neighbour (their x axes coincide)
        idx = {s: i for i, s in enumerate(self.segments)}
        self._knees = np.array([(idx[p], idx[c]) for j, (p, c, _, _) in JOINTS.items()
                                if hold_heading and j.startswith("knee") and p in idx and c in idx],
                               dtype=int).reshape(-1, 2)
        self._field = np.full((self.S, 2), np.nan)           # learned field norm (uT) and dip (deg)
        self._mag_dist = np.zeros(self.S)                     # disturbance score, 0..1, low-passed
        self._turn = np.zeros(self.S)                         # the compiled hold's turns (scratch)
        self.heading_held = np.zeros(self.S)                  # s each segment's heading was held
        self.saturated = np.zeros(self.S, dtype=np.int64)  # saturated samples seen, per segment
        self._sat_n = np.zeros(self.S, dtype=np.int64)     # the compiled watch's scratch: this step's ...
        self._quasi_u8 = np.zeros(self.S, dtype=np.uint8)  # ... saturated samples, and quasi-static or not

    @classmethod
    def from_config(cls, cfg, calibration: MountCalibration | None = None, gyr_range_rps=32.767,
                    compiled: bool | None = None) -> "Tracker":
        """The tracker ``isptrackd`` runs for configuration ``cfg`` (an :class:`isptrack.config.Config`):
        its segments, body model, fusion, calibration and body-level features as configured. The daemon,
        the offline tools and the benches all build it here, so that they measure the same pipeline."""
        segs = cfg.segments()
        anchor = cfg.body.anchor
        body = BodyModel(segs, cfg.body.geometry(), root=cfg.body.root, clamp=cfg.body.clamp_limits,
                         anchor="stance_foot" if anchor == "stance_foot" else "fixed", compiled=compiled)
        # contacts and the centre of mass always; the root moves with the contacts unless it is held
        contacts = anchor == "contacts" and body.pin is None
        f = cfg.fusion
        kw = {k: v for k, v in (("gyr_noise_rps_rthz", f.gyr_noise_rps_rthz),
                                ("acc_noise_mps2_rthz", f.acc_noise_mps2_rthz),
                                ("mag_noise_ut_rthz", f.mag_noise_ut_rthz)) if v is not None}
        return cls(segs, f.method, rate_hz=100.0, timeout_s=cfg.loop.timeout_ms / 1e3,
                   params=fusion.make_params(f.method, **kw), body=body, calibration=calibration,
                   still_s=cfg.calibration.still_s, loop_hz=cfg.loop.rate_hz, correct_hz=f.correct_hz,
                   functional=cfg.calibration.functional, gyr_range_rps=gyr_range_rps,
                   locomotion="contacts" if contacts else "fixed",
                   locomotion_params=None if cfg.body.foot_lock else LocomotionParams(lock_max_m=0.0),
                   accel_aid=cfg.body.accel_aid and contacts, hold_heading=cfg.body.heading_hold,
                   recover_deg=f.recover_disagree_deg,
                   compiled=compiled)

    def push(self, i: int, rows: np.ndarray) -> None:
        """Queue samples of segment ``i``: rows (n, WIDTH) of isptrack.rows ([t_host_ns, gyr, acc, mag])."""
        n = len(rows)
        if n:
            self._room(n)
            e = int(self._p1[i])
            self._pend[i, e:e + n] = rows
            self._p1[i] = e + n

    def push_many(self, rows: np.ndarray, counts: np.ndarray) -> None:
        """Queue samples of every segment at once: rows (S, K, WIDTH) as :meth:`push`'s, of which the first
        counts[i] (S,) of segment i are samples (the rest is padding, however long: only counts are read)."""
        K = int(counts.max()) if len(counts) else 0
        if K == 0:
            return
        self._room(K)
        if self.compiled:
            kernels.queue_push(self._pend, self._p1, kernels.arg(rows), kernels.arg(counts, np.int64))
            return
        si, ki = np.nonzero(self._ar[:K] < counts[:, None])
        self._pend[si, self._p1[si] + ki] = rows[si, ki]
        self._p1 += counts

    def pending(self) -> int:
        """Samples queued and not yet taken by a tick, over all segments."""
        return int((self._p1 - self._pp).sum())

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
            self._pend = np.zeros((self.S, cap, WIDTH))
        self._pend[:, :L] = moved
        self._p1 -= self._p0
        self._pp -= self._p0
        self._p0[:] = 0

    def _take(self, start: np.ndarray, t_ns: int, prev_ns: np.ndarray):
        """Each segment's queued rows from ``start`` (S,) up to the first later than t_ns: a padded (S, K,
        10) array (zeros past each count), their intervals (S, K) s since the sample before (prev_ns (S,),
        the first's; -1: none) and counts (S,). Sets ``last_ns`` and ``gyr`` from the newest taken."""
        n = self._p1 - start
        Kmax = int(n.max()) if self.S else 0
        if self.compiled and Kmax:              # the kernel writes the padding too
            rows, dt, counts = np.empty((self.S, Kmax, WIDTH)), np.empty((self.S, Kmax)), np.empty(self.S, np.int64)
            K = kernels.queue_take(self._pend, kernels.arg(start, np.int64), self._p1, float(t_ns),
                                   kernels.arg(prev_ns, np.int64), rows, dt, counts, self.last_ns, self.gyr)
            if K == Kmax:
                return rows, dt, counts
            return np.ascontiguousarray(rows[:, :K]), dt[:, :K], counts     # contiguous: what the kernels take
        rows, dt = np.zeros((self.S, Kmax, WIDTH)), np.full((self.S, Kmax), 1e-6)   # padding: 1e-6 s, as clipped
        if Kmax == 0:
            return rows, dt, self._zeros
        ar = self._ar[:Kmax]
        idx = np.minimum(start[:, None] + ar, self._pend.shape[1] - 1)
        win = self._pend[self._seg[:, None], idx]                       # (S, K, WIDTH), a copy
        ok = (ar < n[:, None]) & (win[:, :, T] <= t_ns)
        counts = np.where(ok.all(1), Kmax, np.argmin(ok, axis=1))       # up to the first sample not due
        K = int(counts.max())
        rows = win[:, :K]
        rows[ar[:K] >= counts[:, None]] = 0.0
        if K == 0:
            return rows, dt[:, :0], counts
        t = rows[:, :, T]
        prev = np.concatenate([prev_ns.astype(np.float64)[:, None], t[:, :-1]], axis=1)
        dt = np.clip(np.where(prev >= 0, (t - prev) * 1e-9, 0.0), 1e-6, 1.0)
        have = counts > 0
        newest = rows[self._seg, np.maximum(counts - 1, 0)]
        self.last_ns = np.where(have, newest[:, T].astype(np.int64), self.last_ns)
        self.gyr = np.where(have[:, None], newest[:, GYR], self.gyr)
        return rows, dt, counts

    def _update(self, rows: np.ndarray, dt: np.ndarray, counts: np.ndarray) -> None:
        """The filter's Kalman steps over taken samples: one per segment (update_many), or one per sample."""
        f = self.filter
        K = rows.shape[1]
        if K > 1 and self.batched and hasattr(f, "update_many"):
            # several samples per segment: one Kalman step each (gyro integrated exactly), of at most
            # MAX_STEP samples, so that a backlog (the loop stalled) is not one step of seconds
            if K <= MAX_STEP and hasattr(f, "update_rows"):     # the usual case: one step from the rows
                f.update_rows(rows, dt, counts)
                return
            for a in range(0, K, MAX_STEP):
                b = min(K, a + MAX_STEP)
                c = np.clip(counts - a, 0, b - a)
                if c.any():
                    f.update_many(rows[:, a:b, GYR], rows[:, a:b, ACC], rows[:, a:b, MAG], dt[:, a:b], c)
            return
        for r in range(K):
            x = rows[:, r]
            f.update(x[:, GYR], x[:, ACC], x[:, MAG], dt[:, r], counts > r)

    def tick(self, t_ns: int) -> TickResult:
        """Advance every segment to host instant ``t_ns`` and compute the body there."""
        t_ns = int(t_ns)
        f = self.filter
        if self.hold > 1 and (self.tick_no + 1) % self.hold:
            # multi-rate, between corrections: the new samples only turn the orientation (their gyro); they
            # stay queued (from _p0) for the next correction
            gyr_before = self.gyr.copy()
            rows, dt, counts = self._take(self._pp, t_ns, self.last_ns)
            self._foot_energy(rows, counts)
            self._pp += counts
            if rows.shape[1]:
                C = f.transition(rows[:, :, GYR], dt, counts, gyr_before)
                self._pre = C if self._pre is None else C @ self._pre
            consumed = counts
        else:
            # a correction: the Kalman step over every sample since the last one, up to the instant
            rows, dt, counts = self._take(self._p0, t_ns, self._last_f)
            self._foot_energy(rows, counts)
            consumed = self._p0 + counts - self._pp
            self._p0 += counts
            self._pp[:] = self._p0
            self._last_f = self.last_ns.copy()
            if self.aid is not None and self.aid.weight > 0.0 and self._aid_R is not None and rows.shape[1]:
                rows[:, :, ACC] -= np.einsum("j,sjk->sk", self.aid.applied(), self._aid_R)[:, None, :]
            self._update(rows, dt, counts)
            self._pre = None
            if rows.shape[1]:
                self._watch(rows, dt, counts)
        if self._orient_compiled:               # the same in one call (kernels.zhu_tick_orientation)
            valid, R_ws, R_seg = np.empty(self.S, dtype=np.bool_), np.empty((self.S, 3, 3)), np.empty((self.S, 3, 3))
            a, pre = kernels.arg, self._pre
            win = self.window
            kernels.zhu_tick_orientation(f.x, a(self.gyr), self.last_ns, t_ns, self.timeout_ns,
                                         a(f.initialised, np.bool_), f._eye3_b if pre is None else a(pre),
                                         pre is not None, a(self.calibration.R_sensor_seg), self.last_R, valid,
                                         R_ws, R_seg, win.R[win.k % win.n])
            win.w[win.k % win.n] = self.gyr
            win.k += 1
        else:
            have = self.last_ns >= 0
            age = np.where(have, t_ns - self.last_ns, _NEVER)
            valid = have & (age <= self.timeout_ns) & f.initialised
            ahead = np.where(valid, age * 1e-9, 0.0)
            R_ws = f.matrix(ahead, self._pre, self.gyr)
            R_seg = np.where(valid[:, None, None], self.calibration.apply(R_ws), self.last_R)
            self.window.push(np.where(valid[:, None, None], R_ws, np.nan), self.gyr)
        self._aid_R = R_ws if self.aid is not None else None
        self.last_R = R_seg
        if self.functional == "online" and self.calibrated and self.tick_no % self._fn_every == 0:
            self.hinges.add_sensor(R_ws, self.calibration.npose_R_sensor_seg, self._fn_dt, valid)
            searching = not (self.heading_known or self._landing)
            if self.tick_no % (self._fn_search_every if searching else self._fn_fit_every) == 0:
                self.refine()
        if self._slewing and self.tick_no % self._fn_every == 0:
            self._slew(self._fn_dt)
        pose = self.body.pose(R_seg)
        flags = f.flags | self._mount_flags
        if self._timed_on:
            on = np.where(self._timed > 0, self._timed_bits, 0).astype(np.uint8)
            flags = flags | on[0] | on[1]
            np.maximum(self._timed - 1, 0, out=self._timed)
            self._timed_on = bool(self._timed.any())
        res = TickResult(self.tick_no, t_ns, pose, valid, flags, consumed, self.last_ns.copy())
        if self.locomotion is not None:
            try:
                shift, contact, conf = self.locomotion.update(pose.R_world_seg, pose.p_prox, self._foot_gyr,
                                                              self._foot_acc, self._tick_s)
            except Exception as e:     # the body's travel is an extra: it must never stop the poses
                self.locomotion_errors += 1
                self.locomotion_error = f"{type(e).__name__}: {e}"
                self.locomotion.reset()
            else:
                pose.p_prox += shift
                pose.p_dist += shift
                lock = self.locomotion.lock(pose.R_world_seg, pose.p_prox)
                if lock is not None:            # feet put back on their pins: the legs' pose again
                    pose = self.body.pose(lock[0])
                    shift = shift + lock[1]
                    pose.p_prox += shift
                    pose.p_dist += shift
                    res.pose = pose
                res.contact, res.contact_conf = contact, conf      # new arrays (Locomotion.update)
                res.com = self.locomotion.com(pose.R_world_seg, pose.p_prox)
                if self.aid is not None:
                    self.aid.update(self.locomotion, self.calibrated, self._tick_s)
        self.tick_no += 1
        return res

    def accel_aid_status(self) -> dict | None:
        """For health: how much of the body's acceleration is taken out (0..1) and that acceleration (world,
        m/s^2); None when the aid is off."""
        if self.aid is None:
            return None
        return {"weight": round(self.aid.weight, 3), "acc_mps2": [round(x, 3) for x in self.aid.acc]}

    def _foot_energy(self, rows: np.ndarray, counts: np.ndarray) -> None:
        """The feet's largest gyro rate and accelerometer departure from 1 g among this tick's samples
        (NaN for a foot without any), for contact detection."""
        if not len(self._feet):
            return
        if self.compiled:
            kernels.feet_scan(kernels.arg(rows), counts, self._feet, self._foot_gyr, self._foot_acc)
            return
        n = counts[self._feet]
        if not rows.shape[1] or not n.any():
            self._foot_gyr[:] = np.nan
            self._foot_acc[:] = np.nan
            return
        fr = rows[self._feet]
        ok = self._ar[:fr.shape[1]] < n[:, None]
        g = np.sqrt((fr[:, :, GYR] ** 2).sum(-1))
        a = np.abs(np.sqrt((fr[:, :, ACC] ** 2).sum(-1)) - 9.80665)
        self._foot_gyr[:] = np.where(n > 0, np.where(ok, g, 0.0).max(1), np.nan)
        self._foot_acc[:] = np.where(n > 0, np.where(ok, a, 0.0).max(1), np.nan)

    def _watch(self, rows: np.ndarray, dt: np.ndarray, counts: np.ndarray) -> None:
        """After a Kalman step: detect a lost track (saturated gyro samples in ``rows``, or the filter's
        gravity disagreeing with a quasi-static accelerometer) and restart those segments' filters; hold
        disturbed headings by the knees. Every step scans its samples for saturation and stillness; the
        rest (the filter's orientation, the field, the joints) runs at most every 20 ms, or at once when
        a lost segment may restart."""
        if self.compiled:                       # the same up to the gate, one call (kernels.watch_step)
            go = kernels.watch_step(kernels.arg(rows), counts, self.gyr_sat, dt.sum(1), self._sat_n,
                                    self._quasi_u8, self.saturated, self._lost, self._quiet, self._since)
            if go & 2:                          # saturated samples in this step
                self._note_saturation(rows, counts, self._sat_n > 0)
            if not go & 1:
                return
            have, quasi = counts > 0, self._quasi_u8.astype(bool)
        else:
            have = counts > 0
            valid_rows = self._ar[:rows.shape[1]] < counts[:, None]
            gyr_r, acc_r = rows[:, :, GYR], rows[:, :, ACC]
            sat_rows = (np.abs(gyr_r) >= self.gyr_sat[:, None, None]).any(-1) & valid_rows
            sat = sat_rows.any(1)
            if sat.any():
                self.saturated += sat_rows.sum(1)
                self._lost |= sat
                self._note_saturation(rows, counts, sat)
            # quasi-static: every sample of the step near 1 g and slowly turning; the restart waits for 0.1 s
            still = ((np.abs(np.sqrt((acc_r * acc_r).sum(-1)) - 9.80665) < 0.25) &
                     ((gyr_r * gyr_r).sum(-1) < 0.6**2))
            quasi = have & ~sat & (still | ~valid_rows).all(1)
            span = dt.sum(1)
            self._quiet = np.where(quasi, self._quiet + span, 0.0)
            self._since += span
            if self._since.max() < 0.02 and not (self._lost & quasi & (self._quiet >= 0.1)).any():
                return
        span, self._since = self._since, np.zeros(self.S)
        self._since_sat += span
        R_ws = None
        if len(self._knees) and hasattr(self.filter, "turn_heading"):
            R_ws = self._hold_heading(rows, span, counts, have)
        if self._lost.any() and hasattr(self.filter, "turn_sensor"):
            moving = self._lost & (self._since_sat >= RECOVER_AFTER_S) & ~quasi & self.filter.initialised & have
            if moving.any():
                self._recover_moving(moving, rows, counts)
        if not quasi.any():
            return
        f = self.filter
        n = np.maximum(counts, 1)[:, None]
        valid_rows = self._ar[:rows.shape[1]] < counts[:, None]
        acc = (rows[:, :, ACC] * valid_rows[:, :, None]).sum(1) / n  # the step's mean acc and mag
        mag = (rows[:, :, MAG] * valid_rows[:, :, None]).sum(1) / n
        an = np.sqrt((acc * acc).sum(-1))
        g_est = (f.matrix() if R_ws is None else R_ws)[:, 2, :]   # the world's up in sensor axes
        cos = (g_est * acc).sum(-1) / np.maximum(an, 1e-9)
        bad = quasi & (cos < self.recover_cos)
        self._disagree = np.where(bad, self._disagree + span, np.where(quasi, 0.0, self._disagree))
        restart = (quasi & (self._quiet >= 0.1) & (self._lost | self._rest_reset | (self._disagree > self.recover_s))
                   & f.initialised)
        self._recover_ticks[self._lost & ~restart] = np.maximum(self._recover_ticks[self._lost & ~restart], 1)
        self._timed_on = True
        if restart.any() and hasattr(f, "reset"):
            f.reset(restart, acc, mag)
            self._sat_axis[restart] = 0.0
            self.recoveries += restart & ~self._rest_reset
            self._rest_reset &= ~restart
            self._recover_ticks[restart] = int(round(self._loop_hz)) + 1                          # 1 s
        self._lost &= ~restart
        self._disagree[restart] = 0.0

    def _note_saturation(self, rows: np.ndarray, counts: np.ndarray, sat: np.ndarray) -> None:
        """The segments ``sat`` (S,) had saturated gyro samples in ``rows``: add each axis's signed count of
        them (the gyro lost angle about the saturated axes, the way they point), restart their clocks."""
        ok = (self._ar[:rows.shape[1]] < counts[:, None])[sat]
        g = rows[sat][:, :, GYR]
        hit = (np.abs(g) >= self.gyr_sat[sat][:, None, None]) & ok[:, :, None]
        self._sat_axis[sat] += (np.sign(g) * hit).sum(1)
        self._since_sat[sat] = 0.0

    def _recover_moving(self, moving: np.ndarray, rows: np.ndarray, counts: np.ndarray) -> None:
        """Recovery of a lost track without stillness (a swinging hand never stands still): the angle a
        saturated gyro lost is about the axis it saturated on (the others measured), so the filter's
        orientation is turned about that axis, in the sensor's frame, by the angle that brings its field
        vector onto the magnetometer's newest sample (the one sensor that linear acceleration does not
        disturb). Needs the field undisturbed (within 10 % of the learned norm) and not along the axis;
        else the segment waits for a still moment as before."""
        f = self.filter
        idx = np.nonzero(moving)[0]
        mag = rows[idx, np.maximum(counts[idx] - 1, 0), MAG]
        u = self._sat_axis[idx]
        un = np.linalg.norm(u, axis=-1)
        u = u / np.maximum(un, 1e-12)[:, None]
        H = f.x[idx, 3:6]
        a = H - (H * u).sum(-1)[:, None] * u
        b = mag - (mag * u).sum(-1)[:, None] * u
        hn = np.linalg.norm(mag, axis=-1)
        ref = f.field_norm[idx]
        ok = ((un > 0) & (np.abs(hn - ref) < 0.1 * ref) & (np.linalg.norm(a, axis=-1) > 0.3 * hn)
              & (np.linalg.norm(b, axis=-1) > 0.3 * hn))
        if not ok.any():
            return
        idx, u, a, b = idx[ok], u[ok], a[ok], b[ok]
        theta = np.arctan2((u * np.cross(a, b)).sum(-1), (a * b).sum(-1))
        m = np.zeros(self.S, dtype=bool)
        m[idx] = True
        f.turn_sensor(m, rot.rot_axis_angle(u, theta))
        self._lost[idx] = False
        self._rest_reset[idx] = True        # what the filter's updates did meanwhile: undone at rest
        self._sat_axis[idx] = 0.0
        self.recoveries[idx] += 1
        self.recoveries_moving[idx] += 1
        self._recover_ticks[idx] = int(round(self._loop_hz)) + 1                                   # 1 s
        self._timed_on = True

    def _hold_heading(self, rows: np.ndarray, span: np.ndarray, counts: np.ndarray, have: np.ndarray) -> np.ndarray:
        """Relative heading held by the knees (after a Kalman step). Each pack's field (norm and dip against
        its gravity) is compared with the one it learned over 30 s of undisturbed samples; a departure of
        more than 2 uT or 2.5 deg marks it disturbed (score 0..1, full at 6 uT or 6.5 deg, decaying over
        1 s). For a knee whose thigh or shank is disturbed more than the other, the disturbed one's heading
        is turned towards the one that makes both segments' x axes (the hinge) coincide (a field that
        departs for all packs alike turns nobody), with a 0.2 s time
        constant, in the filter's own state, and flagged FLAG_HEADING_HELD. Returns the filter's
        orientations (S, 3, 3) as they were (turns about the vertical leave gravity as it was)."""
        f = self.filter
        mag = rows[self._seg, np.maximum(counts - 1, 0), MAG]
        R_ws = f.matrix()
        if self.compiled:                       # the fields learned in one call (_learn_fields: its reference)
            a = kernels.arg
            disturbed = kernels.field_watch(mag, a(R_ws[:, 2, :]), a(have, np.bool_), a(f.initialised, np.bool_),
                                            a(span), self._field, self._mag_dist)
        else:
            disturbed = self._learn_fields(mag, R_ws[:, 2, :], have, span)
        return self._turn_headings(R_ws, span) if disturbed else R_ws

    def _learn_fields(self, mag: np.ndarray, up: np.ndarray, have: np.ndarray, span: np.ndarray) -> bool:
        """kernels.field_watch's reference: each pack's field learned, its disturbance scored; whether any
        pack is disturbed."""
        f = self.filter
        hn = np.sqrt((mag * mag).sum(-1))
        dip = np.degrees(np.arcsin(np.clip(-(up * mag).sum(-1) / np.maximum(hn, 1e-9), -1.0, 1.0)))
        new = have & np.isnan(self._field[:, 0]) & f.initialised
        self._field[new] = np.stack([hn, dip], -1)[new]
        dev_n = np.abs(hn - self._field[:, 0])
        dev_d = np.abs(dip - self._field[:, 1])
        score = np.clip(np.maximum((dev_n - 2.0) / 4.0, (dev_d - 2.5) / 4.0), 0.0, 1.0)
        score = np.where(have & ~np.isnan(score), score, 0.0)
        self._mag_dist = np.maximum(score, self._mag_dist * np.exp(-span / 1.0))
        # learned over 30 s while undisturbed, over 10 min while not (a room whose field differs where the
        # subject now stands is learned in the end; a magnet held for seconds is not)
        tau = np.where(self._mag_dist < 0.05, 30.0, 600.0)
        k = np.minimum(1.0, span / tau)[:, None] * (have & ~new)[:, None]
        self._field = np.where(np.isnan(self._field), self._field,
                               self._field + k * (np.stack([hn, dip], -1) - self._field))
        return bool((self._mag_dist > 0.05).any())

    def _turn_headings(self, R_ws: np.ndarray, span: np.ndarray) -> np.ndarray:
        """The heading hold proper (:meth:`_hold_heading`), once some pack's field is disturbed."""
        f = self.filter
        if self.compiled:                       # the same turns, one call (kernels.heading_turns)
            turn = self._turn
            kernels.heading_turns(kernels.arg(R_ws), kernels.arg(self.calibration.R_sensor_seg), self._knees,
                                  self._mag_dist, float(span.max()), turn)
        else:
            R_seg = self.calibration.apply(R_ws)
            p, c = self._knees[:, 0], self._knees[:, 1]
            xp, xc = R_seg[p, :, 0], R_seg[c, :, 0]                       # the hinge axes, in the world
            e = np.arctan2(xp[:, 0] * xc[:, 1] - xp[:, 1] * xc[:, 0], xp[:, 0] * xc[:, 0] + xp[:, 1] * xc[:, 1])
            w_h = np.minimum(np.hypot(xp[:, 0], xp[:, 1]), np.hypot(xc[:, 0], xc[:, 1]))  # near horizontal
            dp, dc = self._mag_dist[p], self._mag_dist[c]
            gain = np.minimum(1.0, span.max() / 0.2) * np.clip((w_h - 0.5) / 0.3, 0.0, 1.0)
            turn = np.zeros(self.S)
            who = np.where(dp > dc, p, c)
            amount = np.abs(dp - dc) * gain * np.where(dp > dc, e, -e)
            moving = np.abs(dp - dc) > 0.05
            np.add.at(turn, who[moving], amount[moving])
        held = turn != 0.0
        if held.any():
            f.turn_heading(turn)
            self.heading_held += held * span
            self._held_ticks[held] = max(self.hold, 1) + 1
            self._timed_on = True
        return R_ws

    def warm_up(self) -> None:
        """Run a twin of this tracker (same segments, method and rates; this one untouched) over a few ticks
        of still synthetic samples, one and several per tick, so that the compiled kernels
        (isptrack.kernels) are compiled, or loaded from their cache, before the first real tick."""
        twin = Tracker(self.segments, **self._args)
        rows = np.zeros((self.S, 3, WIDTH))
        rows[:, :, ACC] = [0.0, 0.0, 9.80665]
        rows[:, :, MAG] = [0.0, 21.0, -45.0]
        t = 1_000_000
        for k in range(2 * twin.hold + 2):
            n = 1 + k % 3
            rows[:, :n, T] = t + np.arange(1, n + 1) * 1_000_000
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
        self.set_calibration(cal)
        return cal

    def set_calibration(self, cal: MountCalibration) -> None:
        """Use ``cal`` from now on; a new N-pose restarts the functional statistics."""
        new_base = (not self.calibrated or
                    not np.array_equal(cal.npose_R_sensor_seg, self.calibration.npose_R_sensor_seg))
        self.calibration = cal
        self.calibrated = True
        if new_base:
            self.hinges.reset()
            self.functional_result = None
            self.heading_known = False
            self._heading_fits = []
            self._d_applied, self._h_applied = np.zeros(self.S), 0.0
            self._slewing = self._landing = False
            self._slew_rate = np.radians(HEADING_LAND_DPS)
            if self.locomotion is not None:   # a new N-pose: the subject stands on floor 0, at the origin
                self.locomotion.reset()
        self._set_mount_flags()

    def refine(self, accept: bool = False) -> FunctionalResult | None:
        """Functional calibration from the hinge statistics gathered since the N-pose: when a hinge was
        excited, each segment's turn about its long axis and the body's heading are corrected (the
        calibration is replaced; the N-pose's own stays its base). Online, the correction waits until
        the heading is known (refits settled; FLAG_HEADING_UNKNOWN meanwhile), is then blended in, and later
        refits are followed slowly (:meth:`_slew`); ``accept`` (the guided procedure, whose motion was
        checked) takes this refit as known and applies it at once. Returns the result, or None before any
        motion was seen."""
        if not self.calibrated or self.hinges.weight <= 0:
            return None
        res = self.hinges.solve()
        self.functional_result = res
        if not res.ok:
            return res
        d = np.asarray(res.d, dtype=float)
        if not (accept or self.heading_known):
            # what lands is the body's heading, every segment alike: a segment's own turn (an imperfect
            # N-pose) is the less certain part, and comes in afterwards as a later refit does
            d = np.full(self.S, float(res.heading_error))
        self._d_target, self._h_target, self._conf_target = d, float(res.heading_error), res.confidence
        self._fn_info = res.to_dict()
        if accept:
            self.heading_known = True
            self._d_applied, self._h_applied = d.copy(), float(res.heading_error)
            self._slew_rate = np.radians(HEADING_RATE_DPS)
            self._slew(0.0)
        elif self._landing:
            self._slewing = True
        elif not self.heading_known:
            # until the heading is known the N-pose's calibration stays (the frames flagged): refits that still
            # move would make the frames jump; known once HEADING_SETTLED_FITS confident refits in a row agree
            hinge_conf = max((f.weight for f in res.fits if f.joint in HINGES_SIGNED and f.signed), default=0.0)
            self._heading_fits = (self._heading_fits + [res.heading_error])[-HEADING_SETTLED_FITS:]
            h = np.array(self._heading_fits)
            spread = np.abs((h - h[-1] + np.pi) % (2 * np.pi) - np.pi).max()
            if (hinge_conf >= HEADING_CONFIDENCE and len(h) == HEADING_SETTLED_FITS
                    and spread <= np.radians(HEADING_SETTLED_DEG)):
                self._landing = True            # known once the blend has landed (_slew)
                self._slew_rate = np.radians(HEADING_LAND_DPS)
                self._slewing = True
        else:
            # known: followed slowly, or fast once refits in a row are far from what is applied
            far = max(np.abs((d - self._d_applied + np.pi) % (2 * np.pi) - np.pi).max(),
                      abs((res.heading_error - self._h_applied + np.pi) % (2 * np.pi) - np.pi))
            self._big_fits = self._big_fits + 1 if far > np.radians(HEADING_FOLLOW_DEG) else 0
            self._slewing = True
        return res

    def _slew(self, dt: float) -> None:
        """``dt`` s of the calibration's turns moving towards the newest refit's, at most ``_slew_rate``
        (rad/s): the landing blend, then the slow following; the calibration replaced (a few rotations, at
        the functional statistics' 50 Hz while it moves)."""
        dd = (self._d_target - self._d_applied + np.pi) % (2 * np.pi) - np.pi
        dh = (self._h_target - self._h_applied + np.pi) % (2 * np.pi) - np.pi
        # the slew rate; a difference of more than HEADING_FOLLOW_DEG (a pack that slipped, a foot found
        # turned out) is closed with a time constant of HEADING_FOLLOW_S down to 1 deg, smaller ones slowly
        # (refits wobble by a few degrees on real joints)
        big = max(np.abs(dd).max(), abs(dh))
        self._fast = big > np.radians(1.0) and (self._fast or self._big_fits >= HEADING_FOLLOW_FITS)
        step = (max(self._slew_rate, big / HEADING_FOLLOW_S) if self._fast else self._slew_rate) * dt
        self._d_applied = self._d_applied + np.clip(dd, -step, step)
        self._h_applied += float(np.clip(dh, -step, step))
        if np.abs(dd).max() <= step and abs(dh) <= step:
            self._slewing = False
            self._slew_rate = np.radians(HEADING_RATE_DPS)
            if self._landing:
                self._landing = False
                self.heading_known = True
        self.calibration = self.calibration.refined(self._d_applied, self._h_applied, self._conf_target,
                                                    self._fn_info)
        self._set_mount_flags()

    def heading_state(self) -> str:
        """The heading from motion: ``off`` (functional off, or no N-pose yet), ``searching`` (frames flagged
        FLAG_HEADING_UNKNOWN), ``landing`` (found, being blended in; still flagged) or ``known``."""
        if self.functional != "online" or not self.calibrated:
            return "off"
        return "known" if self.heading_known else ("landing" if self._landing else "searching")

    def _set_mount_flags(self) -> None:
        unsure = self.functional == "online" and self.calibrated
        conf = self.calibration.confidence
        flags = np.where(unsure & (conf < 0.5), FLAG_MOUNT_UNCERTAIN, 0).astype(np.uint8)
        if unsure and not self.heading_known:
            flags |= FLAG_HEADING_UNKNOWN
        self._mount_flags = flags

