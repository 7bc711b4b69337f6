"""Raw recordings: append-only msgpack records (pure reader and record builders).

A recording file is a header record followed by sample records, each a msgpack map:

- ``{"k": "header", "v": 1, "config": {...}, "mount_calibration": {...} | None, "sensor_calibration":
  {segment: {...}}, "wall_minus_mono_ns": int, "t0_mono_ns": int, "part": int}``
- ``{"k": "s", "seg": segment, "dev": id, "rx": receive time (host monotonic ns), "t_us": [...],
  "rs": [restart flags] | None, "v": float64 bytes of (n, 9) [gyr, acc, mag] in SI units, before sensor
  calibration}``: the samples of one read, exactly as the decoder produced them.
- ``{"k": "swap", "seg": segment, "dev": id, "rx": receive time, "serial": str}``: another pack answers for
  the device from here on (its INFO's serial changed), so replay carries no clock drift over to it.

The reader stops quietly at a truncated tail, so a recording cut by SIGKILL loses only what was not
flushed (the daemon flushes every second).
"""

from __future__ import annotations

from typing import BinaryIO, Iterator

import msgpack
import numpy as np

VERSION = 1


def header(config: dict, mount_calibration: dict | None, sensor_calibration: dict, wall_minus_mono_ns: int,
           t0_mono_ns: int, part: int = 0) -> dict:
    return {"k": "header", "v": VERSION, "config": config, "mount_calibration": mount_calibration,
            "sensor_calibration": sensor_calibration, "wall_minus_mono_ns": int(wall_minus_mono_ns),
            "t0_mono_ns": int(t0_mono_ns), "part": part}


def samples(segment: str, dev: int, t_rx: int, t_us: np.ndarray, restart: np.ndarray | None,
            gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray) -> dict:
    v = np.concatenate([gyr, acc, mag], axis=1).astype("<f8")
    return {"k": "s", "seg": segment, "dev": int(dev), "rx": int(t_rx), "t_us": np.asarray(t_us).tolist(),
            "rs": None if restart is None or not np.any(restart) else np.asarray(restart).tolist(),
            "v": v.tobytes()}


def swap(segment: str, dev: int, t_rx: int, serial: str) -> dict:
    return {"k": "swap", "seg": segment, "dev": int(dev), "rx": int(t_rx), "serial": serial}


def values(rec: dict) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(t_us, restart, gyr, acc, mag) of a sample record; restart None where no sample begins an epoch (as
    the record stores it, and as ``PortManager.ingest`` takes it)."""
    v = np.frombuffer(rec["v"], dtype="<f8").reshape(-1, 9)
    t_us = np.asarray(rec["t_us"], dtype=np.int64)
    rs = None if rec.get("rs") is None else np.asarray(rec["rs"], dtype=bool)
    return t_us, rs, v[:, 0:3], v[:, 3:6], v[:, 6:9]


def check(rec: dict) -> str | None:
    """Why a sample or swap record (``k`` "s" or "swap") cannot be used, in a damaged file; None if it can."""
    if type(rec.get("rx")) is not int or type(rec.get("seg")) is not str:
        return "no receive time or segment"
    if rec["k"] == "swap":
        return None if type(rec.get("serial")) is str else "a swap without a serial"
    t, v, rs = rec.get("t_us"), rec.get("v"), rec.get("rs")
    if type(t) is not list or not all(type(x) is int for x in t) or (t and (min(t) < 0 or max(t) >= 1 << 32)):
        return "device times not a list of 32-bit integers"
    if type(v) is not bytes or len(v) != 72 * len(t):
        return "values not 9 float64 a sample"
    if rs is not None and (type(rs) is not list or len(rs) != len(t)):
        return "restart flags not one a sample"
    return None


def sample_kind(rec) -> str | None:
    """What a replay makes of a record read from a file: "s" (samples) or "swap" if it can use it, "bad" if
    it is one of those but damaged (:func:`check`), None for any other (a header, a frame, a stray value)."""
    k = rec.get("k") if type(rec) is dict else None
    if k != "s" and k != "swap":
        return None
    return k if check(rec) is None else "bad"


def read(f: BinaryIO) -> Iterator[dict]:
    """Every complete record of a recording (or of a frames file), in order."""
    up = msgpack.Unpacker(f, raw=False)
    while True:
        try:
            yield up.unpack()
        except msgpack.OutOfData:
            return
        except (ValueError, msgpack.ExtraData, msgpack.FormatError, msgpack.StackError):
            return   # a damaged tail: everything before it was delivered
