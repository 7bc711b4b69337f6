"""A replay's reading ahead (``service.replay``): a recording's records read in order up to a due time,
each segment's reads mapped to host time in one call and made into rows. With ``--fast`` it runs as a
process of its own (``python -m service.replay_reader``), which imports only what it needs of the reading
path (not the ports, the calibrations or zenoh): it is ready while the daemon still starts."""

from __future__ import annotations

import itertools
import json
import os
import pickle
import struct
import sys

import numpy as np

from isptrack import recording
from isptrack.rows import WIDTH
from isptrack.rows import make as make_rows
from service.devices import DeviceStats, count_reads, swap_device

LEN = struct.Struct("<Q")   # each chunk down the socket: its length, then its pickle
FIRST_NS = 100_000_000      # the process's first chunk: a tenth of a second of records, for the first tick


class ReadAhead:
    """A recording's records read in order up to a due time, each segment's mapped and made into rows:
    :meth:`read` gives, per segment, its rows (n, WIDTH) and their due times (n,) ns. ``devs`` are the
    segments' DeviceStats (their clocks and counters); records of other segments are skipped, their
    receive times still count for the due times."""

    def __init__(self, records, devs: dict[str, DeviceStats]):
        self.records = records
        self.devs = devs
        self.pending = None
        self.due = -1               # the largest receive time read so far (a record is due after it)
        self.eof = False
        self.bad = 0                # records that cannot be used (a damaged file): skipped

    def read(self, limit: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        per_seg: dict[str, list] = {}
        due = self.due
        while True:
            r = self.pending
            if r is None:
                try:
                    r = next(self.records)
                except StopIteration:
                    self.eof = True
                    break
            k = recording.sample_kind(r)
            if k is None or k == "bad":
                self.pending = None
                self.bad += k == "bad"
                continue
            if max(due, r["rx"]) > limit:
                self.pending = r
                break
            self.pending = None
            due = max(due, r["rx"])
            if r["seg"] in self.devs:
                per_seg.setdefault(r["seg"], []).append((r, due))
        self.due = due
        return {seg: self._map(self.devs[seg], recs) for seg, recs in per_seg.items()}

    @staticmethod
    def _map(d: DeviceStats, recs: list) -> tuple[np.ndarray, np.ndarray]:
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
            count_reads(d, rx, lens)
            out_rows.append(make_rows(host, v[:, 0:3], v[:, 3:6], v[:, 6:9]))
            out_due.append(np.repeat(np.array([u for _, u in run], dtype=np.int64), lens))
            run.clear()

        for r, due in recs:
            if r["k"] == "swap":
                flush()
                swap_device(d, r["serial"])
            elif r.get("rs") is not None:
                flush()
                t_us, rs, gyr, acc, mag = recording.values(r)
                host = d.aligner.update(t_us, r["rx"], rs)
                count_reads(d, np.array([r["rx"]], dtype=np.int64), np.array([len(t_us)]))
                out_rows.append(make_rows(host, gyr, acc, mag))
                out_due.append(np.full(len(t_us), due, dtype=np.int64))
            else:
                run.append((r, due))
        flush()
        rows = np.concatenate(out_rows) if out_rows else np.zeros((0, WIDTH))
        return rows, (np.concatenate(out_due) if out_due else np.zeros(0, dtype=np.int64))


def _clock_status(d: DeviceStats, last: bool = False) -> dict:
    """What health shows of a segment's clock and counters, as they are after the chunk; ``last``: the
    recording's end, its arrival quantiles over every read (as a record-by-record replay's at its end)."""
    a = d.aligner
    return {"serial": d.serial, "samples": d.samples, "rate_hz": d.rate_hz, "offset_ns": a.offset_ns,
            "drift_ppm": a.drift_ppm, "converged": a.converged, "carried_ppm": a.carried_ppm, "epochs": a.epochs,
            "arrival": {50.0: a.arrival_ms(50.0, last), 99.9: a.arrival_ms(99.9, last)}, "carry": a.carry_out()}


def _child() -> int:
    """The read-ahead process: the set-up (path, segments, start and step of the due times) as one JSON line
    on stdin; then, down stdout (a socket), per step the length of a pickle and the pickle: (due time
    reached, end of file, per segment rows and due times, per segment clock status, records skipped so
    far), until the file ends or the daemon stops reading."""
    setup = json.loads(sys.stdin.readline())
    out = sys.stdout.buffer       # a stream socket (service.isptrackd.start_reader)
    with open(setup["path"], "rb") as f:
        records = recording.read(f)
        next(records)
        devs = {seg: DeviceStats(seg, 0) for seg in setup["segments"]}
        ra = ReadAhead(records, devs)
        limit = int(setup["start_ns"])
        try:
            step = int(setup["step_ns"])
            size = min(step, FIRST_NS)  # then twice the one before, up to step: read ahead of a loop that
            limit += size               # goes through records 2-3 times slower (it never waits past the first)
            while True:
                new = ra.read(limit)
                status = {seg: _clock_status(devs[seg], ra.eof) for seg in (devs if ra.eof else new)}
                data = pickle.dumps((limit, ra.eof, new, status, ra.bad), protocol=pickle.HIGHEST_PROTOCOL)
                out.write(LEN.pack(len(data)))
                out.write(data)
                out.flush()
                if ra.eof:
                    return 0
                size = min(step, 2 * size)
                limit += size
        except (BrokenPipeError, ConnectionResetError):   # the daemon stopped before the end: nothing to flush
            os._exit(0)


if __name__ == "__main__":
    sys.exit(_child())
