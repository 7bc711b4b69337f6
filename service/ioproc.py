"""The serial I/O in its own process, so that it never holds the fusion loop's interpreter lock.

In one interpreter the I/O thread (reading, decoding and aligning 15 ISPs) and the loop take turns at
one lock, and a tick that wakes while the I/O thread holds it starts late: at a 1 kHz loop that made
about 7 % of ticks overrun, against 0.35 % for the same loop alone (docs/daemon.md). Here a child
process (``python -m service.ioproc``) runs an ordinary :class:`service.ports.PortManager` and sends, once
per I/O cycle, everything it has decoded as one frame on its stdout; a thread of the daemon reads those
frames (blocking reads, which release the lock) and copies the samples into the daemon's
:class:`SampleStore`, which the loop drains as before.

:class:`IoProcess` is what the daemon uses in place of a PortManager: ``store``, ``device_stats()``
(mirrors of the child's ports and devices, refreshed ten times a second), ``recorder`` and ``raw_tap``
(raw records come over while either is set, and are written here), ``start()`` and ``stop()``. Setting a
device mirror's ``capture`` or ``cal`` (a sensor-calibration procedure) is forwarded to the child. If the
child dies it is started again; if the daemon dies, the child sees its stdin close and exits.

Frames (child to daemon): 4-byte little-endian length, 1 byte kind, payload. ``S``: samples, int64 K and
S counts then (S, K, 10) float64 rows; ``P``: a pickled dict (``state``, ``raw`` records, ``capture`` rows).
Commands (daemon to child): one JSON object per line on its stdin.
"""

from __future__ import annotations

import fcntl
import json
import logging
import os
import pickle
import signal
import struct
import subprocess
import sys
import threading
import time
from types import SimpleNamespace

import numpy as np

from isptrack import calib
from isptrack.config import IspConfig
from isptrack.protocol import Counters
from isptrack.rows import WIDTH
from service.ports import PortManager, SampleStore, by_port

log = logging.getLogger("isptrack.ioproc")

STATE_EVERY_S = 0.1
OUTBOX_MAX = 8 << 20          # bytes waiting for the daemon to read; beyond this, frames are dropped
_HDR = struct.Struct("<IB")


# --- the child

class _Outbox:
    """The child's side of the frame pipe: frames queue here and go out without ever blocking."""

    def __init__(self, fd: int):
        self.fd = fd
        os.set_blocking(fd, False)
        try:
            fcntl.fcntl(fd, 1031, 1 << 20)     # F_SETPIPE_SZ: a 1 MB pipe
        except OSError:
            pass
        self.buf = bytearray()

    def put(self, kind: bytes, payload: bytes) -> bool:
        if len(self.buf) > OUTBOX_MAX:      # the caller counts what it loses (samples: per segment)
            return False
        self.buf += _HDR.pack(len(payload) + 1, kind[0]) + payload
        return True

    def flush(self) -> None:
        while self.buf:
            try:
                n = os.write(self.fd, self.buf)
            except BlockingIOError:
                return
            del self.buf[:n]


class _CycleStore:
    """Stands in for the child's SampleStore: a cycle's rows per segment, sent as one frame."""

    def __init__(self, segments: list[str]):
        self.segments = list(segments)
        self.index = {s: i for i, s in enumerate(self.segments)}
        self.rows: list[list[np.ndarray]] = [[] for _ in self.segments]
        self.dropped = np.zeros(len(self.segments), dtype=np.int64)

    def push(self, i: int, rows: np.ndarray) -> None:
        self.rows[i].append(rows)

    def frame(self) -> tuple[bytes, np.ndarray] | None:
        counts = np.array([sum(len(r) for r in rs) for rs in self.rows], dtype=np.int64)
        if not counts.any():
            return None
        K = int(counts.max())
        out = np.zeros((len(self.segments), K, WIDTH))
        for i, rs in enumerate(self.rows):
            if rs:
                out[i, :counts[i]] = rs[0] if len(rs) == 1 else np.concatenate(rs)
                rs.clear()
        return struct.pack("<q", K) + counts.tobytes() + out.tobytes(), counts


class _RawBatch:
    """Stands in for the child's recorder and raw tap: raw records of a cycle, sent as one frame."""

    def __init__(self):
        self.records: list[dict] = []

    def write(self, r: dict) -> None:
        self.records.append(r)

    def append(self, r: dict) -> None:
        self.records.append(r)


