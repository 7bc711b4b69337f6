"""``isptrack bridge vmc|osc``: frames from zenoh to OSC over UDP, for avatar tools (VMC protocol:
VSeeFace, VRChat OSC tools, Unity EVMC4U, Blender add-ons) and for Max/MSP, TouchDesigner, Pure Data.

A zenoh consumer: each frame of ``body/<subject>/frame`` (decimated to ``--rate`` by its own time stamps,
never queued) becomes one OSC bundle sent to ``--target``. The conversion to Unity's conventions is in
isptrack/avatar.py; the addresses are in docs/bridges.md. OSC encoding is python-osc's (optional extra
``bridge``): about 0.6 ms per VMC bundle here, 4 % of a core at 60 Hz.
"""

from __future__ import annotations

import logging
import threading
import time

import numpy as np

from isptrack import messages
from isptrack.avatar import Avatar
from isptrack.body import BodyModel, Geometry
from service.signals import StopFlag, stop_on_signals

log = logging.getLogger("isptrack.bridge")


class _Osc:
    """python-osc's builders, imported on first use (an optional extra)."""

    def __init__(self):
        from pythonosc import osc_bundle_builder, osc_message_builder
        self.bb, self.mb = osc_bundle_builder, osc_message_builder

    def message(self, address: str, *args):
        m = self.mb.OscMessageBuilder(address=address)
        for a in args:
            m.add_arg(a, "s" if isinstance(a, str) else "i" if isinstance(a, (bool, int, np.bool_, np.integer))
                      else "f")
        return m.build()

    def bundle(self, msgs):
        b = self.bb.OscBundleBuilder(self.bb.IMMEDIATELY)
        for m in msgs:
            b.add_content(m)
        return b.build()


class VmcEncoder:
    """Frames -> VMC bundles: Root/Pos, Bone/Pos per bone (Unity HumanBodyBones names), OK, T."""

    def __init__(self, height_m: float = 1.75):
        self.height = height_m
        self.osc = _Osc()
        self.avatar: Avatar | None = None
        self._segs: list[str] | None = None
        self.t0: int | None = None

    def _avatar_for(self, segments: list[str]) -> Avatar:
        if self.avatar is None or segments != self._segs:
            self.avatar = Avatar(BodyModel(segments, Geometry.from_height(self.height)))
            self._segs = list(segments)
        return self.avatar

    def encode(self, fr: dict):
        av = self._avatar_for(fr["segments"])
        root_pos, L = av.convert(np.array(fr["q"]), np.array(fr["p_prox"]), np.array(fr["valid"]))
        o = self.osc
        msgs = [o.message("/VMC/Ext/Root/Pos", "root", *map(float, root_pos), 0.0, 0.0, 0.0, 1.0)]
        for name, p, q in zip(av.bones, av.bone_pos.tolist(), L.tolist()):
            msgs.append(o.message("/VMC/Ext/Bone/Pos", name, *p, *q))
        for name in av.fillers:
            msgs.append(o.message("/VMC/Ext/Bone/Pos", name, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0))
        if self.t0 is None:
            self.t0 = fr["t_ns"]
        # loaded, calibration state (3: calibrated), calibration mode (0: normal), tracking (1: all valid)
        msgs.append(o.message("/VMC/Ext/OK", 1, 3, 0, int(all(fr["valid"]))))
        msgs.append(o.message("/VMC/Ext/T", (fr["t_ns"] - self.t0) * 1e-9))
        return o.bundle(msgs)


