"""Message schemas of the zenoh contract, version 1 (DESIGN.md; field by field in docs/messages.md).

Stream payloads are msgpack (``application/msgpack``), replies meant for people are JSON. The daemon
builds plain dicts on its hot path (:func:`frame_dict`, no validation per tick); consumers validate
with the pydantic models here: ``Frame.model_validate(msgpack.unpackb(payload))``.
"""

from __future__ import annotations

import sys
from typing import Literal

import msgpack
import numpy as np
from pydantic import BaseModel, ConfigDict, model_validator

VERSION = 1
MSGPACK = "application/msgpack"
JSON = "application/json"


def key(subject: str, *parts: str) -> str:
    return "/".join(("body", subject) + parts)


# defer_build: each model's validator is made at its first use, by a consumer; the daemon, which imports
# this module for frame_dict and FramePacker and never validates, does not make them (3 ms of its start)
_CONFIG = ConfigDict(extra="allow", defer_build=True)


class _Msg(BaseModel):
    model_config = _CONFIG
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
    model_config = _CONFIG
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

    model_config = _CONFIG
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

    model_config = ConfigDict(defer_build=True)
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


def _int_len(b0: int) -> int:
    """The length of the msgpack integer whose first byte is ``b0``."""
    if b0 < 0x80 or b0 >= 0xe0:
        return 1
    return {0xcc: 2, 0xcd: 3, 0xce: 5, 0xcf: 9, 0xd0: 2, 0xd1: 3, 0xd2: 5, 0xd3: 9}[b0]


_NO_BOOL, _NO_FLOAT = np.zeros(0, dtype=np.bool_), np.zeros(0)     # frame_fill's absent optional fields


