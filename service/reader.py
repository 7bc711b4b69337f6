"""The one interface of the port readers (python-can's ``BusABC`` is the model): what the daemon, health,
the zenoh handlers and the sensor-calibration procedures may use, whichever reader runs the ports.

Two implementations, one module each: :class:`service.ports.PortManager` reads in a thread of the daemon,
:class:`service.ioproc.IoProcess` in a process of its own (``loop.io_reader``). Both put every aligned
sample into ``store`` (a :class:`service.ports.SampleStore` the loop drains), report each device as a
plain :class:`DeviceStatus`, apply sensor calibrations from the next sample on, and capture a segment's
raw rows for a calibration procedure while asked to.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class DeviceStatus:
    """One ISP as health sees it, a snapshot: its port and device id, identity, counters (``lost``:
    sequence gaps, samples before INFO and samples the reader dropped; ``corrupt``: CRC or checksum
    failures, malformed lines, bad lengths), its clock fit, and its sensor calibration."""

    segment: str
    index: int                  # the segment's row in ``store``
    port: str
    device: int
    serial: str | None
    open: bool
    rate_hz: float
    samples: int
    lost: int
    corrupt: int
    resyncs: int
    restarts: int
    reconnects: int
    clock_offset_ms: float
    clock_drift_ppm: float
    clock_converged: bool
    last_error: str | None
    cal_key: str
    cal: object                 # isptrack.calib.SensorCalibration or None
    arrival_ms_p50: float | None = None    # reads' arrival delay after their oldest sample's instant, ms
    arrival_ms_p999: float | None = None   # (isptrack.align.ClockAligner.arrival_ms; None before a read)
    low_latency: bool | None = None        # the driver delivers at once (True), refused it (False), n/a (None)
    clock_carried: bool = False            # the clock fit's drift is carried from this pack's previous epoch
    clock_carry: tuple | None = None       # what a restarted reader carries (ClockAligner.carry_out): slope, span s


class Reader(ABC):
    """Reads the configured ports; see the module's docstring. ``next_tick_ns`` is the loop's next
    deadline (monotonic ns), which the reader starts no read just before."""

    store: object
    next_tick_ns: int = 0
    rt_priority: int = 0        # the thread that takes the interpreter lock per read: SCHED_FIFO (service/realtime.py)

    def tick_begins(self) -> None:
        """The loop begins a tick: a reader that shares its interpreter lock holds back until it ends."""
        return None

    def tick_ends(self) -> None:
        """The loop's tick has ended."""
        return None

    @abstractmethod
    def start(self) -> None:
        """Open the ports and begin reading."""

    @abstractmethod
    def stop(self, timeout: float = 2.0) -> None:
        """Stop reading and close the ports."""

    @abstractmethod
    def progress_age_s(self) -> float:
        """Seconds since the reader last showed it runs (went round its cycle, or its process sent
        anything): the watchdog and health check it."""

    @abstractmethod
    def status(self) -> list[DeviceStatus]:
        """Every configured device, in configuration order."""

    @abstractmethod
    def carry_in(self, carry: dict) -> None:
        """Clock drifts to start with, by segment: (the pack's serial, ``ClockAligner.carry_out``) of a
        reader before this one (a restarted I/O process, the daemon's last run); before :meth:`start`."""

    @property
    @abstractmethod
    def recorder(self):
        """The raw recorder (service.recorder.Recorder) every decoded sample goes to, or None."""

    @abstractmethod
    def set_recorder(self, recorder) -> None:
        """Record every decoded sample from now on (None: stop)."""

    @property
    @abstractmethod
    def raw_tap(self) -> deque | None:
        """The queue of raw sample records for publishing, or None."""

    @abstractmethod
    def set_raw_tap(self, tap: deque | None) -> None:
        """Append every raw sample record to ``tap`` from now on (None: stop)."""

    @abstractmethod
    def set_calibration(self, segment: str, cal, key: str | None = None) -> None:
        """Apply the sensor calibration ``cal`` (isptrack.calib.SensorCalibration) to the segment's samples
        from the next one on; ``key`` the store's key it is kept under (default: the device's)."""

    @abstractmethod
    def start_capture(self, segment: str) -> None:
        """Keep the segment's raw (uncalibrated) rows from now on, for a calibration procedure."""

    @abstractmethod
    def captured(self, segment: str) -> np.ndarray:
        """The rows captured so far (n, WIDTH) of isptrack.rows, a copy; empty when not capturing."""

    @abstractmethod
    def stop_capture(self, segment: str) -> None:
        """Stop keeping the segment's rows and forget them."""

    def device(self, segment: str) -> DeviceStatus:
        """One device's status (KeyError for a segment without an ISP)."""
        for d in self.status():
            if d.segment == segment:
                return d
        raise KeyError(segment)
