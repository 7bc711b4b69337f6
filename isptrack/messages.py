"""Message schemas of the zenoh contract, version 1 (DESIGN.md; field by field in docs/messages.md).

Stream payloads are msgpack (``application/msgpack``), replies meant for people are JSON. The daemon
builds plain dicts on its hot path (:func:`frame_dict`, no validation per tick); consumers validate
with the pydantic models here: ``Frame.model_validate(msgpack.unpackb(payload))``.
"""

from __future__ import annotations

from typing import Literal

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, model_validator

VERSION = 1
MSGPACK = "application/msgpack"
JSON = "application/json"


def key(subject: str, *parts: str) -> str:
    return "/".join(("body", subject) + parts)


class _Msg(BaseModel):
    model_config = ConfigDict(extra="allow")
    v: Literal[1]


class Frame(_Msg):
    """``body/<subject>/frame``: the whole body at one instant. S segments, J joints.

    Units: t_ns host monotonic ns of the sample instant, t_wall_ns UTC ns of that instant; q unit
    quaternion [w, x, y, z] segment -> world (east-north-up); positions in m, world frame; angle in rad
    in [0, pi]; axis a unit vector in the parent segment's frame.
    """

    subject: str
    tick: int
    t_ns: int
    t_wall_ns: int
    segments: list[str]
    q: list[list[float]]
    p_prox: list[list[float]]
    p_dist: list[list[float]]
    valid: list[bool]
    flags: list[int]
    joints: list[str]
    parent: list[str]
    child: list[str]
    angle: list[float]
    axis: list[list[float]]
    joint_valid: list[bool]
    limit: list[bool]
    # added in v1 (absent from older daemons' frames): feet on the floor (foot_r, foot_l), 0..1 confidence,
    # the centre of mass (world, m)
    contact: list[bool] | None = None
    contact_conf: list[float] | None = None
    com: list[float] | None = None
    # set by the fixed-lag smoother of a replay or an export (isptrack.smoothing): its lag, s
    smoothed_s: float | None = None

    @model_validator(mode="after")
    def _shapes(self):
        S, J = len(self.segments), len(self.joints)
        for name in ("q", "p_prox", "p_dist", "valid", "flags"):
            if len(getattr(self, name)) != S:
                raise ValueError(f"{name} has {len(getattr(self, name))} entries for {S} segments")
        for name in ("parent", "child", "angle", "axis", "joint_valid", "limit"):
            if len(getattr(self, name)) != J:
                raise ValueError(f"{name} has {len(getattr(self, name))} entries for {J} joints")
        if any(len(x) != 4 for x in self.q) or any(len(x) != 3 for x in self.axis):
            raise ValueError("q must be 4-vectors and axis 3-vectors")
        return self

    def joint(self, name: str) -> tuple[float, np.ndarray]:
        i = self.joints.index(name)
        return self.angle[i], np.array(self.axis[i])


class JointMsg(_Msg):
    """``body/<subject>/joint/<joint>``."""

    tick: int
    t_ns: int
    parent: str
    child: str
    angle: float
    axis: list[float]
    valid: bool
    limit: bool


class SegmentMsg(_Msg):
    """``body/<subject>/segment/<segment>``."""

    tick: int
    t_ns: int
    q: list[float]
    p_prox: list[float]
    p_dist: list[float]
    valid: bool
    flags: int


class IspStatus(BaseModel):
    model_config = ConfigDict(extra="allow")
    segment: str
    rate_hz: float
    lost: int
    corrupt: int
    offset_ms: float
    drift_ppm: float
    valid: bool


class Status(_Msg):
    """``body/<subject>/status`` at 1 Hz: compact health."""

    subject: str
    state: str
    t_wall_ns: int
    loop_hz: float
    overruns: int
    skipped: int
    isp: list[IspStatus]


class Health(BaseModel):
    """``body/<subject>/health`` reply (JSON)."""

    model_config = ConfigDict(extra="allow")
    v: Literal[1]
    subject: str
    state: Literal["starting", "running", "degraded", "stopping"]
    version: str
    uptime_s: float
    isp: list[dict]
    loop: dict
    zenoh: dict
    calibration: dict