class FramePacker:
    """The daemon's frames packed without a dict: the bytes ``pack(frame_dict(...))`` gives, at half its
    cost (a tick's frame: 26 us as a dict packed by msgpack, 13 us here), and the per-joint and
    per-segment messages cut out of a packed frame: the bytes ``pack(joint_dict(...))`` and
    ``pack(segment_dict(...))`` give (tests/test_messages.py holds the three equal).

    The static fields (subject, names, which optional fields) fix the frame's layout once: msgpack packs
    every float as a float64 (0xcb and 8 bytes), every bool in one byte and the flags (< 128) as positive
    fixints, so each value has its place in a template, and a tick writes each field with one numpy
    assignment (a strided big-endian view of the template), or all of them in one compiled call
    (``kernels.frame_fill``, where ``compiled``: by default whether the kernels run; 3.5 us a frame against
    5.4 us, its checks included). Only the three integers at the head (tick, t_ns, t_wall_ns) change
    width; they are packed on their own. A frame whose flags reach 128 (no flag does) is packed the general
    way instead."""

    def __init__(self, subject: str, segments: list[str], joints: list[str], parent: list[str], child: list[str],
                 contact: bool = False, com: bool = False, compiled: bool | None = None):
        pk = msgpack.Packer(use_bin_type=True).pack
        self._pk = msgpack.Packer(use_bin_type=True).pack      # pack()'s own: one thread packs with a packer
        self._args = (subject, list(segments), list(joints), list(parent), list(child))
        self.contact, self.com = bool(contact), bool(com)
        S, J = len(segments), len(joints)
        n_keys = 18 + 2 * self.contact + self.com
        head = bytearray()
        head += (bytes([0x80 | n_keys]) if n_keys < 16 else b"\xde" + n_keys.to_bytes(2, "big"))
        head += pk("v") + pk(VERSION) + pk("subject") + pk(subject) + pk("tick")
        self._head = bytes(head)
        self._k_tns, self._k_wall = pk("t_ns"), pk("t_wall_ns")
        body = bytearray()
        fields: list[tuple] = []      # (name, offset, shape, strides, dtype) of each value field in the body
        rows: dict[str, list[int]] = {}   # where each row (2-D) or value (1-D) of a field starts, by name

        def arr(n):
            return bytes([0x90 | n]) if n < 16 else b"\xdc" + n.to_bytes(2, "big")

        def floats(name, n, width=None):
            """n floats, or n rows of ``width`` floats: (0xcb, 8 bytes) each, big-endian."""
            body.extend(pk(name) + arr(n))
            starts = []
            for _ in range(n):
                starts.append(len(body))
                if width is not None:
                    body.extend(arr(width))
                for _ in range(width or 1):
                    body.append(0xcb)
                    body.extend(bytes(8))
            rows[name] = starts
            if width is None:
                fields.append((name, starts[0] + 1, (n,), (9,), ">f8"))
            else:
                fields.append((name, starts[0] + 2, (n, width), (1 + 9 * width, 9), ">f8"))

        def small(name, n):
            """n bools (0xc2 + value) or positive fixints (< 128), a byte each."""
            body.extend(pk(name) + arr(n))
            rows[name] = list(range(len(body), len(body) + n))
            fields.append((name, len(body), (n,), (1,), "u1"))
            body.extend(bytes([0xc2]) * n)

        body.extend(pk("segments") + pk(list(segments)))
        floats("q", S, 4)
        floats("p_prox", S, 3)
        floats("p_dist", S, 3)
        small("valid", S)
        small("flags", S)
        body.extend(pk("joints") + pk(list(joints)) + pk("parent") + pk(list(parent)) + pk("child") + pk(list(child)))
        floats("angle", J)
        floats("axis", J, 3)
        small("joint_valid", J)
        small("limit", J)
        if self.contact:
            small("contact", 2)
            floats("contact_conf", 2)
        if self.com:
            floats("com", 3)
        self._buf = bytearray(body)
        # every field a strided (unaligned, big-endian) view of the template: a tick assigns each at once
        self._views = {name: np.ndarray(shape, dtype, buffer=self._buf, offset=off, strides=strides)
                       for name, off, shape, strides, dtype in fields}
        # the same for the kernel: the template's bytes, and where each field's first value starts (-1: absent)
        from isptrack import kernels  # here: consumers import this module for its models alone
        self.compiled = kernels.use(compiled) and sys.byteorder == "little"    # (the kernel reverses bytes)
        self._fill_kernel = kernels.frame_fill if self.compiled else None
        self._u8 = np.frombuffer(self._buf, dtype=np.uint8)
        at = {name: off for name, off, *_ in fields}
        self._off = np.array([at.get(n, -1) for n in ("q", "p_prox", "p_dist", "valid", "flags", "angle", "axis",
                                                       "joint_valid", "limit", "contact", "contact_conf", "com")],
                             dtype=np.int64)
        # what the kernel takes, field by field (it reads past nothing, but is handed raw memory: anything
        # else, of another dtype, shape or layout, goes the numpy way)
        f8, b1, u1 = np.dtype(np.float64), np.dtype(np.bool_), np.dtype(np.uint8)
        self._want = ((f8, (S, 4)), (f8, (S, 3)), (f8, (S, 3)), (b1, (S,)), (u1, (S,)), (f8, (J,)), (f8, (J, 3)),
                      (b1, (J,)), (b1, (J,)), (b1, (2,) if self.contact else (0,)),
                      (f8, (2,) if self.contact else (0,)), (f8, (3,) if self.com else (0,)))
        self._rows = rows
        self._cut_setup(S, J, parent, child, pk)

    def pack(self, tick: int, t_ns: int, t_wall_ns: int, q, p_prox, p_dist, valid, flags, angle, axis,
             joint_valid, limit, contact=None, contact_conf=None, com=None) -> bytes:
        """The frame's bytes: arrays as :func:`frame_dict` takes them (q (S, 4), p_prox and p_dist (S, 3),
        valid and flags (S,), angle (J,), axis (J, 3), joint_valid and limit (J,), contact (2,),
        contact_conf (2,) rounded here to 3 decimals as there, com (3,))."""
        if (contact is not None) == self.contact and (com is not None) == self.com:
            a = (q, p_prox, p_dist, valid, flags, angle, axis, joint_valid, limit,
                 _NO_BOOL if contact is None else contact, _NO_FLOAT if contact_conf is None else contact_conf,
                 _NO_FLOAT if com is None else com)
            if self._fill_kernel is not None and self._fits(a):
                ok = self._fill_kernel(self._u8, self._off, *a)
            else:
                ok = self._fill(q, p_prox, p_dist, valid, flags, angle, axis, joint_valid, limit, contact,
                                contact_conf, com)
            if ok:
                pk = self._pk
                return b"".join((self._head, pk(int(tick)), self._k_tns, pk(int(t_ns)), self._k_wall,
                                 pk(int(t_wall_ns)), self._buf))
        subject, segments, joints, parent, child = self._args
        return pack(frame_dict(subject, tick, t_ns, t_wall_ns, segments, joints, parent, child, q, p_prox, p_dist,
                               valid, flags, angle, axis, joint_valid, limit, contact, contact_conf, com))

    def _fits(self, arrays: tuple) -> bool:
        """Whether every array is what the kernel was built for: its dtype and shape, C-contiguous."""
        try:
            for x, (dt, shape) in zip(arrays, self._want):
                if x.dtype is not dt or x.shape != shape or not x.flags.c_contiguous:
                    return False
        except AttributeError:      # not an array
            return False
        return True

    def _fill(self, q, p_prox, p_dist, valid, flags, angle, axis, joint_valid, limit, contact, contact_conf,
              com) -> bool:
        """The reference of ``kernels.frame_fill``: each field into the template with one assignment. False,
        having written nothing, when a flag is 128 or more."""
        if len(flags) and max(np.asarray(flags, np.uint8).tobytes()) >= 128:
            return False
        v = self._views
        v["q"][...] = q
        v["p_prox"][...] = p_prox
        v["p_dist"][...] = p_dist
        v["flags"][...] = flags
        v["angle"][...] = angle
        v["axis"][...] = axis
        for name, x in ((("valid", valid), ("joint_valid", joint_valid), ("limit", limit), ("contact", contact))
                        if self.contact else (("valid", valid), ("joint_valid", joint_valid), ("limit", limit))):
            b = v[name]
            b[...] = x               # 0 or 1, then the msgpack bool: 0xc2 (false) or 0xc3 (true)
            b += 0xc2
        if self.contact:
            v["contact_conf"][...] = contact_conf.round(3)
        if self.com:
            v["com"][...] = com
        return True

    def _cut_setup(self, S: int, J: int, parent, child, pk) -> None:
        """The per-key messages' plan: after its head (the same for every joint, or every segment, up to
        t_ns), each message is its static bytes and bytes of the frame's body; one gather of
        [static bytes; body] makes all of them, cut at fixed lengths."""
        r = self._rows
        vtick = pk("v") + pk(VERSION) + pk("tick")
        self._joint_head, self._seg_head = bytes([0x89]) + vtick, bytes([0x88]) + vtick
        static = bytearray()
        B = len(self._buf)

        def plan(items):
            idx, ends = [], []
            for pieces in items:
                for piece in pieces:
                    if isinstance(piece, bytes):          # static: from the static part (after the body)
                        idx.extend(range(B + len(static), B + len(static) + len(piece)))
                        static.extend(piece)
                    else:                                  # (start, length) in the body
                        idx.extend(range(piece[0], piece[0] + piece[1]))
                ends.append(len(idx))
            return np.array(idx, np.intp), ends

        self._jplan = plan([(pk("parent") + pk(parent[j]) + pk("child") + pk(child[j]) + pk("angle"),
                             (r["angle"][j], 9), pk("axis"), (r["axis"][j], 28), pk("valid"),
                             (r["joint_valid"][j], 1), pk("limit"), (r["limit"][j], 1)) for j in range(J)])
        self._splan = plan([(pk("q"), (r["q"][i], 37), pk("p_prox"), (r["p_prox"][i], 28), pk("p_dist"),
                             (r["p_dist"][i], 28), pk("valid"), (r["valid"][i], 1), pk("flags"), (r["flags"][i], 1))
                            for i in range(S)])
        self._static = np.frombuffer(bytes(static), np.uint8)

    def _split(self, frame: bytes) -> tuple[bytes, bytes, int]:
        """(tick's bytes, t_ns's bytes, where the body starts) of a packed frame."""
        o = len(self._head)
        n = _int_len(frame[o])
        tick = frame[o:o + n]
        o += n + len(self._k_tns)
        n = _int_len(frame[o])
        tns = frame[o:o + n]
        o += n + len(self._k_wall)
        return tick, tns, o + _int_len(frame[o])

    def _cut(self, frame: bytes, plan, head: bytes, which) -> list[bytes]:
        tick, tns, o = self._split(frame)
        src = np.concatenate([np.frombuffer(frame, np.uint8, offset=o), self._static])
        idx, ends = plan
        tails = src[idx].tobytes()
        pre = b"".join((head, tick, self._k_tns, tns))
        return [pre + tails[(ends[k - 1] if k else 0):ends[k]] for k in which]

    def joints(self, frame: bytes, which) -> list[bytes]:
        """The ``body/<subject>/joint/<joint>`` messages of joints ``which`` (indices), cut out of a frame
        this packer packed (or ``pack(frame_dict(...))`` of the same layout)."""
        return self._cut(frame, self._jplan, self._joint_head, which)

    def segments(self, frame: bytes, which) -> list[bytes]:
        """The ``body/<subject>/segment/<segment>`` messages of segments ``which`` (indices), as :meth:`joints`."""
        return self._cut(frame, self._splan, self._seg_head, which)


def pack(obj: dict) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def packer():
    """A packing function with the bytes of :func:`pack`, for one thread's hot path: it keeps its
    ``msgpack.Packer`` (``packb`` makes one every call: 1.8 against 0.8 us a joint message). Not to be
    shared between threads."""
    return msgpack.Packer(use_bin_type=True).pack


def unpack(data: bytes) -> dict:
    return msgpack.unpackb(data, raw=False)
