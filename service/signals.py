"""Stopping on SIGTERM and SIGINT without a lock in the signal handler.

A Python signal handler runs in the main thread between two bytecodes, possibly while that thread holds
a lock, for instance a ``threading.Event``'s own on its way into ``wait()``; a handler that then sets
the Event waits for that lock for ever (isptrackd hung so on SIGTERM). :class:`StopFlag` has the part of
the Event interface the tools use, but ``set()`` only sets a flag and ``wait()`` looks at it every
``slice_s``: stopping takes up to that long, and never hangs."""

from __future__ import annotations

import signal
import threading
import time


class StopFlag:
    """``set()`` (safe in a signal handler), ``is_set()``, ``wait(timeout)`` (True once set)."""

    def __init__(self, slice_s: float = 0.05):
        self._flag = False
        self._sleep = threading.Event()      # never set: only something to wait on in slices
        self.slice_s = slice_s
        self.signum: int | None = None

    def set(self) -> None:
        self._flag = True

    def is_set(self) -> bool:
        return self._flag

    def wait(self, timeout: float | None = None) -> bool:
        end = None if timeout is None else time.monotonic() + timeout
        while not self._flag:
            rest = self.slice_s if end is None else min(self.slice_s, end - time.monotonic())
            if rest <= 0:
                break
            self._sleep.wait(rest)
        return self._flag


def stop_on_signals(flag: StopFlag) -> StopFlag:
    """SIGTERM and SIGINT set ``flag`` (and record which came, ``flag.signum``)."""
    def handler(signum, frame):
        flag.signum = signum
        flag.set()
    signal.signal(signal.SIGTERM, handler)
    signal.signal(signal.SIGINT, handler)
    return flag