def _state(pm: PortManager, store: _CycleStore) -> dict:
    ports = [{"url": p.url, "open": p.is_open, "reconnects": p.reconnects, "errors": p.errors,
              "opens": p.opens, "last_error": p.last_error, "bytes": p.bytes, "unknown_device": p.unknown_device,
              "first_rx_after_open_ns": p.first_rx_after_open_ns, "counters": p.decoder.counters.as_dict(),
              "devices": [{"segment": d.segment, "device": d.device, "serial": d.serial, "samples": d.samples,
                           "rate_hz": d.rate_hz,
                           "cal_key": d.cal_key, "cal": d.cal.to_dict() if d.cal is not None else None,
                           "offset_ns": d.aligner.offset_ns, "drift_ppm": d.aligner.drift_ppm,
                           "converged": d.aligner.converged, "epochs": d.aligner.epochs,
                           "dropped": int(store.dropped[d.index])}
                          for d in p.devices.values()]}
             for p in pm.ports]
    return {"kind": "state", "ports": ports}


def child_main() -> int:
    """``python -m service.ioproc``: the first stdin line is the set-up (JSON), then commands."""
    # Ctrl-C and systemd's SIGTERM are the daemon's to handle: it stops this process (or, gone, closes stdin)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    cmd_fd = sys.stdin.fileno()
    pending = b""
    while b"\n" not in pending:                           # the set-up line, unbuffered: commands follow it
        chunk = os.read(cmd_fd, 65536)
        if not chunk:
            return 0
        pending += chunk
    line, pending = pending.split(b"\n", 1)
    setup = json.loads(line)
    frames_fd = sys.stdout.fileno()
    sys.stdout = sys.stderr                               # a stray print must not corrupt the frames
    from service import sensorcal, systemd
    systemd.setup_logging(setup.get("log_level", "INFO"))
    out = _Outbox(frames_fd)
    calstore = sensorcal.Store(setup["calstore"]) if setup.get("calstore") else None
    isps = [IspConfig(**i) for i in setup["isps"]]
    pm = PortManager(isps, io_period_s=setup["io_period_s"], calstore=calstore, segments=setup["segments"])
    store = _CycleStore(pm.store.segments)
    pm.store = store
    raw = _RawBatch()
    devs = {d.segment: d for _, d in pm.device_stats()}
    os.set_blocking(cmd_fd, False)
    next_state = 0.0

    def commands() -> bool:
        nonlocal pending
        try:
            data = os.read(cmd_fd, 65536)
        except BlockingIOError:
            data = b""
        else:
            if not data:
                return False                               # the daemon is gone
        pending += data
        *lines, pending = pending.split(b"\n")
        for line in lines:
            try:
                c = json.loads(line)
                if c["cmd"] == "stop":
                    return False
                if c["cmd"] == "raw":
                    pm.recorder = raw if c["on"] else None
                elif c["cmd"] == "capture":
                    devs[c["segment"]].capture = [] if c["on"] else None
                elif c["cmd"] == "cal":
                    d = devs[c["segment"]]
                    d.cal = calib.SensorCalibration.from_dict(c["cal"]) if c["cal"] else None
                    d.cal_key = c.get("key") or d.cal_key
            except (ValueError, KeyError, TypeError) as e:   # a bad command is logged, not fatal
                log.error("I/O process: bad command %r: %s", line[:200], e)
        return True

    def cycle() -> None:
        nonlocal next_state
        fr = store.frame()
        if fr is not None and not out.put(b"S", fr[0]):
            store.dropped += fr[1]
        if raw.records:
            out.put(b"P", pickle.dumps({"kind": "raw", "records": raw.records}, protocol=5))
            raw.records = []
        for d in devs.values():
            if d.capture:
                out.put(b"P", pickle.dumps({"kind": "capture", "segment": d.segment,
                                            "rows": np.concatenate(d.capture)}, protocol=5))
                d.capture = []
        now = time.monotonic()
        if now >= next_state:
            out.put(b"P", pickle.dumps(_state(pm, store), protocol=5))
            next_state = now + STATE_EVERY_S
        out.flush()

    try:
        while commands():
            t0 = time.monotonic()
            try:
                pm._iterate()
            except Exception:                             # never let the I/O die
                log.exception("unexpected error in the I/O process")
                time.sleep(0.05)
            cycle()
            rest = pm.io_period_s - (time.monotonic() - t0)
            if rest > 0:
                time.sleep(rest)
    finally:
        for p in pm.ports:
            pm._close(p, reopen=False)
    return 0