class OscEncoder:
    """Frames -> plain OSC of our own naming (docs/bridges.md), our conventions (east-north-up, m, deg)."""

    def __init__(self):
        self.osc = _Osc()
        self.t0: int | None = None

    def encode(self, fr: dict):
        o = self.osc
        sub = fr["subject"]
        if self.t0 is None:
            self.t0 = fr["t_ns"]
        msgs = [o.message(f"/isptrack/{sub}/frame", int(fr["tick"]), (fr["t_ns"] - self.t0) * 1e-9,
                          int(all(fr["valid"])))]
        for i, s in enumerate(fr["segments"]):
            msgs.append(o.message(f"/isptrack/{sub}/segment/{s}", *fr["q"][i], *fr["p_prox"][i], *fr["p_dist"][i],
                                  int(fr["valid"][i]), int(fr["flags"][i])))
        for j, name in enumerate(fr["joints"]):
            msgs.append(o.message(f"/isptrack/{sub}/joint/{name}", float(np.degrees(fr["angle"][j])),
                                  *fr["axis"][j], int(fr["joint_valid"][j])))
        return o.bundle(msgs)


class Bridge:
    """Receives frames (zenoh callback thread), decimates to ``rate_hz`` by frame time, sends a bundle."""

    def __init__(self, encoder, target: tuple[str, int], rate_hz: float):
        from pythonosc.udp_client import UDPClient
        self.encoder = encoder
        self.client = UDPClient(*target)
        self.period_ns = int(1e9 / rate_hz)
        self.next_due = 0
        self.last_t = 0
        self.lock = threading.Lock()
        self.received = self.sent = self.errors = self.bad = 0

    def on_frame(self, sample) -> None:
        try:
            fr = messages.unpack(sample.payload.to_bytes())
            t = int(fr["t_ns"])
        except Exception:       # not a frame: counted, never fatal
            self.bad += 1
            return
        with self.lock:
            self.received += 1
            if t < self.last_t - 1_000_000_000:      # the daemon restarted on another clock
                self.next_due = 0
            self.last_t = t
            if t < self.next_due:
                return
            self.next_due = max(self.next_due + self.period_ns, t - self.period_ns // 2)
            try:
                bundle = self.encoder.encode(fr)
            except (KeyError, ValueError, TypeError, IndexError) as e:
                self.bad += 1
                if self.bad == 1:
                    log.warning("frame not converted: %s", e)
                return
            try:
                self.client.send(bundle)
                self.sent += 1
            except OSError as e:    # receiver gone (ICMP refusal), network down: keep going
                self.errors += 1
                if self.errors == 1 or self.errors % 1000 == 0:
                    log.warning("send to the receiver failed (%d times): %s", self.errors, e)



def add_arguments(p) -> None:
    from service.tools import common
    p.add_argument("kind", choices=["vmc", "osc"])
    p.add_argument("--target", default="127.0.0.1", help="receiver HOST[:PORT] (default port 39539 for vmc, "
                   "9000 for osc)")
    p.add_argument("--rate", type=float, default=60.0, help="bundles per second at most")
    p.add_argument("--height", type=float, default=1.75, help="subject height for the bones' offsets, m")
    p.add_argument("--duration", type=float, default=0, help="stop after S seconds")
    common.add_common(p)


def run(args) -> int:
    import sys

    from service.zsession import open_when_available, parse_hostport
    try:
        target = parse_hostport(args.target, 39539 if args.kind == "vmc" else 9000)
    except ValueError as e:
        print(f"isptrack bridge: --target {e}", file=sys.stderr)
        return 2
    try:
        enc = VmcEncoder(args.height) if args.kind == "vmc" else OscEncoder()
    except ImportError:
        print("isptrack bridge: needs python-osc (pip install 'isptrack[bridge]')", file=sys.stderr)
        return 69
    br = Bridge(enc, target, args.rate)
    stop = stop_on_signals(StopFlag())
    deadline = time.monotonic() + args.duration if args.duration else None
    s = open_when_available(args, stop, "bridge", deadline)
    if s is not None:
        with s:
            sub = s.declare_subscriber(f"body/{args.subject}/frame", br.on_frame)
            print(f"bridging body/{args.subject}/frame -> {args.kind} udp {target[0]}:{target[1]} at "
                  f"{args.rate:g} Hz", flush=True)
            stop.wait(None if deadline is None else max(0.0, deadline - time.monotonic()))
            sub.undeclare()
    print(f"{br.received} frames received, {br.sent} bundles sent, {br.errors} send errors, {br.bad} bad frames",
          flush=True)
    return 0
