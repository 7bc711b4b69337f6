"""The serial I/O in its own process, so that it never holds the fusion loop's interpreter lock.

In one interpreter the I/O thread (reading, decoding and aligning 15 ISPs) and the loop take turns at
one lock, and a tick that wakes while the I/O thread holds it starts late: at a 1 kHz loop that made
about 7 % of ticks overrun, against 0.35 % for the same loop alone (docs/daemon.md). Here a child
process (``python -m service.ioproc``) runs an ordinary :class:`service.ports.PortManager` and sends, once
per I/O cycle, everything it has decoded as one frame on its stdout; a thread of the daemon reads those
frames (blocking reads, which release the lock) and copies the samples into the daemon's
:class:`SampleStore`, which the loop drains as before.

:class:`IoProcess` is the :class:`service.reader.Reader` the daemon uses in place of a PortManager:
``store``, ``status()`` (the child's devices, refreshed ten times a second), the recorder and the raw tap
(raw records come over while either is set, and are written here), sensor calibrations and captures for
calibration procedures (commands to the child), ``start()`` and ``stop()``. If the child dies it is
started again; if the daemon dies, the child sees its stdin close and exits.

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
import select
import signal
import struct
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from isptrack import calib
from isptrack.rows import WIDTH
from isptrack.rows import empty as empty_rows
from service import realtime
from service.ports import PortManager, SampleStore, by_port
from service.reader import DeviceStatus, Reader

if TYPE_CHECKING:
    from isptrack.config import IspConfig


@dataclass(frozen=True)
class IspSpec:
    """One ``[[isp]]`` as the I/O process gets it: the daemon's validated :class:`isptrack.config.IspConfig`,
    dumped. The child reads the ports without importing the configuration's models (pydantic, the body
    model and the fusion's registry: some 12 MB of its memory, and of its spare's); the fields are
    IspConfig's (tests/test_ioproc.py holds them equal)."""

    segment: str
    port: str
    baud: int = 115200
    protocol: str = "binary"
    device: int = 0
    acc_lsb: float | None = None
    gyr_lsb: float | None = None
    mag_lsb: float | None = None
    low_latency: bool = True

log = logging.getLogger("isptrack.ioproc")

STATE_EVERY_S = 0.1
OUTBOX_MAX = 8 << 20          # bytes waiting for the daemon to read; beyond this, frames are dropped
_HDR = struct.Struct("<IB")
MAX_FRAME = 256 << 20         # no frame is larger: a header saying so means the stream is broken
HANG_S = 3.0                  # a child silent this long hangs (it reports its state every STATE_EVERY_S)
RESTART_MIN_S, RESTART_MAX_S = 0.2, 30.0   # restarts of a child that keeps crashing back off up to this
RESTART_BURST, RESTART_WINDOW_S = 5, 10.0  # one that streamed: restarted at once, 5 times in 10 s at most
SPARE_AFTER_S = 0.5           # a spare child is started this long after a child starts (not to slow its start)


class _Hung(Exception):
    """The child sent nothing for ``hang_s``."""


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
    """Every device's status as plain fields (its calibration as a dict), samples this process dropped
    counted as lost."""
    devices = []
    for s in pm.status():
        f = dict(s.__dict__)
        f["lost"] += int(store.dropped[s.index])
        f["cal"] = s.cal.to_dict() if s.cal is not None else None
        devices.append(f)
    return {"kind": "state", "devices": devices}


