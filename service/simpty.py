"""``isptrack sim``: the simulated body on pseudo-terminals, one per ISP, as real ports to any program.

Each ISP gets a pty whose slave is linked at ``DIR/<segment>``; bytes are written at real-time pace.
The ground truth (segment orientations, joint axis-angle pairs, segment-end positions) is written to a
msgpack stream at ``--truth`` with host monotonic times, so tests can compare the daemon's output.
An unplug (``--unplug SEG:AT:DUR``) closes the pty and removes the link; a new pty appears at the same
path DUR seconds later, as a replugged USB adapter would.
"""

from __future__ import annotations

import logging
import os
import signal
import time
import tty
from pathlib import Path

import msgpack
import numpy as np

from isptrack import rotations as rot
from isptrack.body import SEGMENTS, BodyModel
from isptrack.sim.sensors import BodySim
from service.simhub import SimOptions, make_isp

log = logging.getLogger("isptrack.sim")


class PtyPort:
    def __init__(self, path: Path):
        self.path = path
        self.master = None
        self.slave = None
        self.pending = bytearray()
        self.dropped = 0
        self.plug()

    def plug(self):
        m, s = os.openpty()
        tty.setraw(s)
        os.set_blocking(m, False)
        self.master, self.slave = m, s
        tmp = self.path.with_name(self.path.name + ".tmp")
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        os.symlink(os.ttyname(s), tmp)
        os.replace(tmp, self.path)

    def unplug(self):
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except (OSError, TypeError):
                pass
        self.master = self.slave = None
        self.pending.clear()

    def write(self, data: bytes):
        if self.master is None:
            return
        self.pending += data
        try:
            n = os.write(self.master, self.pending)
            del self.pending[:n]
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            pass
        if len(self.pending) > 1 << 16:
            self.dropped += len(self.pending)
            self.pending.clear()


def run(directory: str, opts: SimOptions, segments: list[str], rates: dict[str, float], truth: str | None,
        truth_hz: float, duration: float | None, unplug: list[tuple[str, float, float]],
        period_s: float = 0.004) -> int:
    d = Path(directory)
    d.mkdir(parents=True, exist_ok=True)
    motion = opts.make_motion()
    isps = []
    for s in segments:
        o = SimOptions(**{**opts.__dict__, "rate": rates.get(s, opts.rate)})
        isps.append(make_isp(s, o, motion))
    ports = {s: PtyPort(d / s) for s in segments}
    sim = BodySim(isps)
    body = BodyModel(list(SEGMENTS), motion.geometry)
    stop = {"flag": False}
    signal.signal(signal.SIGTERM, lambda *a: stop.update(flag=True))
    signal.signal(signal.SIGINT, lambda *a: stop.update(flag=True))
    t0 = time.monotonic_ns()
    tf = open(truth, "wb") if truth else None
    if tf:
        tf.write(msgpack.packb({"type": "header", "v": 1, "t0_ns": t0, "motion": opts.motion, "seed": opts.seed,
                                "hold": opts.hold, "heading": opts.heading, "segments": list(SEGMENTS),
                                "joints": body.joints, "mounts": {e.segment: e.R_seg_sensor.tolist() for e in isps},
                                "rates": {e.segment: e.dev.rate_hz for e in isps}}))
        tf.flush()
    next_truth = 0.0
    unplugged: dict[str, float] = {}
    log.info("simulating %d ISPs in %s (%s)", len(segments), d, opts.motion)
    try:
        while not stop["flag"]:
            t = (time.monotonic_ns() - t0) * 1e-9
            if duration is not None and t >= duration:
                break
            out = sim.step(t)
            for seg, (data, _) in out.items():
                port = ports[seg]
                for useg, at, dur in unplug:
                    if useg == seg and at <= t < at + dur and seg not in unplugged:
                        port.unplug()
                        unplugged[seg] = at + dur
                        log.info("unplugged %s", seg)
                if seg in unplugged:
                    if t >= unplugged[seg]:
                        port.plug()
                        del unplugged[seg]
                        log.info("replugged %s", seg)
                    else:
                        continue
                port.write(data)
            if tf and t >= next_truth:
                tt = np.array([t])
                R, P = motion.frames(tt)
                q_pc, axis, theta = body.joint_angles(R[0])
                dist = P[0] + np.einsum("sij,sj->si", R[0], body.distal)
                tf.write(msgpack.packb({"type": "truth", "t_ns": t0 + int(t * 1e9),
                                        "q": rot.quat_from_matrix(R[0]).tolist(), "angle": theta.tolist(),
                                        "axis": axis.tolist(), "p_prox": P[0].tolist(), "p_dist": dist.tolist()}))
                tf.flush()
                next_truth += 1.0 / truth_hz
            time.sleep(max(0.0, period_s - ((time.monotonic_ns() - t0) * 1e-9 - t)))
    finally:
        for p in ports.values():
            p.unplug()
        if tf:
            tf.close()
    return 0


def read_truth(path: str) -> tuple[dict, list[dict]]:
    """Header and records of a truth file (a truncated tail is ignored)."""
    with open(path, "rb") as f:
        up = msgpack.Unpacker(f, raw=False)
        recs = []
        try:
            for r in up:
                recs.append(r)
        except (msgpack.OutOfData, ValueError):
            pass
    return recs[0], recs[1:]
