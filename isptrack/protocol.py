"""The ISP wire protocol, version 1 (``shared/PROTOCOL.md``): encoders and incremental decoders.

Binary framing: ``A5 5A LEN PAYLOAD[LEN] CRC16`` (CRC-16/CCITT-FALSE over LEN and PAYLOAD, little-endian).
A frame whose CRC fails is discarded and scanning resumes at the byte after its SYNC0, so a corrupt or
false frame never swallows the valid frame behind it. The ASCII variant carries one sample a line.

Decoders are incremental and pure: ``feed(bytes)`` returns what became complete. Samples come out as a
:class:`SampleBatch` of numpy arrays in SI units (m/s^2, rad/s, microtesla), converted with the device's
sensitivities (from INFO or given by the operator); samples of a device whose sensitivities are not yet
known are counted as dropped.
"""

from __future__ import annotations

import struct
from binascii import crc_hqx
from dataclasses import asdict, dataclass, field
from functools import reduce
from operator import xor

import numpy as np

from isptrack.rows import WIDTH, T

SYNC = b"\xa5\x5a"
MSG_SAMPLE = 0x01
MSG_INFO = 0x02
SAMPLE_LEN = 26
INFO_LEN = 30
MAX_LEN = 250
ASCII_MAX_LINE = 256

_SAMPLE = struct.Struct("<BBHI9h")      # type, dev, seq, t_us, acc[3], gyr[3], mag[3]
_SAMPLE_BODY = struct.Struct("<BHI9h")  # after the type byte
_INFO = struct.Struct("<BB12sBBHfff")
FRAME_LEN = SAMPLE_LEN + 5               # a whole SAMPLE frame: SYNC, LEN, payload, CRC
R_DONE, R_CLOSED = 5, 6                  # kernels.read_rows's results, after isp_scan's five
# a whole SAMPLE frame as numpy reads a run of them (the numpy scan's fast path)
_SAMPLE_DT = np.dtype([("sync", "<u2"), ("len", "u1"), ("type", "u1"), ("dev", "u1"), ("seq", "<u2"),
                       ("t_us", "<u4"), ("v", "<i2", (9,)), ("crc", "<u2")])
assert _SAMPLE_DT.itemsize == FRAME_LEN


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0). crc16(b"123456789") == 0x29B1."""
    return crc_hqx(data, 0xFFFF)


def encode_frame(payload: bytes) -> bytes:
    """Wrap a payload (its first byte is the message type) in SYNC, LEN and CRC."""
    n = len(payload)
    if not 1 <= n <= MAX_LEN:
        raise ValueError(f"payload length {n} outside 1..{MAX_LEN}")
    body = bytes([n]) + payload
    return SYNC + body + struct.pack("<H", crc16(body))


def encode_sample(dev: int, seq: int, t_us: int, acc, gyr, mag) -> bytes:
    """One SAMPLE frame (31 bytes) from raw counts; seq and t_us wrap as the device's do."""
    payload = _SAMPLE.pack(MSG_SAMPLE, dev, seq & 0xFFFF, t_us & 0xFFFFFFFF, *acc, *gyr, *mag)
    return encode_frame(payload)


def encode_samples(dev: int, seq, t_us, counts) -> bytes:
    """Many SAMPLE frames of one device at once: ``seq`` (n,), ``t_us`` (n,), ``counts`` (n, 9) int."""
    out = bytearray(31 * len(seq))
    pack = _SAMPLE.pack_into
    c = np.asarray(counts, dtype=np.int64).tolist()
    s = (np.asarray(seq, dtype=np.int64) & 0xFFFF).tolist()
    t = (np.asarray(t_us, dtype=np.int64) & 0xFFFFFFFF).tolist()
    mv = memoryview(out)
    for k in range(len(s)):
        o = 31 * k
        out[o] = 0xA5
        out[o + 1] = 0x5A
        out[o + 2] = SAMPLE_LEN
        pack(out, o + 3, MSG_SAMPLE, dev, s[k], t[k], *c[k])
        crc = crc_hqx(mv[o + 2:o + 29], 0xFFFF)
        out[o + 29] = crc & 0xFF
        out[o + 30] = crc >> 8
    return bytes(out)