def child_main() -> int:
    """``python -m service.ioproc``: the first stdin line is the set-up (JSON), then commands. Everything is
    imported before the set-up is read, so that a spare child waiting for it starts at once."""
    from service import sensorcal, systemd
    realtime.name_thread("isptrack-io")                  # ps and top tell it from the daemon's threads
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
    systemd.setup_logging(setup.get("log_level", "INFO"))
    out = _Outbox(frames_fd)
    calstore = sensorcal.Store(setup["calstore"]) if setup.get("calstore") else None
    isps = [IspSpec(**i) for i in setup["isps"]]
    pm = PortManager(isps, io_period_s=setup["io_period_s"], calstore=calstore, segments=setup["segments"])
    # a restarted child: the clock drifts (and serials) the one before had fitted, so that instants are right
    # from the first second (ClockAligner.carry_in)
    pm.carry_in(setup.get("carry", {}))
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
                    pm.set_recorder(raw if c["on"] else None)
                elif c["cmd"] == "capture":
                    seg = devs[c["segment"]].segment
                    pm.start_capture(seg) if c["on"] else pm.stop_capture(seg)
                elif c["cmd"] == "cal":
                    pm.set_calibration(devs[c["segment"]].segment,
                                       calib.SensorCalibration.from_dict(c["cal"]) if c["cal"] else None,
                                       c.get("key"))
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
        for seg in pm.capturing:
            rows = pm.captured(seg, clear=True)
            if len(rows):
                out.put(b"P", pickle.dumps({"kind": "capture", "segment": seg, "rows": rows}, protocol=5))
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

