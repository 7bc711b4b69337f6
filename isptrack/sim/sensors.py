"""Sensor models of one ISP, and the emulated device: timing, counts, frames and line faults.

Defaults follow the paper's parts: ADXL202 accelerometer (200 ug/sqrt(Hz)), ENV-05F-03 rate gyro,
HMC1001/1002 magnetometer. Noise densities are given so that the Allan deviation at 1 s equals them
(per-sample standard deviation = density * sqrt(rate)). All terms are configurable; ``ideal()`` turns
every one off.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from isptrack import protocol as wire
from isptrack import rotations as rot
from isptrack.body import SEGMENTS
from isptrack.rows import T
from isptrack.rows import make as make_rows
from isptrack.sim.motion import Motion, derivatives, derivatives_on_grid, interval_rates

G = 9.80665
S = len(SEGMENTS)


def earth_field(strength_ut: float = 50.0, dip_deg: float = 65.0) -> np.ndarray:
    """The local earth field in east-north-up, microtesla: pointing north and down by ``dip_deg``."""
    d = np.radians(dip_deg)
    return strength_ut * np.array([0.0, np.cos(d), -np.sin(d)])


@dataclass(frozen=True)
class SensorParams:
    """Error terms of one ISP's three sensors (SI units; each 0 switches it off)."""

    acc_noise: float = 200e-6 * G        # m/s^2/sqrt(Hz)  (ADXL202: 200 ug/sqrt(Hz))
    acc_bias: float = 0.02               # m/s^2, std of the constant offset per axis
    acc_bias_rw: float = 1e-4            # m/s^2/sqrt(s)
    acc_scale: float = 0.005             # std of scale-factor error per axis
    acc_cross: float = 0.002             # std of cross-axis coupling
    gyr_noise: float = np.radians(0.05)  # rad/s/sqrt(Hz) (ENV-05F-03 class)
    gyr_bias: float = np.radians(0.2)    # rad/s, std of the bias left after the board's power-on null
    gyr_bias_rw: float = np.radians(0.002)  # rad/s/sqrt(s)
    gyr_scale: float = 0.003
    gyr_cross: float = 0.002
    mag_noise: float = 0.01              # uT/sqrt(Hz) (HMC1001/1002: tens of nT)
    mag_hard: float = 1.0                # uT, std of the hard-iron offset per axis
    mag_soft: float = 0.01               # std of the soft-iron matrix's deviation from identity
    field_ut: float = 50.0
    dip_deg: float = 65.0
    quantise: bool = True                # counts and saturation at PROTOCOL.md's ranges
    gyr_mean: bool = True                # a gyro sample is the mean rate over its sample interval (digital
                                         # parts average); False: the instantaneous rate at the sample time

    @classmethod
    def ideal(cls, **kw) -> "SensorParams":
        z = dict(acc_noise=0, acc_bias=0, acc_bias_rw=0, acc_scale=0, acc_cross=0, gyr_noise=0, gyr_bias=0,
                 gyr_bias_rw=0, gyr_scale=0, gyr_cross=0, mag_noise=0, mag_hard=0, mag_soft=0,
                 quantise=False)
        z.update(kw)
        return cls(**z)


@dataclass(frozen=True)
class Disturbance:
    """A local magnetic field change (world frame, uT) at one segment from t_start to t_end, s."""

    segment: str
    t_start: float
    t_end: float
    field_ut: tuple[float, float, float] = (20.0, 0.0, 0.0)


@dataclass(frozen=True)
class Faults:
    """Line faults (all off by default): probability a frame is lost, per-byte corruption probability,
    bursty delivery (bytes released every ``burst_ms``), an unplug from ``unplug_at`` for ``unplug_s``."""

    frame_loss: float = 0.0
    byte_corruption: float = 0.0
    burst_ms: float = 0.0
    unplug_at: float | None = None
    unplug_s: float = 3.0


@dataclass(frozen=True)
class DeviceParams:
    """Timing and identity of one emulated ISP."""

    dev: int = 0
    serial: str = "SIM00000"
    rate_hz: float = 100.0
    drift_ppm: float = 0.0        # device clock runs (1 + drift) times as fast as true time
    clock0_us: int = 0            # device clock at true time 0
    jitter_us: float = 0.0        # std of the sampling instant around its nominal tick
    protocol: str = "binary"
    lsb: tuple[float, float, float] = wire.REFERENCE_LSB


