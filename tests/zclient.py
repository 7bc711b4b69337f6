"""Test helper (a separate process): a client-mode zenoh consumer. Subscribes to KEY for SECONDS and
prints one JSON line: the ticks it received (``--frames``: of frames only, the other messages counted).
``--stall`` blocks in its first callback forever (a consumer that stops reading)."""

import argparse
import json
import threading
import time

import msgpack
import zenoh


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("endpoint")
    ap.add_argument("--key", default="body/s1/frame")
    ap.add_argument("--seconds", type=float, default=5)
    ap.add_argument("--stall", action="store_true")
    ap.add_argument("--frames", action="store_true", help="record the ticks of frames only (for body/**)")
    a = ap.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([a.endpoint]))
    ticks = []
    block = threading.Event()

    other = [0]

    def cb(sample):
        if a.stall:
            block.wait()
        if a.frames and not str(sample.key_expr).endswith("/frame"):
            other[0] += 1
            return
        ticks.append(msgpack.unpackb(sample.payload.to_bytes())["tick"])
    with zenoh.open(conf) as s:
        sub = s.declare_subscriber(a.key, cb)
        print("ready", flush=True)
        time.sleep(a.seconds)
        block.set()
        sub.undeclare()
    print(json.dumps({"ticks": ticks, "other": other[0]}), flush=True)


if __name__ == "__main__":
    main()
