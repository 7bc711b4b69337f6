"""``isptrack decode``: decode a capture of ISP bytes (file or - for stdin)."""

from __future__ import annotations

import json
import sys


def add_arguments(p) -> None:
    p.add_argument("file")
    p.add_argument("--protocol", choices=["binary", "ascii"], default="binary")
    p.add_argument("--lsb", help="ACC,GYR,MAG sensitivities for captures that hold no INFO")


def run(args) -> int:
    from isptrack import protocol

    lsb = None
    if args.lsb:
        try:
            a, g, m = (float(x) for x in args.lsb.split(","))
        except ValueError:
            print("isptrack decode: --lsb wants ACC,GYR,MAG (three numbers)", file=sys.stderr)
            return 2
        lsb = {d: (a, g, m) for d in range(256)}
    dec = protocol.make_decoder(args.protocol, lsb)
    src = sys.stdin.buffer if args.file == "-" else open(args.file, "rb")
    out = sys.stdout
    try:
        while True:
            chunk = src.read(1 << 16)
            if not chunk:
                break
            res = dec.feed(chunk)
            for info in res.infos:
                out.write(json.dumps({"type": "info", **info.__dict__}) + "\n")
            s = res.samples
            for k in range(len(s)):
                out.write(json.dumps({"type": "sample", "dev": int(s.dev[k]), "seq": int(s.seq[k]),
                                      "t_us": int(s.t_us[k]), "acc": s.acc[k].round(6).tolist(),
                                      "gyr": s.gyr[k].round(6).tolist(),
                                      "mag": s.mag[k].round(4).tolist()}) + "\n")
    except BrokenPipeError:
        return 0
    finally:
        if src is not sys.stdin.buffer:
            src.close()
    out.write(json.dumps({"type": "counters", **dec.counters.as_dict()}) + "\n")
    return 0
