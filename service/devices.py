"""The reading path's state of one device (one ISP on a port): its clock aligner and counters, shared by
the live readers (``service.ports``) and a replay's reading ahead (``service.replay_reader``), which imports
only this of the reading path."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np

from isptrack.align import ClockAligner

log = logging.getLogger("isptrack.ports")


@dataclass
class DeviceStats:
    segment: str
    device: int
    aligner: ClockAligner = field(default_factory=ClockAligner)
    samples: int = 0
    serial: str | None = None
    rate_hz: float = 0.0          # measured
    cal: object = None            # isptrack.calib.SensorCalibration applied to this device's samples
    cal_key: str = ""
    index: int = -1               # the segment's row in PortManager.store
    _rate_n: int = 0
    _rate_t: int = 0


def swap_device(d: DeviceStats, serial: str) -> None:
    """Another pack, ``serial``, answers for device ``d`` (its INFO's serial changed, or a replay's swap
    record): its clock drift is not carried over (``ClockAligner.swapped``)."""
    log.info("%s: device %d is another pack now (serial %s)", d.segment, d.device, serial)
    d.serial = serial
    d.aligner.swapped()


def count_reads(d: DeviceStats, t_rx: np.ndarray, n: np.ndarray) -> None:
    """The counters ``PortManager._ingest_rows`` keeps (samples, the measured rate), for reads received at
    t_rx (m,) ns (in order) of n (m,) samples each: a replay's reads at once."""
    d.samples += int(n.sum())
    p, m = 0, len(t_rx)
    while p < m:
        if d._rate_t == 0:
            d._rate_t = int(t_rx[p])
        j = p + int(np.searchsorted(t_rx[p:], d._rate_t + 1_000_000_000, side="left"))  # first to close
        if j >= m:
            d._rate_n += int(n[p:].sum())
            return
        d._rate_n += int(n[p:j + 1].sum())
        d.rate_hz = d._rate_n * 1e9 / (int(t_rx[j]) - d._rate_t)
        d._rate_n, d._rate_t = 0, int(t_rx[j])
        p = j + 1
