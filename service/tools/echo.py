"""``isptrack echo``: print every message under KEYEXPR as a JSON line."""

from __future__ import annotations

import json
import sys
import threading

from service.tools import common


def add_arguments(p) -> None:
    p.add_argument("keyexpr", nargs="?", default="body/**")
    p.add_argument("--count", type=int, default=0, help="stop after N messages")
    p.add_argument("--duration", type=float, default=0, help="stop after S seconds")
    common.add_common(p, subject=False)


def run(args) -> int:

    done = threading.Event()
    count = {"n": 0}
    lock = threading.Lock()

    def on_sample(sample):
        line = json.dumps({"key": str(sample.key_expr), "kind": str(sample.kind),
                           "payload": common.jsonable(common.decode_payload(sample))})
        with lock:
            if done.is_set():      # --count reached: the session is closing
                return
            try:
                sys.stdout.write(line + "\n")
                sys.stdout.flush()
            except BrokenPipeError:
                done.set()
            count["n"] += 1
            if args.count and count["n"] >= args.count:
                done.set()
    return common.subscribe_until(args, args.keyexpr, on_sample, done, "echo")
