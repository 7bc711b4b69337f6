"""Writing raw recordings from the I/O thread: buffered, flushed every second, rotated by size or
duration. Format: isptrack/recording.py."""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import msgpack

log = logging.getLogger("isptrack.record")


class Recorder:
    def __init__(self, directory: Path, header_fn, max_bytes: int, max_s: float, prefix: str = "raw"):
        self.dir = Path(directory)
        self.header_fn = header_fn         # () -> header dict (config and calibrations in effect now)
        self.max_bytes = max_bytes
        self.max_s = max_s
        self.prefix = prefix
        self.f = None
        self.part = 0
        self.path: Path | None = None
        self._opened = 0.0
        self._flushed = 0.0
        self._bytes = 0
        self.errors = 0
        self.records = 0
        self.files: list[str] = []
        self._lock = threading.Lock()     # written by the I/O thread, stopped from a zenoh query
        self.closed = False

    def _open(self):
        self.dir.mkdir(parents=True, exist_ok=True)
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        self.path = self.dir / f"{self.prefix}-{stamp}-{self.part:03d}.isprec"
        self.f = open(self.path, "ab")
        self.files.append(str(self.path))
        hdr = self.header_fn()
        hdr["part"] = self.part
        self._write(hdr)
        self.f.flush()
        self._opened = self._flushed = time.monotonic()
        log.info("recording to %s", self.path)

    def _write(self, rec: dict):
        data = msgpack.packb(rec, use_bin_type=True)
        self.f.write(data)
        self._bytes += len(data)

    def write(self, rec: dict) -> None:
        with self._lock:
            if self.closed:
                return
            try:
                now = time.monotonic()
                if self.f is None:
                    self._open()
                elif self._bytes >= self.max_bytes or now - self._opened >= self.max_s:
                    self.f.close()
                    self.part += 1
                    self._bytes = 0
                    self._open()
                self._write(rec)
                self.records += 1
                if now - self._flushed >= 1.0:
                    self.f.flush()
                    self._flushed = now
            except OSError as e:   # a full disk must not stop the daemon
                self.errors += 1
                if self.errors == 1:
                    log.error("recording failed: %s", e)

    def open(self) -> None:
        """Open the first file now (else at the first sample); OSError if the directory is not writable."""
        with self._lock:
            if self.f is None and not self.closed:
                self._open()

    def status(self) -> dict:
        return {"recording": not self.closed, "file": str(self.path) if self.path else None,
                "files": list(self.files), "records": self.records, "errors": self.errors}

    def close(self):
        with self._lock:
            self.closed = True
            if self.f is not None:
                try:
                    self.f.close()
                except OSError:
                    pass
                self.f = None
