"""Replay of a raw recording: its samples fed to the ports' ingestion as if they arrived at their recorded
receive times (``isptrackd --replay FILE [--fast]``, docs/recording.md).

A record (one read of one ISP) is due at the first tick whose deadline is at least its receive time and
every earlier record's (the file's order: a record never overtakes one before it). The records are read
ahead of the loop (:class:`ReadAhead`: a second of them with ``--fast``, a tenth in real time), each
segment's reads mapped to host time in one call (``ClockAligner.update_reads``) and made into rows at once;
each tick then takes every segment's due rows with one search and one gather (``PortManager.ingest_many``).
With ``--fast`` the reading ahead runs in a process of its own (``python -m service.replay_reader``, its
chunks sent down a socket, which holds the next while the loop works through the last, and taken off it by
the loop), on the machine's other core. The frames are bit for bit those of feeding the records one by one
through ``PortManager.ingest`` as the live reader does (``batch=False``, the reference: tests/test_record.py
holds the three to the same rows tick by tick). What runs ahead is only what health shows of the clocks and
the sample counts: up to one read-ahead.
"""

from __future__ import annotations

import json
import pickle
import socket
import subprocess

import numpy as np

from isptrack import calib, kernels, recording
from isptrack.rows import WIDTH
from service.isptrackd import Reader, start_reader
from service.ports import PortManager
from service.replay_reader import LEN as _LEN
from service.replay_reader import ReadAhead

AHEAD_NS = 100_000_000     # how far past the tick's deadline records are read, mapped and made into rows ...
AHEAD_FAST_NS = 1_000_000_000   # ... and with --fast (fewer, larger batches: no tick waits for the clock)
_SEG = np.int64(1) << 58    # segment i's rows are keyed i * _SEG + their due time (monotonic ns): one sort


class _ClockView:
    """What health reads of a segment's clock (a ClockAligner's diagnostics), as the read-ahead process
    last reported it."""

    def __init__(self, st: dict):
        self.offset_ns, self.drift_ppm, self.converged = st["offset_ns"], st["drift_ppm"], st["converged"]
        self.carried_ppm, self.epochs, self._arrival, self._carry = (st["carried_ppm"], st["epochs"],
                                                                      st["arrival"], st["carry"])

    def arrival_ms(self, q: float) -> float | None:
        return self._arrival.get(q)

    def carry_out(self):
        return self._carry


class ReplayError(RuntimeError):
    """The replay cannot go on (its reading process died): the daemon stops with this message."""


def _recv_exactly(sock: socket.socket, n: int) -> bytearray:
    """n bytes off the stream socket, in one ``recv_into(MSG_WAITALL)`` (more only where a signal cut it
    short); EOFError where the other end closed first."""
    buf = bytearray(n)
    view, got = memoryview(buf), 0
    while got < n:
        k = sock.recv_into(view[got:], n - got, socket.MSG_WAITALL)
        if k == 0:
            raise EOFError(f"{got} of {n} bytes")
        got += k
    return buf