@dataclass(frozen=True)
class Info:
    """Message 0x02 INFO: who a device is and how to read its counts."""

    dev: int
    serial: str
    fw_major: int
    fw_minor: int
    rate_hz: int
    acc_lsb: float   # m/s^2 per count
    gyr_lsb: float   # rad/s per count
    mag_lsb: float   # uT per count

    def sensitivities(self) -> tuple[float, float, float]:
        return (self.acc_lsb, self.gyr_lsb, self.mag_lsb)


REFERENCE_LSB = (9.80665e-3, 1e-3, 0.1)


def encode_info(info: Info) -> bytes:
    payload = _INFO.pack(MSG_INFO, info.dev, info.serial.encode("ascii")[:12], info.fw_major,
                         info.fw_minor, info.rate_hz, info.acc_lsb, info.gyr_lsb, info.mag_lsb)
    return encode_frame(payload)


def encode_ascii(dev: int, seq: int, t_us: int, acc, gyr, mag) -> bytes:
    """One ASCII-variant line, values in SI units."""
    vals = ",".join(f"{v:.6g}" for v in (*acc, *gyr, *mag))
    body = f"ISP,{dev},{seq & 0xFFFF},{t_us & 0xFFFFFFFF},{vals}".encode("ascii")
    return b"$" + body + b"*" + f"{reduce(xor, body, 0):02X}".encode("ascii") + b"\r\n"


@dataclass
class Counters:
    """What a decoder has seen on one port. Every byte is either in a frame or in ``bytes_discarded``."""

    bytes: int = 0
    frames: int = 0            # valid frames (any type)
    samples: int = 0           # SAMPLE messages delivered in SI units
    infos: int = 0
    crc_errors: int = 0        # candidate frames whose CRC failed (binary) / bad checksums (ascii)
    bad_length: int = 0        # LEN of 0 or > 250, or a known type with the wrong LEN
    resyncs: int = 0           # times bytes were skipped to find the next SYNC
    false_sync: int = 0        # incomplete candidates proven false by a valid frame inside their range
    bytes_discarded: int = 0
    unknown_types: int = 0
    malformed: int = 0         # ascii: wrong field count, unparsable number, overlong line
    dropped_no_info: int = 0   # samples of a device whose sensitivities are not known yet
    duplicates: int = 0
    seq_gaps: int = 0          # gaps in seq
    lost_samples: int = 0      # samples missing inside those gaps
    restarts: int = 0          # device restarted or swapped (INFO changed, seq/t_us went backwards)

    def as_dict(self) -> dict:
        return asdict(self)


@dataclass
class SampleBatch:
    """Samples decoded from one ``feed``, in arrival order; n samples.

    dev (n,) int; seq (n,) int; t_us (n,) int64, the raw device clock (wraps at 2^32);
    restart (n,) bool, true on the first sample after that device restarted;
    acc (n, 3) m/s^2; gyr (n, 3) rad/s; mag (n, 3) uT.
    """

    dev: np.ndarray
    seq: np.ndarray
    t_us: np.ndarray
    restart: np.ndarray
    acc: np.ndarray
    gyr: np.ndarray
    mag: np.ndarray

    def __len__(self) -> int:
        return len(self.dev)

    @staticmethod
    def empty() -> "SampleBatch":
        z = np.zeros(0, dtype=np.int64)
        v = np.zeros((0, 3))
        return SampleBatch(z, z, z, np.zeros(0, dtype=bool), v, v, v)

    @staticmethod
    def concat(batches: list["SampleBatch"]) -> "SampleBatch":
        if not batches:
            return _EMPTY
        if len(batches) == 1:
            return batches[0]
        return SampleBatch(*(np.concatenate([getattr(b, f) for b in batches])
                             for f in ("dev", "seq", "t_us", "restart", "acc", "gyr", "mag")))


_EMPTY = SampleBatch.empty()     # shared: zero-length arrays nobody can write into