class RawBatch(BaseModel):
    """``body/<subject>/raw/<segment>`` (msgpack, with ``publish.raw``): the raw sample records of one
    segment decoded since the last batch, each exactly a raw recording's sample record
    (isptrack/recording.py: ``seg, dev, rx, t_us, rs, v``)."""

    v: Literal[1]
    seg: str
    records: list[dict]


def frame_dict(subject: str, tick: int, t_ns: int, t_wall_ns: int, segments: list[str], joints: list[str],
               parent: list[str], child: list[str], q: np.ndarray, p_prox: np.ndarray, p_dist: np.ndarray,
               valid: np.ndarray, flags: np.ndarray, angle: np.ndarray, axis: np.ndarray,
               joint_valid: np.ndarray, limit: np.ndarray, contact: np.ndarray | None = None,
               contact_conf: np.ndarray | None = None, com: np.ndarray | None = None) -> dict:
    """A frame as the plain dict the daemon packs (fields as :class:`Frame`)."""
    out = {"v": VERSION, "subject": subject, "tick": tick, "t_ns": t_ns, "t_wall_ns": t_wall_ns,
            "segments": segments, "q": q.tolist(), "p_prox": p_prox.tolist(), "p_dist": p_dist.tolist(),
            "valid": valid.tolist(), "flags": flags.tolist(), "joints": joints, "parent": parent,
            "child": child, "angle": angle.tolist(), "axis": axis.tolist(),
            "joint_valid": joint_valid.tolist(), "limit": limit.tolist()}
    if contact is not None:
        out["contact"] = contact.tolist()
        out["contact_conf"] = np.round(contact_conf, 3).tolist()
    if com is not None:
        out["com"] = com.tolist()
    return out


def joint_dict(frame: dict, j: int) -> dict:
    """Joint ``j`` of a frame dict as its ``body/<subject>/joint/<joint>`` message (:class:`JointMsg`)."""
    return {"v": VERSION, "tick": frame["tick"], "t_ns": frame["t_ns"], "parent": frame["parent"][j],
            "child": frame["child"][j], "angle": frame["angle"][j], "axis": frame["axis"][j],
            "valid": frame["joint_valid"][j], "limit": frame["limit"][j]}


def segment_dict(frame: dict, i: int) -> dict:
    """Segment ``i`` of a frame dict as its ``body/<subject>/segment/<segment>`` message (:class:`SegmentMsg`)."""
    return {"v": VERSION, "tick": frame["tick"], "t_ns": frame["t_ns"], "q": frame["q"][i],
            "p_prox": frame["p_prox"][i], "p_dist": frame["p_dist"][i], "valid": frame["valid"][i],
            "flags": frame["flags"][i]}


def status_dict(subject: str, health: dict, t_wall_ns: int) -> dict:
    """The compact ``body/<subject>/status`` message (:class:`Status`) from a health report."""
    isp = [{"segment": x["segment"], "rate_hz": x["rate_hz"], "lost": x["lost"], "corrupt": x["corrupt"],
            "offset_ms": x["clock_offset_ms"], "drift_ppm": x["clock_drift_ppm"], "valid": x["valid"]}
           for x in health["isp"]]
    lp = health["loop"]
    return {"v": VERSION, "subject": subject, "state": health["state"], "t_wall_ns": t_wall_ns,
            "loop_hz": lp["measured_hz"], "overruns": lp["overruns"], "skipped": lp["skipped"], "isp": isp}


def pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def packer():
    """A packing function with the bytes of :func:`pack`, for one thread's hot path: it keeps its
    ``msgpack.Packer`` (``packb`` makes one every call: 1.8 against 0.8 us a joint message). Not to be
    shared between threads."""
    return msgpack.Packer(use_bin_type=True).pack


def unpack(data: bytes) -> dict:
    return msgpack.unpackb(data, raw=False)
