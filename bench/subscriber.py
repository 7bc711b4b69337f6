"""A consumer in its own process, as users run one: a zenoh client subscribed to a key expression
(``body/**`` by default) for a number of seconds. Prints one JSON line: frames received, frames missing
by tick number (between the first and the last seen), other messages, and the latency of each frame from
the instant it describes (``t_ns``, the daemon's monotonic clock: same host) to its receipt, p50/p99 ms.

    python bench/subscriber.py --connect tcp/127.0.0.1:7447 --seconds 10 [--key 'body/**'] [--slow-ms 0]

``--slow-ms`` makes the callback sleep that long per message: a slow consumer.
"""

from __future__ import annotations

import argparse
import json
import threading
import time

import msgpack
import numpy as np
import zenoh


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--connect", required=True)
    ap.add_argument("--key", default="body/**")
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--settle", type=float, default=0.0, help="s to wait before counting")
    ap.add_argument("--slow-ms", type=float, default=0.0)
    a = ap.parse_args()
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([a.connect]))
    sess = None
    for _ in range(200):
        try:
            sess = zenoh.open(conf)
            break
        except zenoh.ZError:
            time.sleep(0.1)
    lock = threading.Lock()
    ticks, lat, other = [], [], [0]
    counting = threading.Event()
    slow = a.slow_ms / 1e3

    def on(sample):
        now = time.monotonic_ns()
        if not counting.is_set():
            return
        if str(sample.key_expr).endswith("/frame"):
            m = msgpack.unpackb(sample.payload.to_bytes())
            with lock:
                ticks.append(m["tick"])
                lat.append((now - m["t_ns"]) / 1e6)
        else:
            with lock:
                other[0] += 1
        if slow:
            time.sleep(slow)
    sub = sess.declare_subscriber(a.key, on)
    time.sleep(a.settle)
    counting.set()
    time.sleep(a.seconds)
    counting.clear()
    sub.undeclare()
    sess.close()
    with lock:
        t = np.array(sorted(set(ticks)))
        x = np.array(lat)
    span = int(t[-1] - t[0] + 1) if len(t) else 0
    print(json.dumps({"frames": int(len(t)), "span": span, "per_s": len(t) / a.seconds,
                       "missing": span - int(len(t)), "other": other[0],
                      "lat50": float(np.percentile(x, 50)) if len(x) else None,
                      "lat99": float(np.percentile(x, 99)) if len(x) else None,
                      "lat999": float(np.percentile(x, 99.9)) if len(x) else None}), flush=True)


if __name__ == "__main__":
    main()
