"""Real-time scheduling for the daemon's threads that take the interpreter lock on every tick
(``loop.realtime_priority``, docs/daemon.md): the loop, the reading thread (or the I/O process's
receiver) and the per-key publisher. On a loaded machine a normal thread is woken up to milliseconds late,
and a normal thread preempted while it holds the interpreter lock holds up the loop as long (so all three
run at the same priority, not the loop alone). ``SCHED_RESET_ON_FORK``: every thread and process started
from them runs at normal priority again."""

from __future__ import annotations

import ctypes
import os
import threading

_PR_SET_NAME = 15
try:   # the C library the interpreter runs on, as loaded (ctypes.util.find_library runs ldconfig: 8 ms)
    _prctl = ctypes.CDLL(None, use_errno=True).prctl
except (OSError, AttributeError):          # no prctl (not Linux): threads keep the process's name
    _prctl = None


def name_thread(name: str | None = None) -> None:
    """Give the calling thread its Python name in the kernel too (``prctl(PR_SET_NAME)``, at most 15
    bytes), so that ``top -H``, ``ps -L`` and /proc/PID/task/*/comm tell the daemon's threads apart (the
    loop, the reader, the per-key publisher); where it cannot, nothing changes."""
    if _prctl is None:
        return
    raw = (name or threading.current_thread().name).encode("ascii", "replace")[:15]
    try:
        _prctl(_PR_SET_NAME, ctypes.c_char_p(raw), 0, 0, 0)
    except (AttributeError, OSError):
        pass


def set_fifo(priority: int) -> str | None:
    """The calling thread under SCHED_FIFO at ``priority`` (1-99); None when done, else why not."""
    if priority <= 0:
        return "off (loop.realtime_priority = 0)"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
    except (OSError, AttributeError) as e:
        return (f"not permitted ({getattr(e, 'strerror', None) or e}): normal priority (grant CAP_SYS_NICE "
                "or LimitRTPRIO, docs/deployment.md)")
    return None
