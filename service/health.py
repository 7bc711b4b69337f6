"""Health of the daemon: the loop's timing statistics and the health report (``body/<subject>/health``;
its compact form goes out on ``status``; every field in docs/messages.md)."""

from __future__ import annotations

import time
from collections import deque

import numpy as np

import isptrack
from isptrack import kernels
from isptrack.align import percentiles
from isptrack.fusion import FLAG_ACC, FLAG_MAG
from isptrack.tracker import FLAG_RECOVERING
from service.ioproc import IoProcess

STARTING_S = 10.0    # after this long, a daemon still waiting for some of its ISPs is degraded, not starting


class LoopStats:
    """Timing of the fixed-rate loop, for health: lateness of each tick's start and its work time."""

    def __init__(self, n: int = 2000):
        self.late_us: deque[float] = deque(maxlen=n)
        self.work_us: deque[float] = deque(maxlen=n)
        self.ticks = 0
        self.overruns = 0
        self.skipped = 0
        self.t_first = 0
        self.t_last = 0

    def summary(self, rate_hz: float) -> dict:
        """On the loop's thread once a report: both windows' quantiles, each from one partition (np.percentile's
        to the bit, without the numpy.ma it imports: 2 MB and 13 ms at the first report)."""
        n = min(len(self.late_us), len(self.work_us))
        a = np.zeros((2, max(n, 1)))
        if n:
            a[0] = list(self.late_us)[-n:]
            a[1] = list(self.work_us)[-n:]
        (j50, j99), (w50, w99) = percentiles(a[0], (50, 99)), percentiles(a[1], (50, 99))
        span = (self.t_last - self.t_first) * 1e-9
        return {"rate_hz": rate_hz, "measured_hz": (self.ticks - 1) / span if span > 0 else 0.0,
                "ticks": self.ticks, "overruns": self.overruns, "skipped": self.skipped,
                "jitter_us_p50": j50, "jitter_us_p99": j99, "work_us_p50": w50, "work_us_p99": w99}


class StealMeter:
    """The share of this machine's CPU time that its hypervisor ran other guests on (the "steal" column of
    ``/proc/stat``), in % of all CPU time: on an overcommitted virtual machine the loop's core stops for
    milliseconds whatever its priority, and its skipped ticks follow this figure (docs/daemon.md). None
    where the kernel does not count it."""

    def __init__(self, path: str = "/proc/stat"):
        self.path = path
        self.first = self.prev = self._read()

    def _read(self) -> list[int] | None:
        try:
            with open(self.path) as f:
                v = [int(x) for x in f.readline().split()[1:9]]
            return v if len(v) == 8 else None
        except (OSError, ValueError):
            return None

    @staticmethod
    def _pct(a: list[int] | None, b: list[int] | None) -> float | None:
        if a is None or b is None:
            return None
        d = [y - x for x, y in zip(a, b)]
        return round(100.0 * d[7] / sum(d), 2) if sum(d) > 0 else 0.0

    def reading(self) -> dict:
        """``steal_pct`` since the previous reading (a report: about a second) and ``steal_pct_run`` since the
        meter started (the daemon's start)."""
        cur = self._read()
        out = {"steal_pct": self._pct(self.prev, cur), "steal_pct_run": self._pct(self.first, cur)}
        self.prev = cur if cur is not None else self.prev
        return out


def _ms(v):
    return None if v is None else round(float(v), 3)


def isp_health(daemon, res=None) -> list[dict]:
    """Per-ISP health: its reader's DeviceStatus (service.reader), samples the daemon's own store dropped,
    validity in the tick result ``res`` (when there is one), what its filter ignores, its track."""
    out = []
    tr = daemon.tracker
    now = time.monotonic_ns()
    dropped = daemon.ports.store.dropped
    for d in daemon.ports.status():
        i = daemon.seg_index[d.segment]
        flags = int(tr.filter.flags[i])
        age = (now - tr.last_ns[i]) / 1e9 if tr.last_ns[i] >= 0 else None
        ignoring = [n for b, n in ((FLAG_ACC, "accelerometer"), (FLAG_MAG, "magnetometer")) if flags & b]
        out.append({
            "segment": d.segment, "port": d.port, "device": d.device, "serial": d.serial,
            "open": d.open, "rate_hz": round(d.rate_hz, 2), "samples": d.samples,
            "lost": d.lost + int(dropped[d.index]), "corrupt": d.corrupt,
            "resyncs": d.resyncs, "restarts": d.restarts, "reconnects": d.reconnects,
            "clock_offset_ms": d.clock_offset_ms, "clock_drift_ppm": d.clock_drift_ppm,
            "clock_converged": d.clock_converged, "clock_drift_carried": d.clock_carried,
            "arrival_ms_p50": _ms(d.arrival_ms_p50), "arrival_ms_p999": _ms(d.arrival_ms_p999),
            "low_latency": d.low_latency,
            "last_sample_age_s": age, "valid": bool(res.valid[i]) if res is not None else False,
            "ignoring": ignoring, "last_error": d.last_error,
            "sensor_calibration": ({"key": d.cal_key, **d.cal.quality} if d.cal is not None else None),
            "mount_confidence": round(float(tr.calibration.confidence[i]), 3),
            "saturated": int(tr.saturated[i]), "recoveries": int(tr.recoveries[i]),
            "recovering": bool(res is not None and res.flags[i] & FLAG_RECOVERING),
        })
    return out


