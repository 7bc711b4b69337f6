"""Raw recordings on the daemon's disk. Format: isptrack/recording.py.

The reading path only hands records over: :meth:`Recorder.write` puts them on a bounded queue (a full
queue drops the record and counts it: the serial lines are never held up by a slow disk), and a writer
thread of the recorder's own writes them. Files are named uniquely and created exclusively (a stop and
a start within one second never append to one file), rotated by size or duration, and fsynced on
rotation, on close and every ``fsync_s``. A write error (a full disk) closes the part; the recorder says
``waiting for space`` and resumes in a new part once the state directory has ``min_free_bytes`` free
again; it refuses to start below that floor, which keeps room for the calibrations beside it.
"""

from __future__ import annotations

import logging
import os
import queue
import shutil
import threading
import time
from pathlib import Path

import msgpack

from service import realtime

log = logging.getLogger("isptrack.record")

QUEUE_RECORDS = 20_000     # records waiting for the disk (a record is one read of one ISP: about 8 s here)
_STOP = object()


class Recorder:
    def __init__(self, directory: Path, header_fn, max_bytes: int, max_s: float, prefix: str = "raw",
                 min_free_bytes: int = 0, fsync_s: float = 1.0, queue_records: int = QUEUE_RECORDS):
        self.dir = Path(directory)
        self.header_fn = header_fn         # () -> header dict (config and calibrations in effect now)
        self.max_bytes = max_bytes
        self.max_s = max_s
        self.prefix = prefix
        self.min_free_bytes = min_free_bytes
        self.fsync_s = fsync_s
        self.f = None
        self.part = 0
        self.path: Path | None = None
        self._opened = 0.0
        self._synced = 0.0
        self._bytes = 0
        self.errors = 0
        self.dropped = 0                   # records the queue had no room for
        self.records = 0                   # records on disk (flushed to the file system)
        self._pending = 0                  # records written into the file's buffer since the last flush
        self.files: list[str] = []
        self.state = "starting"            # writing, waiting for space, stopped
        self.last_error: str | None = None
        self._session = time.strftime("%Y%m%dT%H%M%S", time.gmtime()) + f"-{os.getpid()}-{id(self) % 10000:04d}"
        self._q: queue.Queue = queue.Queue(queue_records)
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self.closed = False

    # --- the reading path
    def write(self, rec: dict) -> None:
        """Hand a record over; never blocks (a full queue drops it, counted)."""
        if self.closed:
            return
        try:
            self._q.put_nowait(rec)
        except queue.Full:
            self.dropped += 1

    # --- control
    def open(self) -> None:
        """Open the first file and start writing; OSError if the directory is not writable or has less
        than ``min_free_bytes`` free."""
        with self._lock:
            if self._thread is not None or self.closed:
                return
            self.dir.mkdir(parents=True, exist_ok=True)
            self._check_space()
            self._open()
            self._thread = threading.Thread(target=self._run, name="isptrack-record", daemon=True)
            self._thread.start()

    def close(self, timeout: float = 5.0) -> None:
        """Stop: what is queued is written, the file fsynced and closed."""
        with self._lock:
            if self.closed:
                return
            self.closed = True
            th = self._thread
        if th is None:
            self.state = "stopped"
            return
        try:
            self._q.put(_STOP, timeout=timeout)
        except queue.Full:
            pass
        th.join(timeout)

    def status(self) -> dict:
        return {"recording": not self.closed, "state": self.state, "file": str(self.path) if self.path else None,
                "files": list(self.files), "records": self.records, "errors": self.errors,
                "dropped": self.dropped, "queued": self._q.qsize(), "last_error": self.last_error}

    # --- the writer thread
    def _free(self) -> int:
        return shutil.disk_usage(self.dir).free

    def _check_space(self) -> None:
        if self.min_free_bytes and self._free() < self.min_free_bytes:
            raise OSError(f"{self.dir} has {self._free() / 1e6:.0f} MB free, below the floor of "
                          f"{self.min_free_bytes / 1e6:.0f} MB (record.min_free_mb)")

    def _open(self) -> None:
        while True:
            path = self.dir / f"{self.prefix}-{self._session}-{self.part:03d}.isprec"
            try:
                self.f = open(path, "xb")       # exclusively: never append to another recording
                break
            except FileExistsError:
                self.part += 1
        self.path = path
        self.files.append(str(path))
        hdr = self.header_fn()
        hdr["part"] = self.part
        self._bytes = 0
        self._write(hdr)
        self._sync()
        self._opened = time.monotonic()
        self.state = "writing"
        log.info("recording to %s", path)

    def _write(self, rec: dict) -> None:
        data = msgpack.packb(rec, use_bin_type=True)
        self.f.write(data)
        self._bytes += len(data)

    def _sync(self) -> None:
        self.f.flush()                     # raises on a full disk: _fail counts the buffer's records dropped
        self.records += self._pending
        self._pending = 0
        os.fsync(self.f.fileno())
        self._synced = time.monotonic()

    def _close_part(self) -> None:
        f, self.f = self.f, None
        if f is None:
            return
        try:
            f.flush()
        except OSError:
            self.dropped += self._pending
        else:
            self.records += self._pending
        self._pending = 0
        try:
            os.fsync(f.fileno())
        except OSError:
            pass
        try:
            f.close()
        except OSError:
            pass

    def _fail(self, e: OSError) -> None:
        """A write failed: close the part; resume in a new one when there is space (``_resume``)."""
        self.errors += 1
        self.last_error = str(e)
        self.dropped += self._pending      # what the buffer held did not reach the disk
        self._pending = 0
        log.error("recording to %s failed: %s (the part is closed; a new one starts when space returns)",
                  self.path, e)
        self._close_part()
        self.state = "waiting for space"

    def _resume(self) -> bool:
        try:
            self._check_space()
            self.part += 1
            self._open()
            log.info("recording resumed in %s", self.path)
            return True
        except OSError as e:
            self.last_error = str(e)
            if self.f is not None:
                self._close_part()
            return False

    def _run(self) -> None:
        realtime.name_thread()
        next_try = 0.0
        while True:
            try:
                rec = self._q.get(timeout=0.5)
            except queue.Empty:
                rec = None
            if rec is _STOP:
                break
            now = time.monotonic()
            if self.f is None:                  # waiting for space: the records meanwhile are lost, counted
                if rec is not None:
                    self.dropped += 1
                if now >= next_try:
                    next_try = now + 1.0
                    self._resume()
                continue
            try:
                if rec is not None:
                    if self._bytes >= self.max_bytes or now - self._opened >= self.max_s:
                        self._close_part()
                        self.part += 1
                        self._open()
                    self._write(rec)
                    self._pending += 1
                if now - self._synced >= self.fsync_s:
                    self._sync()
                    if self.min_free_bytes and self._free() < self.min_free_bytes:
                        raise OSError(f"free space fell below {self.min_free_bytes / 1e6:.0f} MB")
            except OSError as e:                # a full disk must not stop the daemon
                self._fail(e)
                next_try = now + 1.0
        self._close_part()
        self.state = "stopped"