# --- the daemon's side

class _PortMirror:
    def __init__(self, url: str, devices: dict):
        self.url = url
        self.is_open = False
        self.reconnects = self.errors = self.opens = self.bytes = self.unknown_device = 0
        self.first_rx_after_open_ns = 0
        self.last_error = ""
        self.devices = devices
        self.decoder = SimpleNamespace(counters=SimpleNamespace(**_zero_counters()))


def _zero_counters() -> dict:
    return Counters().as_dict()


class _DeviceMirror:
    """A device of the child, as health and the calibration procedures see it."""

    def __init__(self, owner: "IoProcess", segment: str, device: int, index: int):
        self._owner = owner
        self.segment, self.device, self.index = segment, device, index
        self.serial = None
        self.samples = 0
        self.rate_hz = 0.0
        self.cal_key = ""
        self._cal = None
        self._cal_dict = None
        self._capture = None
        self.dropped = 0
        self.aligner = SimpleNamespace(offset_ns=0.0, drift_ppm=0.0, converged=False, epochs=0)

    @property
    def cal(self):
        return self._cal

    @cal.setter
    def cal(self, c) -> None:                   # a procedure's result: applied by the child from now on
        self._cal = c
        self._cal_dict = c.to_dict() if c is not None else None
        self._owner._command({"cmd": "cal", "segment": self.segment, "cal": self._cal_dict, "key": self.cal_key})

    @property
    def capture(self):
        return self._capture

    @capture.setter
    def capture(self, v) -> None:
        self._capture = v
        self._owner._command({"cmd": "capture", "segment": self.segment, "on": v is not None})

    def _update(self, s: dict) -> None:
        for k in ("serial", "samples", "rate_hz", "cal_key", "dropped"):
            setattr(self, k, s[k])
        self.aligner = SimpleNamespace(offset_ns=s["offset_ns"], drift_ppm=s["drift_ppm"],
                                       converged=s["converged"], epochs=s["epochs"])
        if s["cal"] != self._cal_dict:
            self._cal_dict = s["cal"]
            self._cal = calib.SensorCalibration.from_dict(s["cal"]) if s["cal"] else None