class IoProcess(Reader):
    """The daemon's handle on the I/O process (see the module's docstring): the :class:`Reader` interface
    over the child. ``status()`` is the child's last state (ten times a second); calibrations, captures,
    the recorder and the raw tap are commands to it, sent again when a restarted child starts."""

    def __init__(self, isps: list[IspConfig], segments: list[str], io_period_s: float, calstore=None,
                 buffer_capacity: int = 8192, spare: bool = True):
        self.store = SampleStore(segments, buffer_capacity)
        self._setup = {"isps": [i.model_dump() for i in isps], "segments": list(segments),
                       "io_period_s": io_period_s, "calstore": str(calstore.dir) if calstore is not None else None,
                       "log_level": logging.getLevelName(logging.getLogger().getEffectiveLevel())}
        # until the child reports: every configured device, closed, nothing received
        self._status = [DeviceStatus(i.segment, self.store.index[i.segment], url, i.device, None, False, 0.0, 0,
                                     0, 0, 0, 0, 0, 0.0, 0.0, False, None, "", None)
                        for url, g in by_port(isps).items() for i in g]
        self._cal_dicts: dict[str, dict | None] = {}       # the child's calibrations, and their objects
        self._cals: dict[str, object] = {}
        self._captures: dict[str, list[np.ndarray]] = {}
        self._recorder = None
        self._raw_tap = None
        self.next_tick_ns = 0             # the PortManager's: the child's reads cannot hold up the loop
        self.restarts = 0
        self.bad_frames = 0               # frames from the child that could not be used (counted, skipped)
        self.last_error: str | None = None
        self.last_rx = time.monotonic()   # when the child last sent anything (health, the watchdog)
        self.hang_s = HANG_S
        self.pid = None
        self._proc: subprocess.Popen | None = None
        self.keep_spare = spare           # a child started ahead, waiting for its set-up: restarts skip imports
        self._carry0: dict = {}           # carry_in's: clock drifts for the first child
        self._spare: subprocess.Popen | None = None
        self._spawned = 0.0
        self._streamed = False            # the running child has sent samples
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # --- the Reader interface
    @property
    def spare_pid(self) -> int | None:
        """The waiting spare child's pid (health ``io.spare``), or None."""
        sp = self._spare
        return sp.pid if sp is not None else None

    def progress_age_s(self) -> float:
        """Seconds since the child last sent anything (ten times a second while it runs)."""
        return time.monotonic() - self.last_rx

    def status(self) -> list[DeviceStatus]:
        return list(self._status)

    @property
    def recorder(self):
        return self._recorder

    def set_recorder(self, recorder) -> None:
        self._recorder = recorder
        self._raw_wanted()

    @property
    def raw_tap(self):
        return self._raw_tap

    def set_raw_tap(self, tap) -> None:
        self._raw_tap = tap
        self._raw_wanted()

    def carry_in(self, carry: dict) -> None:
        """Clock drifts to start with (``PortManager.carry_in``'s argument), for the children started from now
        on; before :meth:`start`, the first one."""
        self._carry0 = dict(carry)

    def set_calibration(self, segment: str, cal, key: str | None = None) -> None:
        self._command({"cmd": "cal", "segment": segment, "cal": cal.to_dict() if cal is not None else None,
                       "key": key or self.device(segment).cal_key})

    def start_capture(self, segment: str) -> None:
        self._captures[segment] = []
        self._command({"cmd": "capture", "segment": segment, "on": True})

    def captured(self, segment: str) -> np.ndarray:
        cap = list(self._captures.get(segment) or ())
        return np.concatenate(cap) if cap else empty_rows(0)

    def stop_capture(self, segment: str) -> None:
        self._captures.pop(segment, None)
        self._command({"cmd": "capture", "segment": segment, "on": False})

    def _raw_wanted(self) -> None:
        self._command({"cmd": "raw", "on": self._recorder is not None or self._raw_tap is not None})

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

    @staticmethod
    def _launch() -> subprocess.Popen:
        # never numba (LLVM): ~60 MB instead of ~110; the decoder's kernel runs when built ahead of time
        return subprocess.Popen([sys.executable, "-m", "service.ioproc"], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, bufsize=0, env=dict(os.environ, ISPTRACK_NUMBA="0"))

    def _spawn(self) -> None:
        with self._lock:
            spare, self._spare = self._spare, None
            if spare is not None and spare.poll() is None:
                self._proc = spare                     # imported already: it only opens the ports
            else:
                self._drop(spare)
                self._proc = self._launch()
            self._spawned = time.monotonic()
            self.pid = self._proc.pid
            # what the child before fitted (its last state): its successor carries the packs' drifts
            carry = dict(self._carry0)         # what the daemon kept from its last run (until the child says)
            carry.update({d.segment: (d.serial, d.clock_carry) for d in self._status
                          if d.clock_carry is not None and d.serial is not None})
            self._proc.stdin.write((json.dumps(dict(self._setup, carry=carry)) + "\n").encode())
            self._proc.stdin.flush()
        # what the daemon has set since it started (a restarted child knows nothing)
        self._raw_wanted()
        for seg in list(self._captures):
            self._command({"cmd": "capture", "segment": seg, "on": True})
        log.info("I/O process %d started", self.pid)

    @staticmethod
    def _drop(proc: subprocess.Popen | None) -> None:
        """End a child that never got its set-up (the spare)."""
        if proc is not None:
            proc.kill()
            proc.wait()
            proc.stdin.close()
            proc.stdout.close()

    def _spare_up(self) -> None:
        """Start the spare child once the running one has been up a while (its imports, ~0.5 s of a core,
        would otherwise slow the start that matters)."""
        if self.keep_spare and self._spare is None and time.monotonic() - self._spawned > SPARE_AFTER_S:
            with self._lock:
                if not self._stop.is_set():
                    self._spare = self._launch()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        self._command({"cmd": "stop"})
        with self._lock:
            spare, self._spare = self._spare, None
            proc = self._proc
        self._drop(spare)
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
        realtime.name_thread()
        if self.rt_priority > 0:
            realtime.set_fifo(self.rt_priority)
        backoff = RESTART_MIN_S
        deaths: list[float] = []
        while not self._stop.is_set():
            self._streamed = False
            why = "ended"
            try:
                why = self._receive(self._proc.stdout)
            except Exception as e:                # a framing error: the stream cannot be trusted any more
                log.exception("reading the I/O process")
                why = f"sent a broken stream ({e})"
            if self._stop.is_set():
                break
            proc = self._proc
            if proc.poll() is None:               # alive but hung or garbling: it must go before we wait
                proc.kill()
            code = proc.wait()
            self.restarts += 1
            self.last_error = f"I/O process {self.pid} {why} (status {code})"
            # a child that streamed samples is restarted at once (a kill, a one-off crash), unless that
            # happened more than RESTART_BURST times in RESTART_WINDOW_S; one that dies before it streams
            # (a crash loop), ever more slowly: 0.2 s doubling up to 30 s
            now = time.monotonic()
            deaths = [t for t in deaths if now - t < RESTART_WINDOW_S] + [now]
            if self._streamed and len(deaths) <= RESTART_BURST:
                backoff, wait = RESTART_MIN_S, 0.0
            else:
                wait, backoff = backoff, min(RESTART_MAX_S, backoff * 2)
            log.error("%s: starting it again in %.1f s", self.last_error, wait)
            if self._stop.wait(wait):
                break
            self._spawn()

    def _read_exact(self, f, n: int) -> bytearray | None:
        """n bytes from the pipe (reads may return less), or None at its end; :class:`_Hung` when nothing
        came for ``hang_s`` (the child reports its state ten times a second, so silence means it hangs)."""
        buf = bytearray()
        while len(buf) < n:
            if not select.select([f], [], [], self.hang_s)[0]:
                raise _Hung()
            chunk = f.read(n - len(buf))
            if not chunk:
                return None
            buf += chunk
        return buf          # a bytearray: the sample rows read from it are writeable, as kernels take them

    def _receive(self, f) -> str:
        """Frames from the child until its end; one that cannot be used is counted and skipped. Returns
        why it stopped."""
        while True:
            try:
                hdr = self._read_exact(f, _HDR.size)
                if hdr is None:
                    return "ended"                            # end of file: the child is gone
                n, kind = _HDR.unpack(hdr)
                if not 1 <= n <= MAX_FRAME:
                    raise ValueError(f"a frame of {n} bytes")
                body = self._read_exact(f, n - 1)
            except _Hung:
                return f"sent nothing for {self.hang_s:.0f} s (hung)"
            if body is None:
                return "ended"
            self.last_rx = time.monotonic()
            if self._spare is None:
                self._spare_up()
            try:
                if kind == ord("S"):
                    self._samples(body)
                else:
                    self._message(pickle.loads(body))
            except Exception as e:                # one bad frame: counted, the stream goes on
                self.bad_frames += 1
                if self.bad_frames <= 10 or self.bad_frames % 1000 == 0:
                    log.warning("I/O process frame %d unusable (%s: %s): skipped", self.bad_frames,
                                type(e).__name__, e)

    def _samples(self, body: bytearray) -> None:
        S = len(self.store.segments)
        K = struct.unpack_from("<q", body)[0]
        counts = np.frombuffer(body, dtype=np.int64, count=S, offset=8)
        rows = np.frombuffer(body, dtype=np.float64, count=S * K * WIDTH, offset=8 + 8 * S).reshape(S, K, WIDTH)
        self.store.push_many(rows, counts)
        self._streamed = True

    def _message(self, m: dict) -> None:
        kind = m.get("kind")
        if kind == "state":
            out = []
            for f in m["devices"]:
                seg, cd = f["segment"], f["cal"]
                if cd != self._cal_dicts.get(seg):
                    self._cal_dicts[seg] = cd
                    self._cals[seg] = calib.SensorCalibration.from_dict(cd) if cd else None
                out.append(DeviceStatus(**{**f, "cal": self._cals.get(seg)}))
            self._status = out
        elif kind == "raw":
            rec, tap = self._recorder, self._raw_tap
            for r in m["records"]:
                if rec is not None:
                    rec.write(r)
                if tap is not None and r["k"] == "s":       # a swap record is the recording's alone
                    tap.append(r)
        elif kind == "capture":
            cap = self._captures.get(m["segment"])
            if cap is not None:
                cap.append(m["rows"])

if __name__ == "__main__":
    sys.exit(child_main())