def health(daemon, res=None) -> dict:
    """The full report (``Health``): state (degraded while an ISP is invalid or its magnetometer ignored),
    version, uptime, every ISP, the loop, zenoh, the I/O process, calibrations, recording."""
    isp = isp_health(daemon, res)
    z = daemon.cfg.zenoh
    state = daemon.state
    ports = daemon.ports
    reasons = []
    age = ports.progress_age_s() if daemon.replay is None else 0.0   # replay reads in the loop
    if age > 2.0:
        reasons.append(f"reader stalled for {age:.1f} s")
    bad = [x["segment"] for x in isp if not x["valid"]]
    if bad:
        reasons.append(f"no valid samples from {', '.join(bad)}")
    mag = [x["segment"] for x in isp if "magnetometer" in x["ignoring"]]
    if mag:
        reasons.append(f"magnetometer ignored on {', '.join(mag)}")
    if reasons and (state == "running" or (state == "starting" and time.monotonic() - daemon.t_start > STARTING_S)):
        state = "degraded"     # running without some of it (or never got all of it: a pack missing from start)
    # what the frames say that is no fault (a fresh start): the state stays as it is
    notes = []
    hs = daemon.tracker.heading_state()
    if hs != "known" and hs != "off":
        notes.append("heading from motion not yet known (frames flagged 64): walk a few steps or bend the "
                     "elbows" if hs == "searching" else "heading from motion found: blending it in (frames flagged 64)")
    return {"v": 1, "subject": daemon.subject, "state": state, "reasons": reasons, "notes": notes,
            "version": isptrack.__version__,
            "uptime_s": time.monotonic() - daemon.t_start, "isp": isp,
            "loop": {**daemon.loop_stats.summary(daemon.cfg.loop.rate_hz), "kernels": kernels.status(),
                     "realtime": daemon.realtime, "realtime_reason": daemon.realtime_reason,
                     "gc_frozen": daemon.gc_frozen, **daemon.steal.reading(),
                     "delay_ms": round(daemon.delay_ns / 1e6, 3), "delay_auto": daemon.auto_delay is not None,
                     "delay_target_ms": (round(daemon.auto_delay.target_ns / 1e6, 3)
                                         if daemon.auto_delay is not None else None)},
            "zenoh": {"mode": z.mode, "listen": z.listen, "connect": z.connect,
                      "perkey_dropped": getattr(getattr(daemon, "api", None), "perkey_dropped", 0),
                      "perkey_every": getattr(getattr(daemon, "api", None), "perkey_every", 1)},
            "io": ({"process": ports.pid, "spare": ports.spare_pid, "restarts": ports.restarts,
                    "bad_frames": ports.bad_frames,
                    "last_error": ports.last_error, "progress_age_s": round(age, 3)} if isinstance(ports, IoProcess)
                   else {"process": None, "progress_age_s": round(age, 3)}),
            "calibration": {**daemon.last_calibration, "functional": daemon.functional_summary(),
                            "procedure_running": daemon.functional_proc is not None},
            "sensor_calibration": daemon.last_sensor_calibration,
            "body": _body(daemon),
            "recording": (ports.recorder.status() if ports.recorder is not None else {"recording": False}),
            "config": daemon.source}


def _body(daemon) -> dict:
    """How the body moves through the room: the root mode, the floors learned, flights seen."""
    lo = daemon.tracker.locomotion
    out = {"root_mode": daemon.root_mode, "contacts": lo is not None and lo.has_feet,
           "errors": daemon.tracker.locomotion_errors, "last_error": daemon.tracker.locomotion_error}
    if lo is not None and lo.has_feet:
        st = lo.state
        out.update(floors_m=[round(f, 3) for f in st.floors], flights=st.flights,
                   root_m=[round(float(x), 3) for x in st.root],
                   foot_lock=lo.p.lock_max_m > 0 and lo.mode == "contacts", locked_ticks=lo.locked)
    out["accel_aid"] = daemon.tracker.accel_aid_status()
    out["smoother"] = None if daemon.smoother is None else daemon.smoother.status()
    return out