def random_mounts(seed: int, max_deg: float = 40.0, root: str = "tilt") -> np.ndarray:
    """Mounting rotations R_seg_sensor (S, 3, 3): random axes, angles of 10..max_deg degrees.

    ``root="tilt"``: the root pack (lower trunk) is only tilted by 8 deg, never turned about the vertical,
    so N-pose calibration alone takes the subject's heading from it. ``root="any"``: the root pack is
    askew like every other (random axis, 10..max_deg), as packs strapped on by hand are; the heading then
    has to come from motion (isptrack.functional)."""
    rng = np.random.default_rng(seed + 1000)
    ax = rng.normal(size=(S, 3))
    if root == "tilt":
        ax[0, 2] = 0.0
    elif root != "any":
        raise ValueError(f"root must be 'tilt' or 'any', not {root!r}")
    ax /= np.linalg.norm(ax, axis=-1, keepdims=True)
    ang = np.radians(rng.uniform(10.0, max_deg, S))
    if root == "tilt":
        ang[0] = np.radians(8.0)
    return rot.rot_axis_angle(ax, ang)


MOUNTS = ("any", "askew", "aligned")


def mounts(kind: str, seed: int) -> np.ndarray:
    """Mounting rotations R_seg_sensor (S, 3, 3) of one kind: ``any`` a uniformly random rotation for
    every pack (as packs are strapped on: a pack on the side of the thigh has its x axis down the leg),
    ``askew`` 10..30 deg about a random axis, the lower trunk's too (:func:`random_mounts`), ``aligned``
    the identity (each pack's axes the segment's)."""
    if kind == "any":
        q = np.random.default_rng(seed + 2000).normal(size=(S, 4))     # uniform on SO(3) (Shoemake)
        return rot.matrix_from_quat(q / np.linalg.norm(q, axis=-1, keepdims=True))
    if kind == "askew":
        return random_mounts(seed, 30.0, root="any")
    if kind == "aligned":
        return np.repeat(np.eye(3)[None], S, axis=0)
    raise ValueError(f"mount must be one of {', '.join(MOUNTS)}, not {kind!r}")


def mount_positions(motion: Motion) -> np.ndarray:
    """Where the packs sit (S, 3), segment frame: mid-segment, 5 cm in front of the bone."""
    g = motion.geometry
    return np.array([0.5 * g.distal[s] + np.array([0.0, 0.05, 0.0]) for s in SEGMENTS])


class SensorModel:
    """The errors of one ISP, drawn once from ``params`` and ``seed``, applied to true vectors."""

    def __init__(self, params: SensorParams, seed: int, rate_hz: float):
        rng = np.random.default_rng(seed)
        self.p = params
        self.rng = rng
        self.dt = 1.0 / rate_hz
        p = params

        def mis(scale, cross):
            M = np.eye(3) + np.diag(rng.normal(0, 1, 3) * scale)
            off = rng.normal(0, 1, (3, 3)) * cross
            np.fill_diagonal(off, 0)
            return M + off
        self.M_acc = mis(p.acc_scale, p.acc_cross)
        self.M_gyr = mis(p.gyr_scale, p.gyr_cross)
        self.b_acc = rng.normal(0, 1, 3) * p.acc_bias
        self.b_gyr = rng.normal(0, 1, 3) * p.gyr_bias
        self.hard = rng.normal(0, 1, 3) * p.mag_hard
        soft = np.eye(3) + rng.normal(0, 1, (3, 3)) * p.mag_soft
        self.soft = 0.5 * (soft + soft.T)
        self.field = earth_field(p.field_ut, p.dip_deg)

    def apply(self, R_ws: np.ndarray, omega: np.ndarray, acc_world: np.ndarray,
              field_world: np.ndarray | None = None):
        """True sensor orientation (n,3,3), angular rate in sensor axes (n,3), mounting-point
        acceleration in world (n,3) -> measured (acc m/s^2, gyr rad/s, mag uT), each (n, 3)."""
        p, rng = self.p, self.rng
        n = len(R_ws)
        Rt = np.swapaxes(R_ws, -1, -2)
        f_world = acc_world + np.array([0.0, 0.0, G])  # specific force: reads +g upwards at rest
        acc = np.einsum("nij,nj->ni", Rt, f_world)
        h = self.field if field_world is None else field_world
        mag = np.einsum("nij,nj->ni", Rt, np.broadcast_to(h, (n, 3)))
        sq = np.sqrt(self.dt)
        if p.acc_bias_rw:
            b = self.b_acc + np.cumsum(rng.normal(0, p.acc_bias_rw * sq, (n, 3)), axis=0)
            self.b_acc = b[-1]
        else:
            b = self.b_acc
        acc = acc @ self.M_acc.T + b + rng.normal(0, 1, (n, 3)) * (p.acc_noise / sq)
        if p.gyr_bias_rw:
            bg = self.b_gyr + np.cumsum(rng.normal(0, p.gyr_bias_rw * sq, (n, 3)), axis=0)
            self.b_gyr = bg[-1]
        else:
            bg = self.b_gyr
        gyr = omega @ self.M_gyr.T + bg + rng.normal(0, 1, (n, 3)) * (p.gyr_noise / sq)
        mag = mag @ self.soft.T + self.hard + rng.normal(0, 1, (n, 3)) * (p.mag_noise / sq)
        return acc, gyr, mag


