"""``isptrack watch``: live view of joint angles, rates and validity."""

from __future__ import annotations

import sys
import threading
import time

import numpy as np

from isptrack.messages import unpack
from service.tools import common


def add_arguments(p) -> None:
    p.add_argument("--refresh", type=float, default=5.0, help="screen updates per second")
    p.add_argument("--count", type=int, default=0, help="print N views and stop (no screen clearing)")
    common.add_common(p)


def run(args) -> int:
    latest = {"frame": None, "status": None, "n": 0}
    cond = threading.Condition()

    def on_frame(sample):
        with cond:
            latest["frame"] = unpack(sample.payload.to_bytes())
            latest["n"] += 1
            cond.notify_all()

    def on_status(sample):
        latest["status"] = unpack(sample.payload.to_bytes())

    def show():
        shown = 0
        t_last, n_last = time.monotonic(), 0
        while not args.count or shown < args.count:
            with cond:
                cond.wait(1.0)
                fr = latest["frame"]
                n = latest["n"]
            now = time.monotonic()
            if fr is None or now - t_last < 1.0 / args.refresh:
                continue
            rate = (n - n_last) / (now - t_last)
            t_last, n_last = now, n
            shown += 1
            _draw(fr, latest["status"], rate, clear=not args.count)
    return common.with_subscribers(args, [(f"body/{args.subject}/frame", on_frame),
                                          (f"body/{args.subject}/status", on_status)], show, "watch",
                                   until=threading.Event())


def _draw(fr, status, rate, clear=True):
    lines = [f"subject {fr['subject']}  tick {fr['tick']}  {rate:.0f} frames/s"]
    if status:
        lines.append(f"state {status['state']}  loop {status['loop_hz']:.1f} Hz  overruns {status['overruns']}")
    lines.append(f"{'joint':<11} {'angle':>7}  {'axis (parent frame)':<22} ok")
    for j, name in enumerate(fr["joints"]):
        ax = " ".join(f"{a:+.2f}" for a in fr["axis"][j])
        ok = "yes" if fr["joint_valid"][j] else "NO"
        lim = " LIMIT" if fr["limit"][j] else ""
        lines.append(f"{name:<11} {np.degrees(fr['angle'][j]):7.1f}  {ax:<22} {ok}{lim}")
    if status:
        lines.append(f"{'ISP':<12} {'rate':>7} {'lost':>6} {'bad':>5} {'drift':>8}")
        for x in status["isp"]:
            lines.append(f"{x['segment']:<12} {x['rate_hz']:>7.1f} {x['lost']:>6} {x['corrupt']:>5} "
                         f"{x['drift_ppm']:>7.1f}p{'' if x['valid'] else '  INVALID'}")
    out = ("\x1b[H\x1b[2J" if clear else "") + "\n".join(lines) + "\n"
    sys.stdout.write(out)
    sys.stdout.flush()
