"""Test helper (a separate process): N pseudo-terminals at DIR/<name>, each streaming pre-encoded SAMPLE
frames at RATE Hz for SECONDS once a line arrives on stdin. ``--unplug NAME:AT:DUR`` closes that pty and
removes its link at AT s, and makes a new one at the same path DUR s later, printing
``replugged <monotonic_ns>``. Prints ``ready`` when the links exist and ``done <frames per port>``."""

import argparse
import os
import sys
import time
import tty

import numpy as np

from isptrack import protocol as P


def make(path):
    m, s = os.openpty()
    tty.setraw(s)
    os.set_blocking(m, False)
    tmp = path + ".tmp"
    if os.path.lexists(tmp):
        os.unlink(tmp)
    os.symlink(os.ttyname(s), tmp)
    os.replace(tmp, path)
    return m, s


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dir")
    ap.add_argument("--names", required=True)
    ap.add_argument("--rate", type=float, default=1000)
    ap.add_argument("--seconds", type=float, default=10)
    ap.add_argument("--unplug", default=None)
    ap.add_argument("--swap", default=None, help="NAME:AT: another pack on that port from AT s (new INFO, its "
                                                 "clock 30 s ahead, seq going on)")
    a = ap.parse_args()
    names = a.names.split(",")
    fds = {n: make(os.path.join(a.dir, n)) for n in names}
    info = {n: P.encode_info(P.Info(0, f"T{i:04d}", 1, 0, int(a.rate), *P.REFERENCE_LSB)) for i, n in enumerate(names)}
    print("ready", flush=True)
    sys.stdin.readline()
    unplug = None
    if a.unplug:
        un, at, dur = a.unplug.split(":")
        unplug = (un, float(at), float(dur))
    n_total = int(a.seconds * a.rate)
    counts = np.zeros((n_total, 9), dtype=np.int64)
    counts[:, 2] = 1000
    frames = P.encode_samples(0, np.arange(n_total), np.arange(n_total) * int(1e6 / a.rate), counts)
    swap = None
    if a.swap:
        sn, sat = a.swap.split(":")
        swap = (sn, float(sat), P.encode_samples(0, np.arange(n_total), 30_000_000 + np.arange(n_total)
                                                 * int(1e6 / a.rate), counts))
    sent = {n: 0 for n in names}
    pending = {n: bytearray(info[n]) for n in names}
    state = {n: "up" for n in names}
    t0 = time.monotonic()
    last_info = t0
    while True:
        t = time.monotonic() - t0
        k = min(n_total, int(t * a.rate) + 1)
        if time.monotonic() - last_info >= 1.0:
            last_info = time.monotonic()
            for n in names:
                pending[n] += info[n]
        for n in names:
            if unplug and n == unplug[0]:
                if state[n] == "up" and t >= unplug[1]:
                    m, s = fds[n]
                    os.unlink(os.path.join(a.dir, n))
                    os.close(m)
                    os.close(s)
                    state[n] = "down"
                elif state[n] == "down" and t >= unplug[1] + unplug[2]:
                    fds[n] = make(os.path.join(a.dir, n))
                    state[n] = "replugged"
                    print("replugged", time.monotonic_ns(), flush=True)
                    pending[n] = bytearray(info[n])
                if state[n] == "down":
                    sent[n] = k
                    continue
            src = frames
            if swap and n == swap[0] and t >= swap[1]:
                if state[n] == "up":
                    state[n] = "swapped"
                    info[n] = P.encode_info(P.Info(0, "SWAP", 1, 0, int(a.rate), *P.REFERENCE_LSB))
                    pending[n] += info[n]
                    print("swapped", time.monotonic_ns(), flush=True)
                src = swap[2]
            if k > sent[n]:
                pending[n] += src[31 * sent[n]:31 * k]
                sent[n] = k
            if pending[n]:
                try:
                    w = os.write(fds[n][0], pending[n])
                    del pending[n][:w]
                except BlockingIOError:
                    pass
        if k >= n_total and not any(pending.values()):
            break
        time.sleep(0.002)
    print("done", n_total, flush=True)
    time.sleep(1.0)


if __name__ == "__main__":
    main()
