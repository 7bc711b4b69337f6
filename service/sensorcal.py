"""Per-ISP sensor calibration in the daemon: storage by serial number and the procedures run over zenoh.

Calibrations live in ``<state dir>/sensors/<serial>.json`` (ASCII boards, which send no INFO, are keyed by
port and device id). A procedure records the raw samples of the chosen ISPs, publishes its progress on
``body/<subject>/calibration/progress`` twice a second, fits (isptrack.calib), stores and applies the
result; see docs/calibration.md.
"""

from __future__ import annotations

import json
import logging
import re
import threading
import time
from pathlib import Path

from isptrack import calib
from isptrack.rows import ACC, GYR, MAG
from service.fsutil import atomic_write_text

log = logging.getLogger("isptrack.calibration")

PROCEDURES = ("gyro", "magnetometer", "accelerometer")
LIMITS_S = {"gyro": (10.0, 10.0), "magnetometer": (15.0, 90.0), "accelerometer": (8.0, 120.0)}  # (min, max)


class Store:
    def __init__(self, directory: Path):
        self.dir = Path(directory)

    @staticmethod
    def key(serial: str | None, port: str, dev: int) -> str:
        raw = serial if serial else f"{port}-{dev}"
        return re.sub(r"[^A-Za-z0-9_.-]", "_", raw)

    def load(self, key: str) -> calib.SensorCalibration | None:
        try:
            return calib.SensorCalibration.from_dict(json.loads((self.dir / f"{key}.json").read_text()))
        except FileNotFoundError:
            return None
        except (OSError, ValueError, KeyError) as e:
            log.warning("ignoring the sensor calibration file %s: %s", self.dir / f"{key}.json", e)
            return None

    def save(self, key: str, cal: calib.SensorCalibration) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.dir / f"{key}.json", json.dumps(cal.to_dict(), indent=1))


def _date() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


class Procedure(threading.Thread):
    """One calibration procedure over the ISPs of ``segments``, through the port reader (``reader``: a
    service.reader.Reader): it captures their raw rows, fits, saves and hands the result to the reader."""

    def __init__(self, procedure: str, reader, segments: list[str], store: Store, publish,
                 rate_hz: dict[str, float]):
        super().__init__(name=f"isptrack-calibrate-{procedure}", daemon=True)
        self.procedure = procedure
        self.reader = reader
        self.segments = list(segments)
        self.store = store
        self.publish = publish
        self.rate = rate_hz
        self.stop_event = threading.Event()
        self.result: dict | None = None

    def _progress(self, seg: str, rows) -> tuple[float, str]:
        if self.procedure == "gyro":
            return 0.0, "keep the pack still"
        if len(rows) == 0:
            return 0.0, "waiting for samples"
        if self.procedure == "magnetometer":
            cov, missing = calib.field_coverage(rows[:, MAG])
            return cov, calib.hint_for(missing)
        poses = calib.distinct_poses(calib.still_windows(rows[:, ACC], rows[:, GYR], self.rate.get(seg, 100.0)))
        return min(1.0, len(poses) / 6.0), f"{len(poses)} of 6 faces: rest the pack on another face for a second"

    def run(self):
        lo, hi = LIMITS_S[self.procedure]
        for seg in self.segments:
            self.reader.start_capture(seg)
        t0 = time.monotonic()
        state = {}
        try:
            while not self.stop_event.wait(0.5):
                el = time.monotonic() - t0
                done = True
                for seg in self.segments:
                    rows = self.reader.captured(seg)
                    p, hint = self._progress(seg, rows)
                    if self.procedure == "gyro":
                        p = min(1.0, el / lo)
                    state[seg] = {"progress": round(p, 3), "hint": hint, "samples": len(rows)}
                    done &= p >= (0.9 if self.procedure == "magnetometer" else 1.0)
                self.publish({"v": 1, "procedure": self.procedure, "state": "running", "elapsed_s": round(el, 1),
                              "isp": state})
                if (done and el >= lo) or el >= hi:
                    break
            if self.stop_event.is_set():             # the daemon is stopping: a partial capture is no result
                results = None
            else:
                results = {seg: self._fit(seg, self.reader.captured(seg)) for seg in self.segments}
        finally:
            for seg in self.segments:
                self.reader.stop_capture(seg)
        if results is None:
            self.result = {"v": 1, "procedure": self.procedure, "state": "cancelled", "ok": False,
                           "error": "the daemon stopped before the procedure ended: nothing fitted or saved"}
            self.publish(self.result)
            log.info("%s calibration cancelled: the daemon is stopping", self.procedure)
            return
        ok = all(r["ok"] for r in results.values())
        self.result = {"v": 1, "procedure": self.procedure, "state": "done" if ok else "failed", "ok": ok,
                       "isp": results}
        self.publish(self.result)
        log.info("%s calibration %s: %s", self.procedure, "done" if ok else "failed",
                 {k: v.get("error", "ok") for k, v in results.items()})

    def _fit(self, seg: str, rows) -> dict:
        try:
            if self.procedure == "gyro":
                f = calib.fit_gyro_bias(rows[:, GYR], rows[:, ACC])
            elif self.procedure == "magnetometer":
                f = calib.fit_magnetometer(rows[:, MAG])
            else:
                f = calib.fit_accelerometer(calib.still_windows(rows[:, ACC], rows[:, GYR],
                                                                self.rate.get(seg, 100.0)))
        except calib.FitError as e:
            return {"ok": False, "error": str(e)}
        d = self.reader.device(seg)
        key = d.cal_key
        cal = d.cal or calib.SensorCalibration(key)
        cal = calib.SensorCalibration.from_dict(cal.to_dict())        # a new object: the I/O thread swaps it in
        getattr(cal, {"gyro": "set_gyro", "magnetometer": "set_magnetometer",
                      "accelerometer": "set_accelerometer"}[self.procedure])(f, _date())
        try:
            self.store.save(key, cal)
            saved = True
        except OSError as e:
            log.error("cannot save the calibration of %s: %s", key, e)
            saved = False
        self.reader.set_calibration(seg, cal, key)
        return {"ok": True, "serial": key, "saved": saved, **cal.quality[self.procedure]}
