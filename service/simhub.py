"""Real-time emission of simulated ISPs: one thread paces every simulated body of the process.

Used by the ``sim://`` pyserial URL handler (bytes into a pipe whose read end is the "port") and by
``isptrack sim`` (bytes into pseudo-terminals). The physics is ``isptrack.sim``; this module only owns
the clock and the file descriptors.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from dataclasses import dataclass, field
from urllib.parse import parse_qs, urlparse

import numpy as np

from isptrack.body import SEGMENTS
from isptrack.sim.motion import make_motion
from isptrack.sim.sensors import BodySim, DeviceParams, EmulatedIsp, Faults, SensorParams, mounts

log = logging.getLogger("isptrack.sim")

PERIOD_S = 0.004


@dataclass
class SimOptions:
    """What a ``sim://`` URL (or ``isptrack sim``'s options) sets; see docs/simulator.md."""

    motion: str = "walk"
    rate: float = 100.0
    seed: int = 0
    hold: float = 3.0
    heading: float = 0.0
    protocol: str = "binary"
    drift_ppm: float | None = None     # None: drawn per ISP from the seed within +-100 ppm
    jitter_us: float = 20.0
    noise: bool = True
    loss: float = 0.0
    corrupt: float = 0.0
    burst_ms: float = 0.0
    unplug_at: float | None = None
    unplug_s: float = 3.0
    dev: int = 0
    askew: bool = False                # every pack askew on its segment, the lower trunk's too (mount=askew)
    mount: str = ""                    # any | askew | aligned (isptrack.sim.sensors.mounts); "": 10-40 deg
                                       # askew, the lower trunk's only tilted (its heading right)
    bvh: str = ""                      # a motion-capture clip to play (isptrack.sim.bvh), instead of motion
    clock0_us: int = -1                # the device clock at the start (-1: drawn from the seed; near 2**32
                                       # to see the 32-bit t_us wrap soon)
    unreachable_s: float = 0.0         # >0: opening blocks this long, then fails (a socket:// port whose
                                       # host does not answer: pyserial's connect waits 5 s)
    extra: dict = field(default_factory=dict)

    @classmethod
    def from_query(cls, query: str) -> "SimOptions":
        q = {k: v[-1] for k, v in parse_qs(query, keep_blank_values=True).items()}
        o = cls()
        for k, v in q.items():
            if not hasattr(o, k) or k == "extra":
                raise ValueError(f"unknown sim option {k!r}")
            cur = getattr(cls, k, None) if k not in ("drift_ppm", "unplug_at") else 0.0
            if isinstance(cur, bool):
                val = v.lower() in ("1", "true", "yes", "on")
            elif isinstance(cur, int) and not isinstance(cur, bool):
                val = int(v)
            elif isinstance(cur, float):
                val = float(v)
            else:
                val = v
            setattr(o, k, val)
        return o

    def body_key(self) -> tuple:
        return (self.motion, self.bvh, self.seed, self.hold, self.heading)

    def make_motion(self):
        """The body these options move: the BVH clip when ``bvh`` is given, else the named motion."""
        if self.bvh:
            return make_motion("bvh", path=self.bvh, hold_s=self.hold, heading_deg=self.heading, seed=self.seed)
        return make_motion(self.motion, hold_s=self.hold, heading_deg=self.heading, seed=self.seed)

    def mounts(self):
        """Each pack's mounting R_seg_sensor (S, 3, 3), or None for the simulator's default."""
        kind = self.mount or ("askew" if self.askew else "")
        return mounts(kind, self.seed) if kind else None


def make_isp(segment: str, o: SimOptions, motion) -> EmulatedIsp:
    i = SEGMENTS.index(segment)
    rng = np.random.default_rng(o.seed * 31 + i)
    drift = o.drift_ppm if o.drift_ppm is not None else float(rng.uniform(-100, 100))
    dev = DeviceParams(dev=o.dev, serial=f"SIM{o.seed:02d}{i:02d}{o.dev:03d}"[:12], rate_hz=o.rate,
                       drift_ppm=drift, clock0_us=int(rng.integers(0, 2**32)) if o.clock0_us < 0 else o.clock0_us,
                       jitter_us=o.jitter_us,
                       protocol=o.protocol)
    sensors = SensorParams() if o.noise else SensorParams.ideal()
    faults = Faults(frame_loss=o.loss, byte_corruption=o.corrupt, burst_ms=o.burst_ms,
                    unplug_at=o.unplug_at, unplug_s=o.unplug_s)
    return EmulatedIsp(motion, segment, dev, sensors, faults, seed=o.seed, mounts=o.mounts())