class IoProcess:
    """The daemon's handle on the I/O process (see the module's docstring)."""

    def __init__(self, isps: list[IspConfig], segments: list[str], io_period_s: float, calstore=None,
                 buffer_capacity: int = 8192):
        self.store = SampleStore(segments, buffer_capacity)
        self._setup = {"isps": [i.model_dump() for i in isps], "segments": list(segments),
                       "io_period_s": io_period_s, "calstore": str(calstore.dir) if calstore is not None else None,
                       "log_level": logging.getLevelName(logging.getLogger().getEffectiveLevel())}
        self.ports = []
        self._devs: dict[str, _DeviceMirror] = {}
        for url, g in by_port(isps).items():
            devices = {}
            for i in g:
                d = _DeviceMirror(self, i.segment, i.device, self.store.index[i.segment])
                devices[i.device] = self._devs[i.segment] = d
            self.ports.append(_PortMirror(url, devices))
        self._recorder = None
        self._raw_tap = None
        self.next_tick_ns = 0             # the PortManager's: the child's reads cannot hold up the loop
        self.restarts = 0
        self.pid = None
        self._proc: subprocess.Popen | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # the attributes the daemon sets, forwarded to the child
    @property
    def recorder(self):
        return self._recorder

    @recorder.setter
    def recorder(self, r) -> None:
        self._recorder = r
        self._raw_wanted()

    @property
    def raw_tap(self):
        return self._raw_tap

    @raw_tap.setter
    def raw_tap(self, t) -> None:
        self._raw_tap = t
        self._raw_wanted()

    def _raw_wanted(self) -> None:
        self._command({"cmd": "raw", "on": self._recorder is not None or self._raw_tap is not None})

    def device_stats(self):
        for p in self.ports:
            for d in p.devices.values():
                yield p, d

    def _command(self, c: dict) -> None:
        with self._lock:
            proc = self._proc
            if proc is None or proc.poll() is not None:
                return                     # sent again (as state) when the child starts
            try:
                proc.stdin.write((json.dumps(c) + "\n").encode())
                proc.stdin.flush()
            except (BrokenPipeError, OSError, ValueError):
                pass

    # --- lifecycle
    def start(self) -> None:
        self._spawn()
        self._thread = threading.Thread(target=self._run, name="isptrack-io-rx", daemon=True)
        self._thread.start()

    def _spawn(self) -> None:
        with self._lock:
            # the reader needs no compiled kernels: without numba (LLVM) it takes ~60 MB instead of ~110
            self._proc = subprocess.Popen([sys.executable, "-m", "service.ioproc"], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, bufsize=0, env=dict(os.environ, ISPTRACK_JIT="0"))
            self.pid = self._proc.pid
            self._proc.stdin.write((json.dumps(self._setup) + "\n").encode())
            self._proc.stdin.flush()
        # what the daemon has set since it started (a restarted child knows nothing)
        self._raw_wanted()
        for d in self._devs.values():
            if d._capture is not None:
                self._command({"cmd": "capture", "segment": d.segment, "on": True})
        log.info("I/O process %d started", self.pid)

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        self._command({"cmd": "stop"})
        with self._lock:
            proc = self._proc
        if proc is not None:
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(1.0)
            for f in (proc.stdin, proc.stdout):
                try:
                    f.close()
                except OSError:
                    pass
        if self._thread is not None:
            self._thread.join(timeout)

    # --- the receiving thread
    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._receive(self._proc.stdout)
            except Exception:
                log.exception("reading the I/O process")
            if self._stop.is_set():
                break
            code = self._proc.wait()
            log.error("I/O process %d ended (status %s): starting it again", self.pid, code)
            self.restarts += 1
            if self._stop.wait(0.5):
                break
            self._spawn()

    @staticmethod
    def _read_exact(f, n: int) -> bytes | None:
        """n bytes from the pipe (reads may return less), or None at its end."""
        buf = bytearray()
        while len(buf) < n:
            chunk = f.read(n - len(buf))
            if not chunk:
                return None
            buf += chunk
        return bytes(buf)

    def _receive(self, f) -> None:
        while True:
            hdr = self._read_exact(f, _HDR.size)
            if hdr is None:
                return                                        # end of file: the child is gone
            n, kind = _HDR.unpack(hdr)
            body = self._read_exact(f, n - 1)
            if body is None:
                return
            if kind == ord("S"):
                self._samples(body)
            else:
                self._message(pickle.loads(body))

    def _samples(self, body: bytes) -> None:
        S = len(self.store.segments)
        K = struct.unpack_from("<q", body)[0]
        counts = np.frombuffer(body, dtype=np.int64, count=S, offset=8)
        rows = np.frombuffer(body, dtype=np.float64, count=S * K * WIDTH, offset=8 + 8 * S).reshape(S, K, WIDTH)
        for i in np.flatnonzero(counts):
            self.store.push(int(i), rows[i, :counts[i]])

    def _message(self, m: dict) -> None:
        kind = m.get("kind")
        if kind == "state":
            for p, s in zip(self.ports, m["ports"]):
                p.is_open, p.reconnects, p.errors, p.opens = s["open"], s["reconnects"], s["errors"], s["opens"]
                p.last_error, p.bytes, p.unknown_device = s["last_error"], s["bytes"], s["unknown_device"]
                p.first_rx_after_open_ns = s["first_rx_after_open_ns"]
                p.decoder = SimpleNamespace(counters=SimpleNamespace(**s["counters"]))
                for d, ds in zip(p.devices.values(), s["devices"]):
                    d._update(ds)
        elif kind == "raw":
            rec, tap = self._recorder, self._raw_tap
            for r in m["records"]:
                if rec is not None:
                    rec.write(r)
                if tap is not None:
                    tap.append(r)
        elif kind == "capture":
            d = self._devs.get(m["segment"])
            if d is not None and d._capture is not None:
                d._capture.append(m["rows"])


if __name__ == "__main__":
    sys.exit(child_main())
