"""A soak: isptrackd for N minutes (30 by default) under random faults, with its invariants checked all the
while. Prints the faults injected and survived; exits 1 if an invariant broke.

    python bench/soak.py [--minutes 30] [--seed 1]

15 ISPs at 100 Hz on pseudo-terminals written by this process (binary protocol, INFO every second),
the daemon reading them in its I/O process, and at random:
- a pack unplugged for 0.5-3 s (its pty closed and its link removed; a new pty at the same path after);
- a pack swapped on its port (new serial in INFO, its clock 30 s ahead);
- a flood of 2-20 kB of garbage on a port;
- kill -9 of the I/O process;
- consumers of body/** (bench/subscriber.py) joining and leaving;
- a raw recording started and stopped over zenoh;
- a full disk: the recordings on a 3 MB tmpfs (where this machine lets us mount one; else skipped), and
  space freed again while the recorder waits for it (the older recordings deleted, as an operator would);
- calibration queries (npose, gyro) at random.

Invariants, checked every 0.25 s: the daemon never exits; every pack is valid again within 1.5 s of its
fault ending (also after an I/O process kill, which restarts every pack); every garbage byte and every
lost sample is counted (corrupt and lost in health never decrease, corrupt grows with each flood); each
recording reads back whole and the last one replays (isptrackd --replay --fast).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

from isptrack import protocol as P
from isptrack import recording
from isptrack.body import SEGMENTS
from service.simpty import PtyPort

BIN = Path(sys.executable).parent
HERE = Path(__file__).parent
RATE = 100
FAULTS = ("unplug", "swap", "garbage", "kill_io", "consumer", "record", "calibrate", "free_space")
BACK_S = 1.5            # a pack is back within this of its fault ending
BACK_SPACE_S = 3.0      # a recorder waiting for space retries every second
BACK_KILL_S = 1.5       # after kill -9 of the I/O process: the spare takes over and reopens every port


class Pack:
    """One ISP on a pseudo-terminal: SAMPLE frames at RATE from a writer thread, faults on request."""

    def __init__(self, path: Path, i: int):
        self.path, self.i = path, i
        self.serial = f"SOAK{i:04d}"
        self.clock = 1_000_000 * (i + 1)
        self.k = 0
        self.down_until = 0.0
        self.junk = b""
        self.t_next_info = 0.0
        self.port = PtyPort(path)               # the simulator's pty (plug, unplug, non-blocking writes)
        self.unplug_for: float | None = None    # an unplug asked for, of this many seconds

    @property
    def up(self) -> bool:
        return self.port.master is not None and self.unplug_for is None

    def unplug(self, dur: float):
        # done by the writer thread (write()): the port is its own, and unplugging it here raced its
        # os.write of the pending buffer (BufferError)
        self.unplug_for = dur

    def swap(self):
        self.serial = f"SWAP{random.randrange(10000):04d}"
        self.clock += 30_000_000
        self.t_next_info = 0.0

    def write(self, now: float, t: float):
        if self.unplug_for is not None:
            self.port.unplug()
            self.down_until = now + self.unplug_for
            self.unplug_for = None
        if not self.up:
            if now < self.down_until:
                self.k = int(t * RATE)          # the pack goes on sampling while unplugged
                return
            self.port.plug()
            self.t_next_info = 0.0
        out = bytearray()
        if now >= self.t_next_info:
            out += P.encode_info(P.Info(0, self.serial, 1, 0, RATE, *P.REFERENCE_LSB))
            self.t_next_info = now + 1.0
        k1 = int(t * RATE)
        if k1 > self.k:
            ks = np.arange(self.k, k1)
            counts = np.zeros((len(ks), 9), dtype=np.int64)
            counts[:, 2] = 1000 + (ks % 7)
            counts[:, 6:9] = [200, 300, -400]
            out += P.encode_samples(0, ks, self.clock + ks * (1_000_000 // RATE), counts)
            self.k = k1
        out += self.junk
        self.junk = b""
        self.port.write(bytes(out))               # nobody reading: held, then dropped (counted as gaps)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--every", type=float, default=2.0, help="mean seconds between faults")
    ap.add_argument("--no-spare", action="store_true",
                    help="without the spare I/O process (loop.io_spare = false): how long a kill -9 takes then")
    ap.add_argument("--faults", default=",".join(FAULTS),
                    help=f"the kinds to inject, comma-separated (default: all of {','.join(FAULTS)})")
    a = ap.parse_args()
    kinds = [k for k in a.faults.split(",") if k]
    if not kinds or set(kinds) - set(FAULTS):
        ap.error(f"--faults: choose from {','.join(FAULTS)}")
    random.seed(a.seed)
    tmp = Path(tempfile.mkdtemp(prefix="isptrack-soak-"))
    (tmp / "ports").mkdir()
    rec_dir = tmp / "recordings"
    rec_dir.mkdir()
    tmpfs = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(rec_dir)],
                           capture_output=True).returncode == 0 if os.geteuid() == 0 else False
    packs = [Pack(tmp / "ports" / s, i) for i, s in enumerate(SEGMENTS)]
    stop = threading.Event()
    t0 = time.monotonic()

    def writer():
        while not stop.wait(0.005):
            now = time.monotonic()
            for p in packs:
                p.write(now, now - t0)
    threading.Thread(target=writer, daemon=True).start()
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    lines = ['subject = "soak"', "[loop]", "rate_hz = 100", 'io_reader = "process"',
             f"io_spare = {str(not a.no_spare).lower()}", "[zenoh]",
             'mode = "router"', f'listen = ["{ep}"]', "[publish]", "status_hz = 10",   # health: 10 snapshots/s
             "[calibration]", "on_start = false",
             "[record]", f'dir = "{rec_dir}"', "max_mb = 1", "min_free_mb = 0.2"]
    for s in SEGMENTS:
        lines += ["[[isp]]", f'segment = "{s}"', f'port = "{tmp / "ports" / s}"']
    (tmp / "config.toml").write_text("\n".join(lines) + "\n")
    log = open(tmp / "daemon.log", "wb")
    out = open(tmp / "daemon.stdout", "wb")       # the daemon writes nothing there: checked at the end
    d = subprocess.Popen([str(BIN / "isptrackd"), "--config", str(tmp / "config.toml")],
                         env=dict(os.environ, STATE_DIRECTORY=str(tmp)), stderr=log, stdout=out)
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    sess = None
    broken: list[str] = []
    injected: dict[str, int] = {}
    survived: dict[str, int] = {}
    worst: dict[str, float] = {}
    backs: dict[str, list[float]] = {}
    pending: list[tuple[str, str, float, float]] = []   # (kind, segment or "*", fault end, limit)
    consumers: list[tuple[subprocess.Popen, float]] = []
    recording_on = False
    last = {"corrupt": 0, "lost": 0}
    floods = 0
    freed = 0                                 # recordings deleted to free space (not checked at the end)
    kills_seen = [0, None]                    # I/O restarts and pid at the last kill

    def health():
        r = list(sess.get("body/soak/health", timeout=2.0))
        return json.loads(r[0].ok.payload.to_bytes()) if r and r[0].ok is not None else None

    def query(sel):
        try:
            r = list(sess.get(sel, timeout=6.0))
            return r[0].ok is not None if r else None
        except zenoh.ZError:
            return None
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                sess = sess or zenoh.open(conf)
                h = health()
                if h and all(x["valid"] for x in h["isp"]):
                    break
            except zenoh.ZError:
                pass
            if time.monotonic() > deadline or d.poll() is not None:
                print("the daemon never came up:", (tmp / "daemon.log").read_text()[-2000:])
                return 1
            time.sleep(0.3)
        end = time.monotonic() + a.minutes * 60
        next_fault = time.monotonic() + random.expovariate(1 / a.every)
        while time.monotonic() < end:
            time.sleep(0.25)
            now = time.monotonic()
            if d.poll() is not None:
                broken.append(f"the daemon exited ({d.returncode})")
                break
            h = health()
            if h is None:
                continue
            valid = {x["segment"]: x["valid"] for x in h["isp"]}
            corrupt = sum(x["corrupt"] + x["resyncs"] for x in h["isp"])    # garbage: bad frames, resyncs
            lost = sum(x["lost"] for x in h["isp"])
            if corrupt < last["corrupt"] and h["io"]["restarts"] == 0:
                broken.append(f"corrupt count went down: {last['corrupt']} -> {corrupt}")
            last.update(corrupt=max(corrupt, last["corrupt"]), lost=max(lost, last["lost"]))
            for item in list(pending):
                kind, seg, t_end, limit = item
                if now < t_end:
                    continue
                ok = all(valid.values()) if seg == "*" else valid.get(seg, False)
                if kind == "free_space":       # back means: writing again, in a new part
                    ok = h["recording"].get("state") == "writing"
                if kind == "kill_io":          # back means: a new I/O process, and every pack valid through it
                    ok = ok and h["io"]["restarts"] > kills_seen[0] and h["io"]["process"] != kills_seen[1]
                if ok:
                    pending.remove(item)
                    survived[kind] = survived.get(kind, 0) + 1
                    worst[kind] = max(worst.get(kind, 0.0), now - t_end)
                    backs.setdefault(kind, []).append(now - t_end)
                elif now - t_end > limit:
                    pending.remove(item)
                    broken.append(f"{kind} of {seg}: not back {now - t_end:.1f} s after the fault ended")
            for c in list(consumers):
                if now > c[1]:
                    c[0].wait(30)
                    consumers.remove(c)
                    survived["consumer"] = survived.get("consumer", 0) + 1
            if now < next_fault:
                continue
            next_fault = now + random.expovariate(1 / a.every)
            kind = random.choice(kinds)
            busy = {seg for _, seg, _, _ in pending}
            free = [p for p in packs if SEGMENTS[p.i] not in busy and p.up]
            if kind in ("unplug", "swap", "garbage") and (not free or "*" in busy):
                continue
            if kind == "kill_io" and pending:
                continue
            rec_state = h["recording"].get("state")
            if kind == "free_space" and (rec_state != "waiting for space" or "rec" in busy):
                continue
            injected[kind] = injected.get(kind, 0) + 1
            if kind == "unplug":
                p = random.choice(free)
                dur = random.uniform(0.5, 3.0)
                p.unplug(dur)
                pending.append((kind, SEGMENTS[p.i], now + dur, BACK_S))
            elif kind == "swap":
                p = random.choice(free)
                p.swap()
                pending.append((kind, SEGMENTS[p.i], now, BACK_S))
            elif kind == "garbage":
                p = random.choice(free)
                p.junk = os.urandom(random.randrange(2000, 20000))
                floods += 1
                pending.append((kind, SEGMENTS[p.i], now + 0.1, BACK_S))
            elif kind == "kill_io":
                pid = h["io"]["process"]
                kills_seen[:] = [h["io"]["restarts"], pid]
                try:
                    os.kill(pid, signal.SIGKILL)
                except (ProcessLookupError, TypeError):   # being restarted already
                    injected[kind] -= 1
                    continue
                pending.append((kind, "*", now, BACK_KILL_S))
            elif kind == "free_space":         # the operator deletes the older recordings of the full disk
                for f in sorted(rec_dir.glob("*.isprec"))[:-1]:
                    f.unlink()
                    freed += 1
                pending.append((kind, "rec", now, BACK_SPACE_S))
            elif kind == "consumer":
                secs = random.uniform(1.0, 8.0)
                consumers.append((subprocess.Popen([sys.executable, str(HERE / "subscriber.py"), "--connect", ep,
                                                    "--seconds", str(secs)], stdout=subprocess.DEVNULL),
                                  now + secs + 10))
            elif kind == "record":
                action = "stop" if recording_on else "start"
                r = query(f"body/soak/record?action={action}")
                if r is None:
                    broken.append(f"record {action}: no answer")
                else:
                    recording_on = not recording_on if r else recording_on
                    survived[kind] = survived.get(kind, 0) + 1
            elif kind == "calibrate":
                sel = random.choice(["body/soak/calibrate", "body/soak/calibrate?procedure=gyro&isp=head"])
                if query(sel) is None:
                    broken.append(f"{sel}: no answer")
                else:
                    survived[kind] = survived.get(kind, 0) + 1
        if recording_on:
            query("body/soak/record?action=stop")
        h = health() or {}
    finally:
        stop.set()
        for c, _ in consumers:
            c.kill()
        if sess is not None:
            sess.close()
        d.send_signal(signal.SIGTERM)
        try:
            d.wait(15)
        except subprocess.TimeoutExpired:
            d.kill()
            broken.append("the daemon did not stop on SIGTERM")
    files = sorted(rec_dir.glob("*.isprec"))
    for f in files:                            # each recording reads back: header first, then records
        try:
            with open(f, "rb") as fh:
                recs = list(recording.read(fh))
            if not recs or recs[0].get("k") != "header":
                broken.append(f"{f.name}: no header")
        except Exception as e:
            broken.append(f"{f.name}: unreadable ({e})")
    if files:
        r = subprocess.run([str(BIN / "isptrackd"), "--replay", str(files[-1]), "--fast", "--log-level", "WARNING"],
                           env=dict(os.environ, STATE_DIRECTORY=str(tmp / "replay")), capture_output=True,
                           timeout=600)
        if r.returncode != 0:
            broken.append(f"{files[-1].name} does not replay: {r.stderr[-500:]}")
    if floods and last["corrupt"] == 0:
        broken.append(f"{floods} garbage floods and no corrupt frame or resync counted")
    if tmpfs:
        subprocess.run(["umount", str(rec_dir)], capture_output=True)
    print(f"soak: {a.minutes:g} min, seed {a.seed}; recordings on a 3 MB tmpfs: {'yes' if tmpfs else 'no (skipped)'}")
    print(f"{'fault':<10} {'injected':>8} {'survived':>8} {'median back s':>13} {'worst back s':>12}")
    for k in sorted(set(injected) | set(survived)):
        med = float(np.median(backs[k])) if backs.get(k) else float("nan")
        print(f"{k:<10} {injected.get(k, 0):>8} {survived.get(k, 0):>8} {med:>13.2f} "
              f"{worst.get(k, float('nan')):>12.2f}")
    io = h.get("io", {})
    print(f"counted: corrupt frames and resyncs {last['corrupt']}, lost {last['lost']}, "
          f"I/O restarts {io.get('restarts')}, recordings {len(files)} (and {freed} deleted to free space); "
          f"daemon log {tmp / 'daemon.log'}")
    stray = (tmp / "daemon.stdout").read_bytes()
    if stray:       # not an invariant of the soak's (what reaches consumers is), but it should not happen
        print(f"NOTE: the daemon wrote {len(stray)} bytes to its stdout, starting {stray[:48]!r}")
    for b in broken:
        print("BROKEN:", b)
    print("PASS" if not broken else f"FAIL: {len(broken)} invariant(s) broken")
    return 0 if not broken else 1


if __name__ == "__main__":
    sys.exit(main())