class ReplayFeeder:
    """Feeds a raw recording into the pipeline as if its samples arrived at their recorded receive times.
    ``batch=False``: record by record (the reference); ``process`` (default: with ``fast``): the records
    read ahead by a process of their own."""

    def __init__(self, path: str, ports: PortManager, fast: bool, batch: bool = True, process: bool | None = None,
                 reader: Reader | None = None):
        self.f = open(path, "rb")
        self.records = recording.read(self.f)
        self.header = next(self.records)
        if self.header.get("k") != "header":
            raise ValueError(f"{path} is not an isptrack raw recording")
        self.fast = fast
        self.batch = batch
        self.devs = {d.segment: d for _, d in ports.device_stats()}     # the thread reader's own devices
        self.ports = ports
        cals = self.header.get("sensor_calibration") or {}
        for seg in self.devs:
            c = cals.get(seg)
            ports.set_calibration(seg, calib.SensorCalibration.from_dict(c) if c else None,
                                  self.devs[seg].cal_key or "replay")
        self.t0 = int(self.header["t0_mono_ns"])
        self.wall_off = int(self.header["wall_minus_mono_ns"])
        self.pending = None
        self.done = False
        self.samples = 0
        self.bad_records = 0        # records that could not be used (a damaged file): skipped, counted
        # the batch path's rows read ahead: flat (M, WIDTH), segment by segment, keyed (M,) as _SEG says;
        # segment i's are [cursor[i], end[i]), those before cursor[i] handed over
        S = len(ports.store.segments)
        self._index = ports.store.index
        self._rows = np.zeros((0, WIDTH))
        self._keys = np.zeros(0, dtype=np.int64)
        self._cursor = np.zeros(S, dtype=np.int64)
        self._end = np.zeros(S, dtype=np.int64)
        self._seg_key = np.arange(S, dtype=np.int64) * _SEG
        self._ar = np.arange(64)
        self._compiled = kernels.ENABLED
        self._counts = np.zeros(S, dtype=np.int64)
        self._ahead = -1            # records are read up to this due time
        self._eof = False
        self._step = AHEAD_FAST_NS if fast else AHEAD_NS
        self._proc: subprocess.Popen | None = None
        self._sock: socket.socket | None = None
        self._ra: ReadAhead | None = None
        if batch and (fast if process is None else process):
            # ``reader``: the process already started (service.isptrackd: beside the daemon's imports)
            self._proc, self._sock = reader if reader is not None else start_reader()
            self._proc.stdin.write(json.dumps({"path": path, "segments": sorted(self.devs),
                                               "start_ns": self.t0, "step_ns": self._step}).encode() + b"\n")
            self._proc.stdin.close()
            # the loop takes each chunk off the socket when it needs it: the process wrote it into the
            # socket's buffers meanwhile (docs/daemon.md: a receiving thread, which took them as they came,
            # made the loop's zenoh puts wait on the interpreter lock: 3-8 % of the replay)
        elif batch:
            self._ra = ReadAhead(self.records, self.devs)

    def _receive(self):
        """The next chunk off the socket, unpickled; :class:`ReplayError` where the process ended first."""
        try:
            return pickle.loads(_recv_exactly(self._sock, _LEN.unpack(_recv_exactly(self._sock, _LEN.size))[0]))
        except (EOFError, pickle.UnpicklingError, OSError, ValueError) as e:
            code = self._proc.poll()
            raise ReplayError(f"the replay's reading process ended before the recording did "
                              f"({type(e).__name__}; exit status {code if code is not None else 'none yet'})") from e

    def close(self) -> None:
        if self._proc is not None:
            self._sock.close()                  # the process's next write fails: it exits
            try:
                self._proc.wait(5)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
            self._proc = None
        self.f.close()

    def feed(self, until_ns: int, into=None) -> None:
        """Hand over every record due by ``until_ns`` (a tick's deadline, monotonic ns): to the port manager's
        buffer, or the batch path's straight to ``into(rows, counts)`` (the loop's ``Tracker.push_many``)."""
        if not self.batch:
            return self._feed_each(until_ns)
        while self._ahead < until_ns and not self._eof:
            self._append(*self._next(max(until_ns, self._ahead) + self._step))
        u = min(int(until_ns), int(_SEG) - 1)       # "everything": as far as a segment's keys go
        if self._compiled:                          # the same in two calls (kernels.replay_due, replay_gather)
            counts = self._counts
            K = kernels.replay_due(self._keys, self._seg_key, u, self._cursor, self._end, counts)
            if K:
                rows = np.empty((len(counts), K, WIDTH))
                kernels.replay_gather(self._rows, self._cursor, counts, rows)
                self.ports.ingest_many(rows, counts, into)
                self.samples += int(counts.sum())
        else:
            ends = np.searchsorted(self._keys, self._seg_key + u, side="right")
            counts = ends - self._cursor
            K = int(counts.max()) if len(counts) else 0
            if K:
                if K > len(self._ar):
                    self._ar = np.arange(2 * K)
                idx = np.minimum(self._cursor[:, None] + self._ar[:K], len(self._rows) - 1)
                self.ports.ingest_many(self._rows[idx], counts, into)
                self._cursor = ends
                self.samples += int(counts.sum())
        if self._eof and (self._cursor == self._end).all():
            self.done = True

    def _next(self, limit: int) -> tuple[int, bool, dict]:
        """The next records read ahead: (the due time they reach, whether the file ended, per segment its
        rows and their due times)."""
        if self._proc is None:
            new = self._ra.read(limit)
            self.bad_records = self._ra.bad
            return limit, self._ra.eof, new
        reached, eof, new, status, self.bad_records = self._receive()
        for seg, st in status.items():       # what health shows: the process's clocks and counters
            d = self.devs[seg]
            d.serial, d.samples, d.rate_hz, d.aligner = st["serial"], st["samples"], st["rate_hz"], _ClockView(st)
        return reached, eof, new

    def _append(self, reached: int, eof: bool, new: dict) -> None:
        """Rows read ahead, after those not yet handed over, segment by segment."""
        self._ahead, self._eof = reached, eof
        if not new:
            return
        rows, keys = [], []
        cursor, end = self._cursor, self._end
        new_end = np.zeros_like(end)
        n = 0
        for seg, i in sorted(self._index.items(), key=lambda x: x[1]):
            a, b = int(cursor[i]), int(end[i])
            rows.append(self._rows[a:b])
            keys.append(self._keys[a:b])
            n += b - a
            got = new.get(seg)
            if got is not None:
                rows.append(got[0])
                keys.append(got[1] + self._seg_key[i])
                n += len(got[0])
            new_end[i] = n
        self._rows = np.concatenate(rows)
        self._keys = np.concatenate(keys)
        self._cursor = np.concatenate([[0], new_end[:-1]]).astype(np.int64)
        self._end = new_end

    def _feed_each(self, until_ns: int) -> None:
        """The reference: record by record through ``PortManager.ingest``, as the live reader hands reads."""
        while True:
            if self.pending is None:
                try:
                    self.pending = next(self.records)
                except StopIteration:
                    self.done = True
                    return
            r = self.pending
            k = recording.sample_kind(r)
            if k is None or k == "bad":
                self.pending = None
                self.bad_records += k == "bad"
                continue
            if r["rx"] > until_ns:
                return
            d = self.devs.get(r["seg"])
            if d is not None and k == "swap":
                self.ports.identify(d, r["serial"], swapped=True)
            elif d is not None:
                t_us, rs, gyr, acc, mag = recording.values(r)
                self.ports.ingest(d, t_us, r["rx"], rs, gyr, acc, mag)
                self.samples += len(t_us)
            self.pending = None
