"""Replay of a raw recording: its samples fed to the ports' ingestion as if they arrived at their recorded
receive times (``isptrackd --replay FILE [--fast]``, docs/recording.md)."""

from __future__ import annotations

from isptrack import calib, recording
from service.ports import PortManager


class ReplayFeeder:
    """Feeds a raw recording into the pipeline as if its samples arrived at their recorded receive times."""

    def __init__(self, path: str, ports: PortManager, fast: bool):
        self.f = open(path, "rb")
        self.records = recording.read(self.f)
        self.header = next(self.records)
        if self.header.get("k") != "header":
            raise ValueError(f"{path} is not an isptrack raw recording")
        self.fast = fast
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

    def feed(self, until_ns: int) -> None:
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
