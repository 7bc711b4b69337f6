"""``isptrack record``: record the frames published on zenoh to a file."""

from __future__ import annotations

import sys
import threading

from service.tools import common


def add_arguments(p) -> None:
    p.add_argument("out")
    p.add_argument("--count", type=int, default=0, help="stop after N frames")
    p.add_argument("--duration", type=float, default=0, help="stop after S seconds")
    p.add_argument("--flush-every", type=int, default=50, help="flush after this many frames")
    p.add_argument("--raw", action="store_true", help="also record the raw samples on body/<subject>/raw/* "
                   "(publish.raw on the daemon): the file then replays with isptrackd --replay")
    common.add_common(p, timeout=3.0)


class _RawWriter:
    """Raw sample records from ``raw/**`` into a raw recording, in receive-time order.

    Segments arrive in separate batches, so records are held for ``window_ns`` and written oldest first:
    replay (``isptrackd --replay``) feeds records in file order."""

    def __init__(self, f, window_ns: int = 500_000_000):
        self.f = f
        self.window = window_ns
        self.heap: list = []
        self.n = 0
        self.samples = 0
        self.newest = 0

    def add(self, records: list[dict]) -> None:
        import heapq

        import msgpack
        for r in records:
            self.n += 1
            self.samples += len(r.get("t_us", ()))
            self.newest = max(self.newest, r["rx"])
            heapq.heappush(self.heap, (r["rx"], self.n, msgpack.packb(r, use_bin_type=True)))
        self.flush(self.newest - self.window)

    def flush(self, until_ns: float = float("inf")) -> None:
        import heapq
        while self.heap and self.heap[0][0] <= until_ns:
            self.f.write(heapq.heappop(self.heap)[2])


def run(args) -> int:

    from isptrack import messages

    n = {"frames": 0}
    done = threading.Event()
    lock = threading.Lock()
    f = open(args.out, "ab")
    raw = _RawWriter(f) if args.raw else None
    if raw is not None:
        # the header: the configuration and calibrations in effect, the daemon's clock
        got = common.query(args, f"body/{args.subject}/record?action=header", "record")
        if got is None:
            return 69
        replies = [r.ok for r in got if r.ok is not None]
        if not replies:
            print(f"isptrack record: no daemon answered body/{args.subject}/record (is it running? does "
                  "its access control let you record?)", file=sys.stderr)
            return 69
        f.write(replies[0].payload.to_bytes())

    def on(sample):
        with lock:
            if done.is_set():
                return
            if "/raw/" in str(sample.key_expr):
                raw.add(messages.unpack(sample.payload.to_bytes())["records"])
                return
            f.write(sample.payload.to_bytes())
            n["frames"] += 1
            if n["frames"] % max(1, int(args.flush_every)) == 0:
                f.flush()
            if args.count and n["frames"] >= args.count:
                done.set()
    keys = [f"body/{args.subject}/frame"] + ([f"body/{args.subject}/raw/*"] if raw is not None else [])
    try:
        rc = common.subscribe_until(args, keys, on, done, "record")
    finally:
        with lock:
            done.set()
            if raw is not None:
                raw.flush()
            f.close()
    if rc:
        return rc
    extra = f", {raw.samples} raw samples" if raw is not None else ""
    if raw is not None and raw.n == 0:
        print(f"isptrack record: no raw samples arrived on body/{args.subject}/raw/* (is [publish] raw = true "
              "in the daemon's configuration?)", file=sys.stderr)
    print(f"{n['frames']} frames{extra} -> {args.out}")
    return 0
