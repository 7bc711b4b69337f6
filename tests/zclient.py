"""Test helper (a separate process): a client-mode zenoh consumer. Subscribes to KEY for SECONDS and
prints one JSON line: the ticks it received. ``--stall`` blocks in its first callback forever (a
consumer that stops reading)."""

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
    a = ap.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([a.endpoint]))
    ticks = []
    block = threading.Event()

    def cb(sample):
        if a.stall:
            block.wait()
        ticks.append(msgpack.unpackb(sample.payload.to_bytes())["tick"])
    with zenoh.open(conf) as s:
        sub = s.declare_subscriber(a.key, cb)
        print("ready", flush=True)
        time.sleep(a.seconds)
        block.set()
        sub.undeclare()
    print(json.dumps({"ticks": ticks}), flush=True)


if __name__ == "__main__":
    main()
