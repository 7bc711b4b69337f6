"""Replay of a raw recording: its samples fed to the ports' ingestion as if they arrived at their recorded
receive times (``isptrackd --replay FILE [--fast]``, docs/recording.md).

A record (one read of one ISP) is due at the first tick whose deadline is at least its receive time and
every earlier record's (the file's order: a record never overtakes one before it). The feeder reads the
file a quarter of a second of records ahead of the loop, maps each segment's reads to host time in one
call (``ClockAligner.update_reads``) and makes their rows at once; each tick then takes every segment's
due rows with one search and one gather (``PortManager.ingest_many``). The frames are bit for bit those
of feeding the records one by one through ``PortManager.ingest`` as the live reader does (``batch=False``,
the reference: tests/test_record.py holds the two to the same rows tick by tick). What runs ahead is only
what health shows of the clocks and the sample counts: up to one read-ahead in a replay.
"""

from __future__ import annotations

import itertools

import numpy as np

from isptrack import calib, recording
from isptrack.rows import WIDTH
from isptrack.rows import make as make_rows
from service.ports import PortManager

AHEAD_NS = 250_000_000      # how far past the tick's deadline records are read, mapped and made into rows
_SEG = np.int64(1) << 58    # segment i's rows are keyed i * _SEG + their due time (monotonic ns): one sort


class ReplayFeeder:
    """Feeds a raw recording into the pipeline as if its samples arrived at their recorded receive times."""

    def __init__(self, path: str, ports: PortManager, fast: bool, batch: bool = True):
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
        self._due = -1              # the largest receive time read so far (a record is due after it)
        self._ahead = -1            # records are read up to this due time
        self._eof = False

    def feed(self, until_ns: int) -> None:
        """Hand over every record due by ``until_ns`` (a tick's deadline, monotonic ns)."""
        if not self.batch:
            return self._feed_each(until_ns)
        while self._ahead < until_ns and not self._eof:
            self._read_ahead(max(until_ns, self._ahead) + AHEAD_NS)
        u = min(int(until_ns), int(_SEG) - 1)       # "everything": as far as a segment's keys go
        ends = np.searchsorted(self._keys, self._seg_key + u, side="right")
        counts = ends - self._cursor
        K = int(counts.max()) if len(counts) else 0
        if K:
            if K > len(self._ar):
                self._ar = np.arange(2 * K)
            idx = np.minimum(self._cursor[:, None] + self._ar[:K], len(self._rows) - 1)
            self.ports.ingest_many(self._rows[idx], counts)
            self._cursor = ends
            self.samples += int(counts.sum())
        if self._eof and (self._cursor == self._end).all():
            self.done = True

    def _read_ahead(self, limit: int) -> None:
        """Read the records due by ``limit``, map and make each segment's rows, and append them to those
        not yet handed over."""
        per_seg: dict[str, list] = {}
        due = self._due
        while True:
            r = self.pending
            if r is None:
                try:
                    r = next(self.records)
                except StopIteration:
                    self._eof = True
                    break
            k = r.get("k")
            if k != "s" and k != "swap":
                self.pending = None
                continue
            if max(due, r["rx"]) > limit:
                self.pending = r
                break
            self.pending = None
            due = max(due, r["rx"])
            if r["seg"] in self.devs:
                per_seg.setdefault(r["seg"], []).append((r, due))
        self._due = due
        self._ahead = limit
        if not per_seg:
            return
        rows, keys = [], []
        cursor, end = self._cursor, self._end
        new_end = np.zeros_like(end)
        n = 0
        for seg, i in sorted(self._index.items(), key=lambda x: x[1]):
            a, b = int(cursor[i]), int(end[i])
            rows.append(self._rows[a:b])
            keys.append(self._keys[a:b])
            recs = per_seg.get(seg)
            if recs:
                r_new, due_new = self._map(self.devs[seg], recs)
                rows.append(r_new)
                keys.append(due_new + self._seg_key[i])
                n += len(r_new)
            n += b - a
            new_end[i] = n
        self._rows = np.concatenate(rows)
        self._keys = np.concatenate(keys)
        self._cursor = np.concatenate([[0], new_end[:-1]])
        self._end = new_end

    def _map(self, d, recs: list) -> tuple[np.ndarray, np.ndarray]:
        """One segment's records (record, due time): the rows of their samples, host times mapped, and each
        row's due time. Runs of plain reads go to the clock in one call; a read beginning an epoch, and a
        swap, as ``PortManager.ingest`` and ``identify`` take them."""
        out_rows, out_due = [], []
        run: list = []

        def flush():
            if not run:
                return
            t_l = [r["t_us"] for r, _ in run]
            lens = np.array([len(t) for t in t_l], dtype=np.int64)
            starts = np.zeros(len(run) + 1, dtype=np.int64)
            np.cumsum(lens, out=starts[1:])
            t_us = np.fromiter(itertools.chain.from_iterable(t_l), np.int64, count=int(starts[-1]))
            v = np.frombuffer(b"".join(r["v"] for r, _ in run), dtype="<f8").reshape(-1, 9)
            rx = np.array([r["rx"] for r, _ in run], dtype=np.int64)
            host = d.aligner.update_reads(t_us, starts, rx.astype(np.float64))
            self.ports.count_reads(d, rx, lens)
            out_rows.append(make_rows(host, v[:, 0:3], v[:, 3:6], v[:, 6:9]))
            out_due.append(np.repeat(np.array([u for _, u in run], dtype=np.int64), lens))
            run.clear()

        for r, due in recs:
            if r["k"] == "swap":
                flush()
                self.ports.identify(d, r["serial"], swapped=True)
            elif r.get("rs") is not None:
                flush()
                t_us, rs, gyr, acc, mag = recording.values(r)
                host = d.aligner.update(t_us, r["rx"], rs)
                self.ports.count_reads(d, np.array([r["rx"]], dtype=np.int64), np.array([len(t_us)]))
                out_rows.append(make_rows(host, gyr, acc, mag))
                out_due.append(np.full(len(t_us), due, dtype=np.int64))
            else:
                run.append((r, due))
        flush()
        rows = np.concatenate(out_rows) if out_rows else np.zeros((0, WIDTH))
        return rows, (np.concatenate(out_due) if out_due else np.zeros(0, dtype=np.int64))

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
            k = r.get("k")
            if k != "s" and k != "swap":
                self.pending = None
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
