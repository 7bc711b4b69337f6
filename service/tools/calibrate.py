"""``isptrack calibrate``: calibration: N-pose (mounting on the body) or per-ISP sensors."""

from __future__ import annotations

import json
import sys
import threading

import zenoh

from isptrack.messages import unpack
from service.tools import common


def add_arguments(p) -> None:
    p.add_argument("--procedure", default="npose",
                   choices=["npose", "tpose", "functional", "gyro", "magnetometer", "accelerometer"])
    p.add_argument("--isp", default=None, help="segments whose ISPs to calibrate, comma-separated (default all)")
    p.add_argument("--max-wait", type=float, default=180.0, help="give up waiting for a result after this, s")
    p.add_argument("--heading", type=float, default=None, help="subject heading, deg from north (default: "
                   "from the lower-trunk pack)")
    common.add_common(p, timeout=8.0)


def run(args) -> int:

    sel = f"body/{args.subject}/calibrate?procedure={args.procedure}"
    if args.heading is not None:
        sel += f"&heading_deg={args.heading}"
    if args.isp:
        sel += f"&isp={args.isp}"
    final = {}
    done = threading.Event()

    def on_progress(sample):
        m = unpack(sample.payload.to_bytes())
        if m.get("procedure") != args.procedure:
            return
        if m.get("state") in ("done", "failed"):
            final.update(m)
            done.set()
            return
        parts = [f"{seg} [{'#' * int(20 * x['progress']):<20}] {100 * x['progress']:3.0f} %  {x['hint']}"
                 for seg, x in (m.get("isp") or m.get("joints") or {}).items()]
        sys.stdout.write("\x1b[2K\r" + " | ".join(parts)[:200] if sys.stdout.isatty() else " | ".join(parts) + "\n")
        sys.stdout.flush()
    try:
        with common.session(args) as s:
            sub = s.declare_subscriber(f"body/{args.subject}/calibration/progress", on_progress)
            replies = list(s.get(sel, timeout=args.timeout))
            if not replies:
                print(f"isptrack calibrate: no daemon answered for subject {args.subject!r}", file=sys.stderr)
                sub.undeclare()
                return 3
            r = replies[0]
            if r.err is not None:
                res = json.loads(r.err.payload.to_bytes())
                print(f"calibration refused: {res.get('error')}", file=sys.stderr)
                sub.undeclare()
                return 1
            res = json.loads(r.ok.payload.to_bytes())
            if args.procedure in ("npose", "tpose"):
                print(f"calibrated: subject heading {res['heading_deg']:.1f} deg, saved to {res['file']}")
                sub.undeclare()
                return 0
            if args.procedure == "functional":
                print(f"N-pose done (heading {res['npose']['heading_deg']:.1f} deg); now "
                      f"{', '.join(res['steps'])} (within {res['timeout_s']:g} s)")
            else:
                print(f"{args.procedure} calibration started for {', '.join(res['isp'])}")
            done.wait(args.max_wait)
            sub.undeclare()
    except zenoh.ZError as e:
        print(f"isptrack calibrate: zenoh: {e}", file=sys.stderr)
        return 69
    if not final:
        print("\nisptrack calibrate: no result (the daemon stopped?)", file=sys.stderr)
        return 1
    print()
    if args.procedure == "functional":
        if not final.get("ok"):
            print(f"functional calibration refused: {final.get('error')}", file=sys.stderr)
            return 1
        conf = ", ".join(f"{k} {v:.2f}" for k, v in final["confidence"].items())
        print(f"calibrated from motion: heading {final['heading_deg']:.1f} deg (corrected by "
              f"{final['heading_correction_deg']:.1f} deg), saved to {final['file']}\nconfidence: {conf}")
        return 0
    for seg, x in final["isp"].items():
        if x["ok"]:
            figures = {k: v for k, v in x.items() if k not in ("ok", "date", "saved")}
            print(f"{seg}: ok {json.dumps(figures)}")
        else:
            print(f"{seg}: refused: {x['error']}")
    return 0 if final.get("ok") else 1