@dataclass
class Decoded:
    """What one ``feed`` produced."""

    samples: SampleBatch
    infos: list[Info] = field(default_factory=list)
    restarts: list[int] = field(default_factory=list)   # device ids that restarted or were swapped
    # what the compiled scan knows for free, so that readers skip looking (True: maybe, look)
    several_devices: bool = True     # the samples may be of more than one device
    any_restart: bool = True         # some sample may begin an epoch (samples.restart)


@dataclass
class _Dev:
    lsb: tuple[float, float, float] | None = None
    fixed: bool = False          # sensitivities given by the operator: INFO does not override them
    info: Info | None = None
    seq: int | None = None
    t_us: int | None = None
    restart_next: bool = False   # INFO changed: the next sample begins a new epoch (a pack swapped)
    scale: object = None         # (9,) counts -> SI, cached for ``scale_of`` (the lsb tuple it was built from)
    scale_of: object = None


def printable_serial(raw: bytes) -> str:
    """INFO's serial (ASCII, NUL-padded) as text that is safe to print, log and show: bytes outside
    printable ASCII (control characters, terminal escapes, anything non-ASCII) become ``\\xNN``."""
    return "".join(chr(b) if 0x20 <= b < 0x7F and b != 0x5C else f"\\x{b:02x}" for b in raw.rstrip(b"\0"))


class _Tracker:
    """Per-device state shared by both decoders: sensitivities, seq gaps, restarts, SI conversion."""

    def __init__(self, counters: Counters, sensitivities: dict[int, tuple[float, float, float]] | None):
        self.c = counters
        self.devs: dict[int, _Dev] = {}
        for d, lsb in (sensitivities or {}).items():
            self.devs[d] = _Dev(lsb=tuple(lsb), fixed=True)

    def dev(self, d: int) -> _Dev:
        st = self.devs.get(d)
        if st is None:
            st = self.devs[d] = _Dev()
        return st

    def info(self, info: Info, out: Decoded) -> None:
        st = self.dev(info.dev)
        if st.info is not None and (st.info.serial != info.serial
                                    or st.info.sensitivities() != info.sensitivities()):
            self.c.restarts += 1
            out.restarts.append(info.dev)
            st.seq = st.t_us = None
            st.restart_next = True      # its clock is another pack's: the aligner starts a new epoch
        st.info = info
        if not st.fixed:
            st.lsb = info.sensitivities()
        out.infos.append(info)

    def convert(self, raw: list, si: bool, out: Decoded, batches: list[SampleBatch]) -> None:
        """raw: rows (dev, seq, t_us, acc3, gyr3, mag3), counts (binary) or SI (ascii), arrival order.

        The per-sample bookkeeping is plain Python (batches from one read are a few samples, where numpy's
        per-call cost would dominate); the conversion to SI is one numpy multiply per device.
        """
        c = self.c
        keep: dict[int, list] = {}
        restart_at: dict[int, list] = {}
        for row in raw:
            d = row[0]
            st = self.devs.get(d)
            if st is None:
                st = self.devs[d] = _Dev()
            if not si and st.lsb is None:
                c.dropped_no_info += 1
                continue
            seq, t = row[1], row[2]
            rs = st.restart_next
            st.restart_next = False
            if st.seq is not None:
                dseq = ((seq - st.seq + 0x8000) & 0xFFFF) - 0x8000
                dt = ((t - st.t_us + 0x80000000) & 0xFFFFFFFF) - 0x80000000
                if dseq == 0 and dt == 0:
                    c.duplicates += 1
                    continue
                if dt < 0 or dseq < 0:
                    rs = True
                    c.restarts += 1
                    out.restarts.append(d)
                elif dseq > 1:
                    c.seq_gaps += 1
                    c.lost_samples += dseq - 1
            st.seq, st.t_us = seq, t
            keep.setdefault(d, []).append(row)
            restart_at.setdefault(d, []).append(rs)
        for d, rows in keep.items():
            arr = np.array(rows, dtype=np.float64)
            vals = arr[:, 3:12]
            if not si:
                st = self.devs[d]
                if st.scale_of is not st.lsb:          # the SI scale vector, rebuilt when INFO changes it
                    a, g, m = st.lsb
                    st.scale, st.scale_of = np.array([a, a, a, g, g, g, m, m, m]), st.lsb
                vals = vals * st.scale
            n = len(rows)
            c.samples += n
            ints = arr[:, 1:3].astype(np.int64)
            batches.append(SampleBatch(np.full(n, d, dtype=np.int64), ints[:, 0], ints[:, 1],
                                       np.array(restart_at[d], dtype=bool), vals[:, 0:3], vals[:, 3:6],
                                       vals[:, 6:9]))