class EmulatedIsp:
    """One ISP on one segment of a moving body: produces the bytes it sends, in true time order.

    ``bytes_until(t_end)`` returns (data, t_emit): the frames of every sample taken before true time
    ``t_end`` (s) since the last call, plus INFO once a second, with each frame's true emission time.
    Line faults (frame loss, corruption) are applied; delivery pacing is the caller's.
    """

    def __init__(self, motion: Motion, segment: str, device: DeviceParams = DeviceParams(),
                 sensors: SensorParams = SensorParams(), faults: Faults = Faults(), seed: int = 0,
                 mounts: np.ndarray | None = None, disturbances: tuple[Disturbance, ...] = ()):
        self.motion = motion
        self.segment = segment
        self.i = SEGMENTS.index(segment)
        self.dev = device
        self.faults = faults
        s = seed * 101 + self.i
        self.model = SensorModel(sensors, s, device.rate_hz)
        self.rng = np.random.default_rng(s + 7)
        self.R_seg_sensor = (random_mounts(seed) if mounts is None else mounts)[self.i]
        self.mount_pos = mount_positions(motion)
        self.disturbances = [d for d in disturbances if d.segment == segment]
        self.k = 0                 # next sample index
        self.next_info = 0.0       # true time of the next INFO
        self.counts = dict(frames=0, lost=0, corrupted_bytes=0)
        self.quantise = sensors.quantise
        self.last_rows: np.ndarray | None = None   # (n, 10) [t_ns, gyr, acc, mag] of the last emission, SI
        self.last_ends = np.zeros(0, dtype=np.int64)  # byte offset where each frame of the last emission ends
        self.queue = _Queue()      # frames BodySim generated ahead of their emission time
        self.last_t: float | None = None   # true time of the last sample generated

    def sample_time(self, k: np.ndarray) -> np.ndarray:
        """True time (s) of sample k: nominal ticks of the device clock, plus sampling jitter."""
        d = self.dev
        t = k / (d.rate_hz * (1.0 + d.drift_ppm * 1e-6))
        if d.jitter_us:
            t = t + self.rng.normal(0, d.jitter_us * 1e-6, len(k))
        return t

    def device_us(self, t: np.ndarray) -> np.ndarray:
        d = self.dev
        return (d.clock0_us + np.floor(t * (1.0 + d.drift_ppm * 1e-6) * 1e6)).astype(np.int64)

    def prev_times(self, t: np.ndarray, continuing: bool = False) -> np.ndarray:
        """The instant of the sample before each of ``t`` (a run of consecutive samples): the run's own
        previous element, and for the first the last sample emitted (``continuing``) or one nominal
        period earlier."""
        first = self.last_t if continuing and self.last_t is not None else \
            t[0] - 1.0 / (self.dev.rate_hz * (1.0 + self.dev.drift_ppm * 1e-6))
        return np.concatenate([[first], t[:-1]])

    def truth(self, t: np.ndarray, t_prev: np.ndarray | None = None):
        """True R_world_sensor (n,3,3), gyro truth (n,3) (the mean rate over each sample interval, or the
        instantaneous rate without ``gyr_mean``), world acceleration (n,3) at the pack; ``t`` a run of
        consecutive samples whose predecessors are at ``t_prev``."""
        t = np.asarray(t, dtype=float)
        mean = self.model.p.gyr_mean and len(t)
        tt = np.concatenate([t, self.prev_times(t) if t_prev is None else t_prev]) if mean else t
        R, w, _, a = derivatives(self.motion, tt, self.mount_pos)
        n = len(t)
        Rs = R[:n, self.i]
        ws = interval_rates(R[n:, self.i], Rs, t - tt[n:]) if mean else w[:n, self.i]
        return Rs @ self.R_seg_sensor, np.einsum("ji,nj->ni", self.R_seg_sensor, ws), a[:n, self.i]

    def measure(self, t: np.ndarray):
        """Measured (acc, gyr, mag) in SI at true times t."""
        R, w, a = self.truth(t)
        return self.model.apply(R, w, a, self._field(t))

    def counts_of(self, acc, gyr, mag) -> np.ndarray:
        lsb = self.dev.lsb
        c = np.concatenate([acc / lsb[0], gyr / lsb[1], mag / lsb[2]], axis=1)
        return np.clip(np.rint(c), -32768, 32767).astype(np.int64)

    def info(self) -> wire.Info:
        d = self.dev
        return wire.Info(d.dev, d.serial, 1, 0, int(round(d.rate_hz)), *d.lsb)

    def pending(self, t_end: float) -> tuple[np.ndarray, np.ndarray]:
        """Sample indices and true times (s) of the samples taken before ``t_end`` not yet emitted."""
        d = self.dev
        k_end = int(np.floor(t_end * d.rate_hz * (1.0 + d.drift_ppm * 1e-6))) + 1
        k = np.arange(self.k, max(self.k, k_end))
        if not len(k):
            return k, np.zeros(0)
        t = self.sample_time(k.astype(float))
        ok = t < t_end
        return k[ok], t[ok]

    def bytes_until(self, t_end: float, truth=None) -> tuple[bytes, np.ndarray]:
        """Frames of the samples before ``t_end``; ``truth`` optionally gives (k, t, R_world_seg,
        omega_seg, a_mount) of this segment precomputed (see :class:`BodySim`)."""
        d = self.dev
        parts: list[bytes] = []
        times: list[np.ndarray] = []
        lens: list[np.ndarray] = []               # byte length of every frame, in order
        if self.next_info <= t_end and d.protocol == "binary":
            parts.append(wire.encode_info(self.info()))
            lens.append(np.array([len(parts[-1])]))
            times.append(np.array([self.next_info]))
            self.next_info += 1.0
        meas = None
        if truth is None:
            k, t = self.pending(t_end)
            R = w = a = None
        elif len(truth) == 3:      # (k, t, (acc, gyr, mag)) measured already (BodySim's batched path)
            k, t, meas = truth
        else:
            k, t, R, w, a = truth
        self.last_rows = None
        if len(k):
            self.k = int(k[-1]) + 1
            if meas is not None:
                acc, gyr, mag = meas
            else:
                if R is None:
                    R, w, a = self.truth(t, self.prev_times(t, continuing=True))
                else:
                    R = R @ self.R_seg_sensor
                    w = np.einsum("ji,nj->ni", self.R_seg_sensor, w)
                acc, gyr, mag = self.model.apply(R, w, a, self._field(t))
            # every part saturates at its range (32767 counts), ideal or not
            acc, gyr, mag = (np.clip(x, -32767 * lsb, 32767 * lsb) for x, lsb in zip((acc, gyr, mag), d.lsb))
            self.last_rows = make_rows(np.round(t * 1e9), gyr, acc, mag)
            self.last_t = float(t[-1])
            keep = np.ones(len(k), dtype=bool)
            if self.faults.frame_loss:
                keep = self.rng.random(len(k)) >= self.faults.frame_loss
                self.counts["lost"] += int((~keep).sum())
            tu = self.device_us(t)
            if d.protocol == "binary":
                if self.quantise:
                    c = self.counts_of(acc, gyr, mag)
                else:
                    c = np.rint(np.concatenate([acc / d.lsb[0], gyr / d.lsb[1], mag / d.lsb[2]], 1))
                parts.append(wire.encode_samples(d.dev, k[keep], tu[keep], c[keep]))
                nk = int(keep.sum())
                lens.append(np.full(nk, len(parts[-1]) // max(nk, 1)))
            else:
                lines = [wire.encode_ascii(d.dev, int(kk), int(uu), aa, gg, mm)
                         for kk, uu, aa, gg, mm in zip(k[keep], tu[keep], acc[keep], gyr[keep], mag[keep])]
                parts.append(b"".join(lines))
                lens.append(np.array([len(x) for x in lines], dtype=np.int64))
            times.append(t[keep])
            self.counts["frames"] += int(keep.sum())
        data = b"".join(parts)
        if self.faults.byte_corruption and data:
            arr = np.frombuffer(data, dtype=np.uint8).copy()
            hit = np.flatnonzero(self.rng.random(len(arr)) < self.faults.byte_corruption)
            arr[hit] ^= (1 << self.rng.integers(0, 8, len(hit))).astype(np.uint8)
            self.counts["corrupted_bytes"] += len(hit)
            data = arr.tobytes()
        t_emit = np.concatenate(times) if times else np.zeros(0)
        self.last_ends = np.cumsum(np.concatenate(lens)) if lens else np.zeros(0, dtype=np.int64)
        return data, t_emit

    def _field(self, t: np.ndarray):
        if not self.disturbances:
            return None
        field = np.broadcast_to(self.model.field, (len(t), 3)).copy()
        for d in self.disturbances:
            on = (t >= d.t_start) & (t < d.t_end)
            field[on] += np.array(d.field_ut)
        return field

    def unplugged(self, t: float) -> bool:
        f = self.faults
        return f.unplug_at is not None and f.unplug_at <= t < f.unplug_at + f.unplug_s


class _Queue:
    """Frames generated ahead of time for one ISP, handed out when their emission time comes."""

    def __init__(self):
        self.data = b""
        self.t = np.zeros(0)
        self.ends = np.zeros(0, dtype=np.int64)
        self.rows: np.ndarray | None = None

    def add(self, data: bytes, t_emit: np.ndarray, ends: np.ndarray, rows: np.ndarray | None) -> None:
        base = len(self.data)
        self.data += data
        self.t = np.concatenate([self.t, t_emit])
        self.ends = np.concatenate([self.ends, ends + base])
        if rows is not None and len(rows):
            self.rows = rows if self.rows is None else np.concatenate([self.rows, rows])

    def pop(self, t_end: float):
        rows = None
        if self.rows is not None:
            nr = int(np.searchsorted(self.rows[:, T], t_end * 1e9, side="right"))
            if nr:
                rows, self.rows = self.rows[:nr], (self.rows[nr:] if nr < len(self.rows) else None)
        due = self.t <= t_end
        if not due.any():
            return b"", np.zeros(0), rows
        n = len(due) if due.all() else int(np.argmin(due))        # the due frames in front
        if not due[n:].any():                                      # the usual case: only those
            cut = int(self.ends[n - 1])
            data, self.data = self.data[:cut], self.data[cut:]
            t, self.t, self.ends = self.t[:n], self.t[n:], self.ends[n:] - cut
            return data, t, rows
        starts = np.concatenate([[0], self.ends[:-1]])
        idx = np.flatnonzero(due)                                  # an INFO frame not yet due in front
        data = b"".join(self.data[starts[i]:self.ends[i]] for i in idx)
        rest = np.flatnonzero(~due)
        self.data = b"".join(self.data[starts[i]:self.ends[i]] for i in rest)
        lens = self.ends[rest] - starts[rest]
        t = self.t[idx]
        self.t, self.ends = self.t[rest], np.cumsum(lens)
        return data, t, rows


class BodySim:
    """All the ISPs of one body: evaluates the body's truth once per chunk for all of them, and, when
    their sensor models share one parameter set and no disturbance, applies those models to all of them
    in one set of numpy calls (each ISP keeps its own errors, state and random stream).

    ``step(t_end)`` -> {segment: (bytes, t_emit)} for every ISP, covering the samples before ``t_end``.
    """

    def __init__(self, isps: list[EmulatedIsp], lookahead_s: float = 0.04):
        self.isps = isps
        # samples are generated up to lookahead_s ahead in one batch and handed out when due: the cost of a
        # batch is mostly per call, so real-time emitters stepping every few ms pay it a tenth as often
        self.lookahead_s = lookahead_s
        self.t_gen = -np.inf        # every ISP's samples before this are generated (the queues live on the ISPs)
        self.motion = isps[0].motion if isps else None
        self.mount_pos = isps[0].mount_pos if isps else None
        self.batched = bool(isps) and all(e.model.p == isps[0].model.p and not e.disturbances and
                                          e.dev.rate_hz == isps[0].dev.rate_hz for e in isps)
        if self.batched:
            m = [e.model for e in isps]
            self.seg = np.array([e.i for e in isps])
            self.mount = np.array([e.R_seg_sensor for e in isps])
            self.M_acc = np.array([x.M_acc for x in m])
            self.M_gyr = np.array([x.M_gyr for x in m])
            self.soft = np.array([x.soft for x in m])
            self.hard = np.array([x.hard for x in m])
            self.field = np.array([x.field for x in m])

    def step(self, t_end: float) -> dict[str, tuple[bytes, np.ndarray]]:
        if t_end > self.t_gen:
            t_gen = t_end + self.lookahead_s
            for e, (data, t_emit) in zip(self.isps, self._generate(t_gen).values()):
                e.queue.add(data, t_emit, e.last_ends, e.last_rows)
            self.t_gen = t_gen
        out = {}
        for e in self.isps:
            data, t_emit, rows = e.queue.pop(t_end)
            e.last_rows = rows
            out[e.segment] = (data, t_emit)
        return out

    def _generate(self, t_end: float) -> dict[str, tuple[bytes, np.ndarray]]:
        pend = [e.pending(t_end) for e in self.isps]
        allt = np.concatenate([t for _, t in pend]) if pend else np.zeros(0)
        out = {}
        if len(allt):
            # each row's own segment, from one evaluation of the body per grid step
            seg = np.repeat(np.array([e.i for e in self.isps]), [len(t) for _, t in pend])
            tp = (np.concatenate([e.prev_times(t, continuing=True) for e, (_, t) in zip(self.isps, pend) if len(t)])
                  if self.isps[0].model.p.gyr_mean else None)  # each sample's predecessor: the interval's mean rate
            R, w, a = derivatives_on_grid(self.motion, allt, seg, self.mount_pos, t_prev=tp)
            if self.batched:
                meas = self._measure(pend, R, w, a)
        o = 0
        for e, (k, t) in zip(self.isps, pend):
            n = len(t)
            sl = slice(o, o + n)
            o += n
            if not n:
                tr = (k, t, None, None, None)
            elif self.batched:
                tr = (k, t, (meas[0][sl], meas[1][sl], meas[2][sl]))
            else:
                tr = (k, t, R[sl], w[sl], a[sl])
            out[e.segment] = e.bytes_until(t_end, tr)
        return out

    def _measure(self, pend, R, w, a):
        """SensorModel.apply for every ISP's rows at once (the same equations); R, w, a per row (its own
        segment's truth)."""
        ns = np.array([len(t) for _, t in pend])
        isp = np.repeat(np.arange(len(self.isps)), ns)
        Rm = self.mount[isp]
        R_ws = R @ Rm
        om = np.einsum("nji,nj->ni", Rm, w)
        Rt = np.swapaxes(R_ws, -1, -2)
        acc = np.einsum("nij,nj->ni", Rt, a + np.array([0.0, 0.0, G]))
        mag = np.einsum("nij,nj->ni", Rt, self.field[isp])
        p = self.isps[0].model.p
        sq = np.sqrt(self.isps[0].model.dt)
        noise = np.concatenate([e.model.rng.normal(0, 1, (5, n, 3)) for e, n in zip(self.isps, ns)], axis=1)
        starts = np.concatenate([[0], np.cumsum(ns)[:-1]])

        def walk(b0, z, sigma):     # each ISP's bias random walk over its own rows
            if not sigma:
                return b0[isp]
            cs = np.cumsum(z * (sigma * sq), axis=0)
            before = np.where((starts > 0)[:, None], cs[np.maximum(starts - 1, 0)], 0.0)
            return b0[isp] + cs - before[isp]
        b_acc = walk(np.array([e.model.b_acc for e in self.isps]), noise[3], p.acc_bias_rw)
        b_gyr = walk(np.array([e.model.b_gyr for e in self.isps]), noise[4], p.gyr_bias_rw)
        last = starts + ns - 1
        for j, e in enumerate(self.isps):
            if ns[j]:
                e.model.b_acc = b_acc[last[j]].copy()
                e.model.b_gyr = b_gyr[last[j]].copy()
        acc = np.einsum("nij,nj->ni", self.M_acc[isp], acc) + b_acc + noise[0] * (p.acc_noise / sq)
        gyr = np.einsum("nij,nj->ni", self.M_gyr[isp], om) + b_gyr + noise[1] * (p.gyr_noise / sq)
        mag = np.einsum("nij,nj->ni", self.soft[isp], mag) + self.hard[isp] + noise[2] * (p.mag_noise / sq)
        return acc, gyr, mag


def with_overrides(params, **kw):
    """``dataclasses.replace`` that ignores None values (for command-line options)."""
    return replace(params, **{k: v for k, v in kw.items() if v is not None})


__all__ = ["BodySim", "SensorParams", "DeviceParams", "Faults", "Disturbance", "EmulatedIsp", "SensorModel",
           "earth_field", "random_mounts", "mounts", "MOUNTS", "mount_positions", "with_overrides"]