class Stream:
    """One emulated ISP writing into one file descriptor."""

    def __init__(self, isp: EmulatedIsp, fd: int, t_open: float):
        self.isp = isp
        self.fd = fd
        self.pending = bytearray()
        self.next_release = 0.0
        self.dropped_bytes = 0
        self.closed = False
        # a device powered up when its port was opened: samples start now, not at the body's t=0
        isp.k = int(np.ceil(t_open * isp.dev.rate_hz * (1 + isp.dev.drift_ppm * 1e-6)))
        isp.next_info = t_open


class Hub:
    """Process-wide pacing thread. Bodies with the same (motion, seed, hold, heading) share one time
    origin and one truth evaluation, so the ISPs of a config are consistent with each other."""

    _instance: "Hub | None" = None
    _lock = threading.Lock()

    def __init__(self):
        self.t0_ns = time.monotonic_ns()
        self.bodies: dict[tuple, tuple[object, list[Stream]]] = {}
        self._sims: dict[tuple, tuple[tuple, BodySim]] = {}   # per body: the live streams' BodySim
        self.lock = threading.Lock()
        self.thread = threading.Thread(target=self._run, name="isptrack-sim", daemon=True)
        self.thread.start()

    @classmethod
    def get(cls) -> "Hub":
        with cls._lock:
            if cls._instance is None:
                cls._instance = Hub()
            return cls._instance

    def now(self) -> float:
        return (time.monotonic_ns() - self.t0_ns) * 1e-9

    def add(self, segment: str, o: SimOptions, fd: int) -> Stream:
        with self.lock:
            key = o.body_key()
            if key not in self.bodies:
                self.bodies[key] = (o.make_motion(), [])
            motion, streams = self.bodies[key]
            st = Stream(make_isp(segment, o, motion), fd, self.now())
            streams.append(st)
            return st

    def remove(self, st: Stream) -> None:
        with self.lock:
            st.closed = True
            for _, streams in self.bodies.values():
                if st in streams:
                    streams.remove(st)

    def unplugged(self, segment: str, o: SimOptions) -> bool:
        return o.unplug_at is not None and o.unplug_at <= self.now() < o.unplug_at + o.unplug_s

    def _run(self):
        while True:
            t_next = time.monotonic() + PERIOD_S
            try:
                self._step()
            except Exception:
                log.exception("simulator step failed")
            time.sleep(max(0.0, t_next - time.monotonic()))

    def _step(self):
        with self.lock:
            bodies = [(k, list(s)) for k, (m, s) in self.bodies.items()]
        t = self.now()
        for key, streams in bodies:
            live = [s for s in streams if not s.closed]
            if not live:
                continue
            ids = tuple(id(s) for s in live)
            cached = self._sims.get(key)
            if cached is None or cached[0] != ids:       # a port opened or closed: a new set of ISPs
                cached = self._sims[key] = (ids, BodySim([s.isp for s in live]))
            out = cached[1].step(t)
            for s in live:
                data, _ = out[s.isp.segment]
                s.pending += data
                if s.isp.unplugged(t):
                    self._unplug(s)
                    continue
                b = s.isp.faults.burst_ms
                if b and t < s.next_release:
                    continue
                if b:
                    s.next_release = t + b * 1e-3
                self._flush(s)

    def _flush(self, s: Stream):
        if not s.pending:
            return
        try:
            n = os.write(s.fd, s.pending)
            del s.pending[:n]
        except BlockingIOError:
            pass
        except OSError:
            s.closed = True
            return
        if len(s.pending) > 1 << 16:   # nobody reads: a real UART would overrun too
            s.dropped_bytes += len(s.pending)
            s.pending.clear()

    def _unplug(self, s: Stream):
        s.closed = True
        try:
            os.close(s.fd)
        except OSError:
            pass


def parse_url(url: str) -> tuple[str, SimOptions]:
    u = urlparse(url)
    if u.scheme != "sim":
        raise ValueError(f"not a sim:// URL: {url!r}")
    seg = (u.netloc + u.path).strip("/")
    if seg not in SEGMENTS:
        raise ValueError(f"sim://: unknown segment {seg!r} (known: {', '.join(SEGMENTS)})")
    return seg, SimOptions.from_query(u.query)