class _Decoder:
    """What both decoders share: counters, the pending bytes, the per-device tracker."""

    def __init__(self, sensitivities: dict[int, tuple[float, float, float]] | None = None):
        self.counters = Counters()
        self._buf = bytearray()
        self._t = _Tracker(self.counters, sensitivities)

    @property
    def devices(self) -> dict[int, _Dev]:
        return self._t.devs


class BinaryDecoder(_Decoder):
    """Incremental decoder of the binary framing. ``feed(data)`` -> :class:`Decoded`.

    ``sensitivities`` maps device id -> (acc_lsb, gyr_lsb, mag_lsb) given by the operator; otherwise
    they come from each device's INFO.

    With the compiled kernels (``compiled``, default :data:`isptrack.kernels.ENABLED`) the frames are
    scanned and checked by ``kernels.isp_scan`` (about 10x less interpreter work per frame); the Python
    scan (:meth:`_scan`) is its reference, and the tests hold the two to the same samples and counters on
    damaged streams fed in arbitrary chunks. Without them, the run of intact SAMPLE frames of one device
    that begins a read is checked and converted at once (``fast``, :meth:`_run_of_samples`: 3x less work
    a read), the rest frame by frame; ``fast=False`` is the plain loop, held equal to it the same way.
    """

    def __init__(self, sensitivities: dict[int, tuple[float, float, float]] | None = None,
                 compiled: bool | None = None, fast: bool = True):
        super().__init__(sensitivities)
        from isptrack import kernels
        self.compiled = kernels.use(compiled)
        self.fast = fast
        if self.compiled:
            from isptrack.kernels import protocol as kp
            self._isp_scan = kernels.isp_scan
            self._read_rows = kernels.read_rows
            self._scratch = None
            self._known = np.zeros(256, dtype=np.uint8)   # per device id: the kernel's state (_Dev's)
            self._scale = np.zeros((256, 9))
            self._kseq = np.full(256, -1, dtype=np.int64)
            self._ktus = np.full(256, -1, dtype=np.int64)
            self._krs = np.zeros(256, dtype=np.uint8)
            self._cnt = np.zeros(kp.N_COUNTERS, dtype=np.int64)
            self._res = np.zeros(8, dtype=np.int64)     # isp_scan's 5, read_rows's 2 more
            self._rsdev = np.zeros(64, dtype=np.int64)
            for d, st in self._t.devs.items():
                self._set_scale(d, st)

    def feed(self, data: bytes) -> Decoded:
        c = self.counters
        c.bytes += len(data)
        buf = self._buf
        buf += data
        if self.compiled:
            return self._kernel_feed(buf)
        return self._scan(buf)

    # the Counters fields the kernel's cnt slots add to, in slot order (kernels.protocol.C_*)
    _COUNTERS = ("frames", "resyncs", "bytes_discarded", "bad_length", "false_sync", "crc_errors",
                 "unknown_types", "duplicates", "restarts", "seq_gaps", "lost_samples", "dropped_no_info",
                 "samples")

    def _set_scale(self, d: int, st: _Dev) -> None:
        self._known[d] = st.lsb is not None
        if st.lsb is not None:
            a, g, m = st.lsb
            self._scale[d] = (a, a, a, g, g, g, m, m, m)

    def _kernel_reset(self, cap: int) -> None:
        """Before a scan of up to ``cap`` samples: room for its restarts, the counters and results zeroed."""
        if len(self._rsdev) < cap:
            self._rsdev = np.zeros(cap, dtype=np.int64)
        self._cnt.fill(0)                            # (fill: a third of a slice assignment's cost)
        self._res.fill(0)

    @staticmethod
    def _kernel_outputs(cap: int) -> tuple:
        """The scan's outputs for up to ``cap`` samples: ints (3, cap), restart (cap,), vals (cap, 9)."""
        return np.empty((3, cap), dtype=np.int64), np.empty(cap, dtype=np.uint8), np.empty((cap, 9))

    def feed_rows(self, data: bytes, dev: int, aligner, r0: float):
        """:meth:`feed`, and for the usual read (samples of device ``dev`` alone, none beginning an epoch, no
        INFO) also the clock (``aligner``, a compiled :class:`isptrack.align.ClockAligner`, at receive time r0
        ns) and the rows, in one compiled call (``kernels.read_rows``). Returns (rows (n, WIDTH), None) for
        such a read, else (None, the :class:`Decoded` that :meth:`feed` gives, the aligner untouched)."""
        self.counters.bytes += len(data)
        buf = self._buf
        buf += data
        n = len(buf)
        cap = n // FRAME_LEN + 1
        self._kernel_reset(cap)
        sc = self._scratch                # the scan's outputs and the instants, kept while no batch took them
        if sc is None or len(sc[3]) < cap:
            sc = self._scratch = (*self._kernel_outputs(2 * cap), np.empty(2 * cap))
        ints, restart, vals, host = sc
        st, win_ns, slew, closed, tdev = aligner.kernel_state(cap)
        rows = np.empty((cap, WIDTH))     # fresh: the segment's buffer keeps it
        res = self._res
        a = np.frombuffer(buf, dtype=np.uint8)
        try:
            p = self._read_rows(a, n, 0, self._known, self._scale, self._kseq, self._ktus, self._krs, ints, restart,
                                vals, self._rsdev, self._cnt, res, dev, r0, st, win_ns, slew, closed, tdev, host, rows)
        finally:
            del a
        done = int(res[R_DONE])
        if done == 0:
            self._scratch = None          # the batch keeps views of these arrays
            return None, self._kernel_feed(buf, (p, n, ints, restart, vals))
        self._add_counters()
        del buf[:p]
        k = int(res[0])
        if done == 2:                     # windows closed: fit, then map (Python's part)
            aligner.after_feed(int(res[R_CLOSED]), tdev[:k], r0, host[:k])
            rows[:k, T] = host[:k]
        aligner.note_read()
        return rows[:k], None

    def _add_counters(self) -> None:
        c = self.counters
        for name, v in zip(self._COUNTERS, self._cnt.tolist()):
            if v:
                setattr(c, name, getattr(c, name) + v)

    def _kernel_feed(self, buf: bytearray, pre: tuple | None = None) -> Decoded:
        """The compiled scan of ``buf``; ``pre``: its first call made already (by :meth:`feed_rows`): (the
        offset it returned, n and the arrays it wrote)."""
        if pre is None:
            n = len(buf)
            cap = n // FRAME_LEN + 1
            self._kernel_reset(cap)
            ints, restart, vals = self._kernel_outputs(cap)     # fresh: the batch keeps views of them
            p, scanned = 0, False
        else:
            (p, n, ints, restart, vals), scanned = pre, True
        out = Decoded(_EMPTY)
        cnt, res = self._cnt, self._res
        cuts = [0]
        a = np.frombuffer(buf, dtype=np.uint8)
        try:
            while True:
                if not scanned:
                    res[1] = 0
                    p = self._isp_scan(a, n, p, self._known, self._scale, self._kseq, self._ktus, self._krs, ints,
                                       restart, vals, self._rsdev, cnt, res)
                scanned = False
                if res[1]:
                    out.restarts.extend(self._rsdev[:int(res[1])].tolist())
                if res[2] < 0:
                    break
                cuts.append(int(res[0]))             # samples before an INFO are a batch of their own
                self._kernel_info(buf, int(res[2]), out)
        finally:
            del a
        self._add_counters()
        del buf[:p]
        k = int(res[0])
        if k == 0:
            out.samples = _EMPTY
            return out
        rs = restart.view(bool)
        out.any_restart = bool(res[4])
        if len(cuts) == 1 and not res[3]:           # the usual read: one device, no INFO
            out.samples = SampleBatch(ints[0, :k], ints[1, :k], ints[2, :k], rs[:k], vals[:k, 0:3], vals[:k, 3:6],
                                      vals[:k, 6:9])
            out.several_devices = False
            return out
        batches = []                                 # as convert makes them: per stretch, per device in
        cuts.append(k)                               # the order each first appears
        for lo, hi in zip(cuts[:-1], cuts[1:]):
            if hi <= lo:
                continue
            dev = ints[0, lo:hi]
            for d in dict.fromkeys(dev.tolist()):
                sel = np.flatnonzero(dev == d) + lo
                v = vals[sel]
                batches.append(SampleBatch(ints[0, sel], ints[1, sel], ints[2, sel], rs[sel], v[:, 0:3], v[:, 3:6],
                                           v[:, 6:9]))
        out.samples = SampleBatch.concat(batches)
        return out

    def _kernel_info(self, buf: bytearray, i: int, out: Decoded) -> None:
        """An INFO frame at buf[i]: the Python tracker's handling, with the kernel's device state."""
        d = buf[i + 4]
        st = self._t.dev(d)
        st.seq = None if self._kseq[d] < 0 else int(self._kseq[d])
        st.t_us = None if self._ktus[d] < 0 else int(self._ktus[d])
        st.restart_next = bool(self._krs[d])
        mv = memoryview(buf)
        try:
            self._info(mv[i + 3:i + 3 + INFO_LEN], out)
        finally:
            mv.release()
        self._kseq[d] = -1 if st.seq is None else st.seq
        self._ktus[d] = -1 if st.t_us is None else st.t_us
        self._krs[d] = st.restart_next
        self._set_scale(d, st)

    def _run_of_samples(self, buf: bytearray, mv, out: Decoded, batches: list) -> int:
        """The numpy scan's fast path: the run of intact SAMPLE frames of one announced device that
        begins the buffer (what a read of a healthy port is, but for its last partial frame), checked
        frame by frame by their header and CRC alone, then decoded at once, with the per-sample
        bookkeeping of ``_Tracker.convert`` (tests/test_protocol.py holds the two equal on damaged
        streams). Returns the bytes it took; the loop goes on from there."""
        m = len(buf) // FRAME_LEN
        if m < 2 or buf[0] != 0xA5:
            return 0
        d = buf[4]
        st = self._t.devs.get(d)
        if st is None or st.lsb is None:
            return 0
        head = bytes((0xA5, 0x5A, SAMPLE_LEN, MSG_SAMPLE, d))
        k, o = 0, 0
        while k < m and buf[o:o + 5] == head and \
                crc_hqx(mv[o + 2:o + FRAME_LEN - 2], 0xFFFF) == buf[o + FRAME_LEN - 2] | (buf[o + FRAME_LEN - 1] << 8):
            k += 1
            o += FRAME_LEN
        if k == 0:
            return 0
        rec = np.frombuffer(buf, dtype=_SAMPLE_DT, count=k)
        seqs, ts = rec["seq"].tolist(), rec["t_us"].tolist()
        vals = rec["v"].astype(np.float64)
        del rec
        c = self.counters
        c.frames += k
        rs_first = st.restart_next
        st.restart_next = False
        ps, pt = st.seq, st.t_us
        restarts: list[int] = []
        dups: list[int] = []
        for j in range(k):
            sq, t = seqs[j], ts[j]
            if ps is not None:
                dseq = ((sq - ps + 0x8000) & 0xFFFF) - 0x8000
                dt = ((t - pt + 0x80000000) & 0xFFFFFFFF) - 0x80000000
                if dseq != 1 or dt < 0:          # anything but the next sample
                    if dseq == 0 and dt == 0:
                        dups.append(j)
                        continue
                    if dt < 0 or dseq < 0:
                        restarts.append(j)
                        c.restarts += 1
                        out.restarts.append(d)
                    elif dseq > 1:
                        c.seq_gaps += 1
                        c.lost_samples += dseq - 1
            ps, pt = sq, t
        st.seq, st.t_us = ps, pt
        restart = np.zeros(k, dtype=bool)
        if restarts:
            restart[restarts] = True
        restart[0] |= rs_first
        seq, t = np.array(seqs, dtype=np.int64), np.array(ts, dtype=np.int64)
        if dups:
            c.duplicates += len(dups)
            keep = np.ones(k, dtype=bool)
            keep[dups] = False
            seq, t, restart, vals = seq[keep], t[keep], restart[keep], vals[keep]
        if st.scale_of is not st.lsb:
            a, g, mm = st.lsb
            st.scale, st.scale_of = np.array([a, a, a, g, g, g, mm, mm, mm]), st.lsb
        vals *= st.scale
        n = len(seq)
        c.samples += n
        if n:
            batches.append(SampleBatch(np.full(n, d, dtype=np.int64), seq, t, restart, vals[:, 0:3], vals[:, 3:6],
                                       vals[:, 6:9]))
        return o

    def _scan(self, buf: bytearray) -> Decoded:
        """Frame by frame in Python (after the run of intact samples that begins the buffer, taken at once:
        ``fast``): the reference of the compiled scan."""
        c = self.counters
        n = len(buf)
        mv = memoryview(buf)
        out = Decoded(_EMPTY)
        batches: list[SampleBatch] = []
        raw: list[tuple] = []
        unpack = _SAMPLE_BODY.unpack_from
        p = 0
        discarded = 0
        try:
            if self.fast:
                p = self._run_of_samples(buf, mv, out, batches)
            lead = batches[0] if batches else None   # the fast path's run: first in its device's group
            while True:
                i = buf.find(SYNC, p)
                if i < 0:
                    keep = n - 1 if n > p and buf[n - 1] == 0xA5 else n
                    if keep > p:
                        discarded += keep - p
                        c.resyncs += 1
                    p = keep
                    break
                if i > p:
                    discarded += i - p
                    c.resyncs += 1
                    p = i
                if i + 3 > n:
                    break
                length = buf[i + 2]
                if length == 0 or length > MAX_LEN:
                    c.bad_length += 1
                    discarded += 1
                    p = i + 1
                    continue
                end = i + 5 + length
                if end > n:
                    # incomplete: wait for it, unless a complete valid frame starts inside its range,
                    # which proves this SYNC false (so a false SYNC with a large LEN cannot hold back
                    # the frames behind it until 255 bytes have arrived)
                    j = self._valid_frame_after(buf, mv, i + 1, n)
                    if j < 0:
                        break
                    c.false_sync += 1
                    discarded += j - i
                    p = j
                    continue
                if crc_hqx(mv[i + 2:end - 2], 0xFFFF) != buf[end - 2] | (buf[end - 1] << 8):
                    c.crc_errors += 1
                    discarded += 1
                    p = i + 1
                    continue
                c.frames += 1
                typ = buf[i + 3]
                if typ == MSG_SAMPLE:
                    if length == SAMPLE_LEN:
                        raw.append(unpack(buf, i + 4))
                    else:
                        c.bad_length += 1
                elif typ == MSG_INFO:
                    if length == INFO_LEN:
                        if raw:
                            self._convert(raw, out, batches, lead)
                            raw = []
                        lead = None                  # the samples after an INFO are grouped anew
                        self._info(mv[i + 3:end - 2], out)
                    else:
                        c.bad_length += 1
                else:
                    c.unknown_types += 1
                p = end
        finally:
            mv.release()
        c.bytes_discarded += discarded
        del buf[:p]
        if raw:
            self._convert(raw, out, batches, lead)
        out.samples = SampleBatch.concat(batches)
        return out

    def _convert(self, raw: list, out: Decoded, batches: list, lead: SampleBatch | None) -> None:
        """``_Tracker.convert`` of the loop's rows; after the fast path's run ``lead`` (the last of
        ``batches``), that run's device's rows join it, ahead of the other devices' (convert groups a
        stretch's samples by device, in the order each first appears, and the run's device came first)."""
        if lead is None:
            self._t.convert(raw, False, out, batches)
            return
        new: list[SampleBatch] = []
        self._t.convert(raw, False, out, new)
        d = int(lead.dev[0])
        mine = [b for b in new if int(b.dev[0]) == d]
        if mine:
            batches[-1] = SampleBatch.concat([lead] + mine)
        batches.extend(b for b in new if int(b.dev[0]) != d)

    @staticmethod
    def _valid_frame_after(buf, mv, start: int, n: int) -> int:
        """Offset of the first complete, CRC-valid frame at or after ``start``, or -1."""
        j = buf.find(SYNC, start)
        while 0 <= j and j + 3 <= n:
            length = buf[j + 2]
            end = j + 5 + length
            if 0 < length <= MAX_LEN and end <= n and \
                    crc_hqx(mv[j + 2:end - 2], 0xFFFF) == buf[end - 2] | (buf[end - 1] << 8):
                return j
            j = buf.find(SYNC, j + 1)
        return -1

    def _info(self, payload, out: Decoded) -> None:
        _, dev, serial, fmaj, fmin, rate, a, g, m = _INFO.unpack(payload)
        self.counters.infos += 1
        info = Info(dev, printable_serial(serial), fmaj, fmin, rate, a, g, m)
        self._t.info(info, out)


