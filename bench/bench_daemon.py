"""The daemon under load: 15 simulated ISPs at 1 kHz on pseudo-terminals (a separate `isptrack sim`
process), isptrackd at loop rates of 100, 240 and 1000 Hz, one client-mode subscriber in this process.

Prints per case: the daemon's CPU (its loop and zenoh, and its I/O process or thread, % of one core, from
/proc over 8 s), their RSS together, loop jitter p50/p99 and overruns from its health report, and
end-to-end latency from the instant a frame describes (the newest samples in it) to its receipt here,
p50/p99. Targets: 15 ISPs at 1 kHz with
the loop at 240 Hz under half a core; latency p99 under 10 ms at 240 Hz; RSS under 150 MB. A baseline in
the same run: the CPU of the simulator process that writes the bytes.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from isptrack import config
from isptrack.body import SEGMENTS

BIN = Path(sys.executable).parent
TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid):
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / TICK


def rss_mb(pid):
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def case(tmp: Path, loop_hz: float, delay_ms: float, per_key: bool, io_ms: float | None = None,
         reader: str = "auto", seconds: float = 8.0):
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = tmp / f"cfg{loop_hz:.0f}.toml"
    lines = ['subject = "b"', "[loop]", f"rate_hz = {loop_hz}", f"delay_ms = {delay_ms}"]
    if io_ms is not None:
        lines.append(f"io_period_ms = {io_ms}")
    if reader != "auto":                  # the default: left out, so that older releases read the file too
        lines.append(f'io_reader = "{reader}"')
    lines += ["[zenoh]",
             'mode = "router"', f'listen = ["{ep}"]', "[publish]", f"joints = {str(per_key).lower()}",
             f"segments = {str(per_key).lower()}", "[calibration]", "on_start = false"]
    for s in SEGMENTS:
        lines += ["[[isp]]", f'segment = "{s}"', f'port = "{tmp}/ports/{s}"', "baud = 921600"]
    cfg.write_text("\n".join(lines) + "\n")
    env = dict(os.environ, STATE_DIRECTORY=str(tmp))
    d = subprocess.Popen([str(BIN / "isptrackd"), "--config", str(cfg), "--log-level", "WARNING"], env=env,
                         stderr=subprocess.DEVNULL)
    lat = []
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    sess = None
    for _ in range(100):
        try:
            sess = zenoh.open(conf)
            break
        except zenoh.ZError:
            time.sleep(0.1)
    lock = threading.Lock()

    def on(sample):
        now = time.monotonic_ns()
        t = msgpack.unpackb(sample.payload.to_bytes())["t_ns"]
        with lock:
            lat.append((now - t) / 1e6)
    try:
        sub = sess.declare_subscriber("body/b/frame", on)
        time.sleep(3.0)           # settle: ports open, INFO seen, clocks fitted
        with lock:
            lat.clear()
        h = json.loads(list(sess.get("body/b/health", timeout=5))[0].ok.payload.to_bytes())
        pids = [d.pid] + ([h["io"]["process"]] if h.get("io", {}).get("process") else [])   # and the I/O process
        c0, t0 = sum(cpu_s(p) for p in pids), time.monotonic()
        time.sleep(seconds)
        c1, t1 = sum(cpu_s(p) for p in pids), time.monotonic()
        h = json.loads(list(sess.get("body/b/health", timeout=5))[0].ok.payload.to_bytes())
        rss = sum(rss_mb(p) for p in pids)
        sub.undeclare()
    finally:
        if sess is not None:
            sess.close()
        d.send_signal(signal.SIGTERM)
        d.wait(10)
    with lock:
        x = np.array(lat)
    lp = h["loop"]
    return dict(cpu=100 * (c1 - c0) / (t1 - t0), rss=rss, jit50=lp["jitter_us_p50"], jit99=lp["jitter_us_p99"],
                over=lp["overruns"], ticks=lp["ticks"], hz=lp["measured_hz"],
                lat50=np.percentile(x, 50) if len(x) else np.nan, lat99=np.percentile(x, 99) if len(x) else np.nan,
                rate=min(i["rate_hz"] for i in h["isp"]))


def main():
    print(__doc__.strip().splitlines()[0])
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        sim = subprocess.Popen([str(BIN / "isptrack"), "sim", "--dir", str(tmp / "ports"), "--rate", "1000",
                                "--motion", "walk"], stderr=subprocess.DEVNULL)
        while not all((tmp / "ports" / s).exists() for s in SEGMENTS):
            time.sleep(0.05)
        try:
            print(f"{'loop':>6} {'delay':>6} {'io':>5} {'reader':>7} {'per-key':>7} | {'cpu %':>6} {'rss MB':>7} | "
                  f"{'jit p50':>8} {'jit p99':>8} {'overrun':>10} | {'lat p50':>8} {'lat p99':>8} | min ISP rate")
            # reader "auto" is the default (a thread up to 250 Hz, a process above); the other rows are
            # baselines in the same run for it
            for loop_hz, delay, per_key, io, proc in ((100, 10, True, None, "auto"), (240, 10, True, None, "auto"),
                                                      (240, 10, True, None, "process"), (240, 2, False, None, "auto"),
                                                      (240, 2, True, None, "auto"), (1000, 10, True, None, "auto"),
                                                      (1000, 10, True, None, "thread"),
                                                      (1000, 2, False, None, "auto")):
                s0 = cpu_s(sim.pid)
                t0 = time.monotonic()
                r = case(tmp, loop_hz, delay, per_key, io, proc)
                sim_cpu = 100 * (cpu_s(sim.pid) - s0) / (time.monotonic() - t0)
                io_kw = {} if io is None else {"io_period_ms": io}
                io_s = config.LoopConfig(delay_ms=delay, **io_kw).io_period_s
                where = config.LoopConfig(rate_hz=loop_hz, io_reader=proc).io_in_process
                print(f"{loop_hz:6.0f} {delay:5.0f}ms {io_s * 1e3:3.1f}ms {'process' if where else 'thread':>7} "
                      f"{str(per_key):>7} | {r['cpu']:6.1f} {r['rss']:7.1f} | "
                      f"{r['jit50']:6.0f}us {r['jit99']:6.0f}us {r['over']:5d}/{r['ticks']:<5d}| "
                      f"{r['lat50']:6.2f}ms {r['lat99']:6.2f}ms | {r['rate']:.0f} Hz   (simulator {sim_cpu:.0f} %)",
                      flush=True)
        finally:
            sim.send_signal(signal.SIGTERM)
            sim.wait(10)
    print("latency includes loop.delay_ms: a frame describes the instant delay_ms before its tick")


if __name__ == "__main__":
    main()