class AsciiDecoder(_Decoder):
    """Incremental decoder of the ASCII variant: ``$ISP,dev,seq,t_us,ax..mz*CS\\r\\n``, SI units."""

    def __init__(self, sensitivities=None):
        super().__init__(None)   # values are SI already
        self._skip = False       # inside an overlong line: drop until its newline

    def feed(self, data: bytes) -> Decoded:
        c = self.counters
        c.bytes += len(data)
        self._buf += data
        lines = self._buf.split(b"\n")
        tail = lines.pop()
        out = Decoded(_EMPTY)
        rows = []
        for line in lines:
            if self._skip:
                self._skip = False
                c.bytes_discarded += len(line) + 1
                continue
            row = self._parse(bytes(line))
            if row is None:
                c.bytes_discarded += len(line) + 1
            else:
                c.frames += 1
                rows.append(row)
        if len(tail) > ASCII_MAX_LINE:
            c.malformed += 0 if self._skip else 1
            c.bytes_discarded += len(tail)
            self._skip = True
            tail = b""
        self._buf = bytearray(tail)
        batches: list[SampleBatch] = []
        if rows:
            self._t.convert(rows, True, out, batches)
        out.samples = SampleBatch.concat(batches)
        return out

    def _parse(self, line: bytes):
        c = self.counters
        line = line.rstrip(b"\r")
        if len(line) + 1 > ASCII_MAX_LINE:
            c.malformed += 1
            return None
        start = line.find(b"$")
        if start < 0:
            if line.strip():
                c.malformed += 1
            return None
        star = line.rfind(b"*")
        if star < start or len(line) - star != 3:
            c.malformed += 1
            return None
        body = line[start + 1:star]
        try:
            cs = int(line[star + 1:], 16)
        except ValueError:
            c.malformed += 1
            return None
        if reduce(xor, body, 0) != cs:
            c.crc_errors += 1
            return None
        parts = body.split(b",")
        if len(parts) != 13 or parts[0] != b"ISP":
            c.malformed += 1
            return None
        try:
            dev, seq, t = int(parts[1]), int(parts[2]), int(parts[3])
            vals = [float(x) for x in parts[4:]]
        except ValueError:
            c.malformed += 1
            return None
        if not (0 <= dev <= 255 and 0 <= seq <= 0xFFFF and 0 <= t <= 0xFFFFFFFF) or not np.all(
                np.isfinite(vals)):
            c.malformed += 1
            return None
        return (dev, seq, t, *vals)


def make_decoder(protocol: str, sensitivities=None):
    """The decoder for a port's ``protocol`` ("binary" or "ascii")."""
    if protocol == "binary":
        return BinaryDecoder(sensitivities)
    if protocol == "ascii":
        return AsciiDecoder()
    raise ValueError(f"unknown protocol {protocol!r}")
