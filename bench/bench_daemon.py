"""The daemon under load: 15 simulated ISPs at 1 kHz on pseudo-terminals (a separate `isptrack sim`
process), isptrackd at loop rates of 100 and 240 Hz, consumers subscribed to `body/**` in their own processes
(bench/subscriber.py), as users run them.

Prints per case: the daemon's CPU (its loop and zenoh, and its I/O process or thread, % of one core, from
/proc over 8 s; io: the I/O process's share of it, where the reader is one), their RSS and PSS together, loop
jitter p50/p99, overruns and skipped ticks from its health report, the share of frames the worst consumer
received (counted by tick number), end-to-end latency from the instant a frame describes to its receipt,
p50/p99, and the hypervisor's steal time. Targets (#20): at 240 Hz, 0 skipped ticks, jitter p99 < 1 ms, >=
99.9 % of frames to each of 1 and 10 `body/**` consumers, latency p99 < 10 ms, CPU < 35 % (compiled), RSS <
150 MB. ``--base DIR`` runs the same cases on the release checked out at DIR first: the same-run baseline.
``--kernels aot,jit,numpy`` runs them with each way of running the kernels (isptrack.kernels), in that order,
in the same run; ``--realtime 0,10`` with the loop's thread at normal and at SCHED_FIFO priority 10
(``loop.realtime_priority``; 10 by default, as the shipped config.toml and the unit run it; a case whose
daemon was refused it is marked "(normal)"); ``--perkey-hz 0,120`` with the per-key messages every tick and at
most 120 Hz (``publish.perkey_hz``); ``--delay-max 4,0`` with the automatic delay capped at each
(``loop.delay_max_ms``: beyond it the gyro predicts).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

from isptrack import config
from isptrack.body import SEGMENTS

BIN = Path(sys.executable).parent
TICK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid):
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / TICK


def thread_cpu_s(pids) -> dict:
    """CPU seconds by thread name over these processes (zenoh's threads together as "zenoh"; the I/O
    process's main thread is "isptrack-io")."""
    out: dict[str, float] = {}
    for pid in pids:
        for t in os.listdir(f"/proc/{pid}/task"):
            try:
                st = open(f"/proc/{pid}/task/{t}/stat").read()
            except OSError:
                continue
            name = st[st.index("(") + 1:st.rindex(")")]
            if name.split("-")[0] in ("tx", "rx", "net", "acc", "app") or name.startswith("zenoh"):
                name = "zenoh"
            f = st.rsplit(")", 1)[1].split()
            out[name] = out.get(name, 0.0) + (int(f[11]) + int(f[12])) / TICK
    return out


def rss_mb(pid):
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def pss_mb(pid):
    """The proportional set size: shared pages (the interpreter, numpy, zenoh's library, which the daemon and
    its I/O process both map) counted once between the processes that share them, where RSS counts them in
    each."""
    try:
        for line in open(f"/proc/{pid}/smaps_rollup"):
            if line.startswith("Pss:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def cpu_times():
    """The machine's /proc/stat CPU counters (user nice system idle iowait irq softirq steal), in ticks."""
    return [int(x) for x in open("/proc/stat").readline().split()[1:9]]


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def daemon_cmd(base: Path | None):
    """isptrackd of this tree, or of the release checked out at ``base`` (the same-run baseline)."""
    if base is None:
        return [str(BIN / "isptrackd")], None
    return [sys.executable, "-c", "from service.daemon import main; main()"], str(base)


PROFILE: Path | None = None     # --profile DIR


def case(tmp: Path, loop_hz: float, delay_ms, per_key: bool, reader: str = "auto", subs: int = 1,
         key: str = "body/**", seconds: float = 8.0, base: Path | None = None, slow_ms: float = 0.0,
         nice: int = 0, kenv: dict | None = None, rt: int = 0, perkey_hz: float | None = None,
         delay_max: float | None = None):
    ep = f"tcp/127.0.0.1:{free_port()}"
    cfg = tmp / f"cfg{loop_hz:.0f}.toml"
    lines = ['subject = "b"', "[loop]", f"rate_hz = {loop_hz}"]
    if delay_ms != "auto" or base is None:   # older releases have no "auto": their default instead
        lines.append(f'delay_ms = "{delay_ms}"' if isinstance(delay_ms, str) else f"delay_ms = {delay_ms}")
    if reader != "auto":                  # the default: left out, so that older releases read the file too
        lines.append(f'io_reader = "{reader}"')
    if rt:
        lines.append(f"realtime_priority = {rt}")
    if delay_max is not None:
        lines.append(f"delay_max_ms = {delay_max}")
    lines += ["[zenoh]",
             'mode = "router"', f'listen = ["{ep}"]', "[publish]", f"joints = {str(per_key).lower()}",
             f"segments = {str(per_key).lower()}"]
    if perkey_hz is not None:
        lines.append(f"perkey_hz = {perkey_hz}")
    lines += ["[calibration]", "on_start = false"]
    for s in SEGMENTS:
        lines += ["[[isp]]", f'segment = "{s}"', f'port = "{tmp}/ports/{s}"', "baud = 921600"]
    cfg.write_text("\n".join(lines) + "\n")
    env = dict(os.environ, STATE_DIRECTORY=str(tmp), **(kenv or {}))
    cmd, cwd = daemon_cmd(base)
    if cwd:
        env["PYTHONPATH"] = cwd
    pre = ["nice", "-n", str(nice)] if nice else []      # as the unit's Nice= (deploy/isptrackd.service)
    d = subprocess.Popen(pre + cmd + ["--config", str(cfg), "--log-level", "WARNING"], env=env, cwd=cwd,
                         stderr=open(os.environ.get("BENCH_STDERR", os.devnull), "a"))
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([ep]))
    sess = None
    for _ in range(600):           # a first start compiles the kernels: up to some 15 s
        try:
            sess = zenoh.open(conf)
            break
        except zenoh.ZError:
            time.sleep(0.1)
    if sess is None:
        d.kill()
        raise SystemExit(f"the daemon never listened on {ep}")
    procs = []
    try:
        for _ in range(300):       # up: it answers health
            try:
                if list(sess.get("body/b/health", timeout=1)):
                    break
            except zenoh.ZError:
                pass
            time.sleep(0.1)
        # the consumers, each its own process subscribed to `key`, counting for `seconds` after settling
        settle = 3.0              # ports open, INFO seen, clocks fitted
        procs = [subprocess.Popen([sys.executable, str(Path(__file__).parent / "subscriber.py"), "--connect", ep,
                                   "--key", key, "--seconds", str(seconds), "--settle", str(settle),
                                   "--slow-ms", str(slow_ms if k == 0 else 0.0)],
                                  stdout=subprocess.PIPE, text=True) for k in range(subs)]
        time.sleep(settle)
        h = json.loads(list(sess.get("body/b/health", timeout=5))[0].ok.payload.to_bytes())
        pids = [d.pid] + ([h["io"]["process"]] if h.get("io", {}).get("process") else [])   # and the I/O process
        c0, t0, m0 = [cpu_s(p) for p in pids], time.monotonic(), cpu_times()
        th0 = thread_cpu_s(pids)
        s0 = h["loop"]["skipped"]
        spies = []
        if PROFILE:   # py-spy on the daemon and its I/O process over the measured span (raw stacks)
            PROFILE.mkdir(parents=True, exist_ok=True)
            for p, name in zip(pids, ("daemon", "io")):
                spies.append(subprocess.Popen(
                    [str(BIN / "py-spy"), "record", "-p", str(p), "-d", str(int(seconds)), "-r", "997", "-f", "raw",
                     "--nonblocking", "-o", str(PROFILE / f"{name}-{loop_hz:.0f}-{int(time.time())}.raw")],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        time.sleep(seconds)
        for s in spies:
            s.wait(30)
        c1, t1, m1 = [cpu_s(p) for p in pids], time.monotonic(), cpu_times()
        th1 = thread_cpu_s(pids)
        h = json.loads(list(sess.get("body/b/health", timeout=5))[0].ok.payload.to_bytes())
        rss, pss = sum(rss_mb(p) for p in pids), sum(pss_mb(p) for p in pids)
        spare = h.get("io", {}).get("spare")      # the waiting spare I/O process: the service's memory too
        unit = pss + (pss_mb(spare) if spare else 0.0)
        dm = [b - a for a, b in zip(m0, m1)]
        steal = 100 * dm[7] / max(1, sum(dm))
        res = [json.loads(p.communicate(timeout=60)[0].strip().splitlines()[-1]) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        if sess is not None:
            sess.close()
        d.send_signal(signal.SIGTERM)
        d.wait(10)
    lp = h["loop"]
    got = [r["frames"] / max(r["span"], 1) for r in res]
    fast = res[1:] if slow_ms else res
    threads = {k: 100 * (v - th0.get(k, 0.0)) / (t1 - t0) for k, v in th1.items()}
    return dict(cpu=100 * (sum(c1) - sum(c0)) / (t1 - t0), rss=rss, pss=pss, unit=unit, steal=steal, threads=threads,
                io=100 * (c1[1] - c0[1]) / (t1 - t0) if len(pids) > 1 else None,
                jit50=lp["jitter_us_p50"], jit99=lp["jitter_us_p99"],
                work50=lp["work_us_p50"], work99=lp["work_us_p99"],
                over=lp["overruns"], ticks=lp["ticks"], skipped=lp["skipped"] - s0, hz=lp["measured_hz"],
                got_min=min(got[1:] if slow_ms else got), fps=min(r["per_s"] for r in fast),
                got_slow=got[0] if slow_ms else None,
                lat50=float(np.median([r["lat50"] for r in fast])), lat99=max(r["lat99"] for r in fast),
                delay=h["loop"].get("delay_ms"), rate=min(i["rate_hz"] for i in h["isp"]),
                refused=bool(rt) and h["loop"].get("realtime") is False)


CASES = [  # loop Hz, delay ms, per-key messages, reader, subscribers, key, slow ms, label
    (100, "auto", True, "auto", 1, "body/**", 0, "default rate"),
    (240, "auto", True, "auto", 1, "body/b/frame", 0, "frame key only"),
    (240, "auto", True, "auto", 1, "body/**", 0, "body/**"),
    (240, 10, True, "auto", 1, "body/**", 0, "body/** 10 ms"),
    (240, "auto", True, "process", 1, "body/**", 0, "process reader"),
    (240, "auto", True, "thread", 1, "body/**", 0, "thread reader"),
    (240, "auto", False, "auto", 1, "body/**", 0, "frames only"),
    (240, "auto", True, "auto", 10, "body/**", 0, "10 consumers"),
    (240, "auto", True, "auto", 2, "body/**", 20, "one slow (20 ms)"),
]


def main():
    import argparse
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--base", type=Path, help="a checkout of the previous release: the same cases on it first")
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--only", help="run only the cases whose label contains this")
    ap.add_argument("--nice", type=int, default=0, help="run the daemon at this niceness (-10: the unit's)")
    ap.add_argument("--realtime", default="10",
                    help="comma-separated loop.realtime_priority values: the cases with each (this tree; 0: off)")
    ap.add_argument("--perkey-hz", default=None,
                    help="comma-separated publish.perkey_hz values: the cases with each (this tree; 0: every tick)")
    ap.add_argument("--delay-max", default=None,
                    help="comma-separated loop.delay_max_ms values: the cases with each (this tree)")
    ap.add_argument("--kernels", default="default",
                    help="comma-separated: the cases with each of aot, jit, numpy (default: what loads)")
    ap.add_argument("--threads", action="store_true",
                    help="under each case, its CPU by thread (the daemon's threads carry their names: "
                         "isptrackd is the loop; zenoh's threads summed)")
    ap.add_argument("--profile", type=Path, default=None,
                    help="py-spy (if installed in the venv) records the daemon and its I/O process over each "
                         "case's measured span: raw stacks into this directory (it costs CPU: not for figures)")
    a = ap.parse_args()
    global PROFILE
    PROFILE = a.profile
    kenvs = {"default": {}, "aot": {"ISPTRACK_AOT": "1"}, "jit": {"ISPTRACK_AOT": "0"}, "numpy": {"ISPTRACK_JIT": "0"}}
    print(__doc__.strip().splitlines()[0])
    cases = [c for c in CASES if a.only is None or a.only in c[-1]]
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        sim = subprocess.Popen([str(BIN / "isptrack"), "sim", "--dir", str(tmp / "ports"), "--rate", "1000",
                                "--motion", "walk"], stderr=subprocess.DEVNULL)
        while not all((tmp / "ports" / s).exists() for s in SEGMENTS):
            time.sleep(0.05)
        try:
            print(f"{'tree':>12} {'case':<17} {'loop':>5} {'delay':>6} {'reader':>7} {'subs':>4} | "
                  f"{'cpu %':>6} {'io %':>5} {'rss MB':>7} {'pss MB':>7} {'all MB':>7} | {'jit p50':>8} {'jit p99':>8} "
                  f"{'work p50':>8} {'p99':>7} "
                  f"{'overrun':>10} "
                  f"{'skip':>4} | {'frames':>7} {'per s':>6} "
                  f"{'slow':>6} | {'lat p50':>8} {'lat p99':>8} | {'steal':>5}")
            trees = [("base", a.base, {})] if a.base else []
            trees = [(*t, int(a.realtime.split(",")[0]), None) for t in trees]   # the first --realtime
            trees = [(*t, None) for t in trees]
            for dm in (a.delay_max.split(",") if a.delay_max else [None]):
                for ph in (a.perkey_hz.split(",") if a.perkey_hz else [None]):
                    for rt in a.realtime.split(","):
                        trees += [(("this" if k == "default" else k) + (f" rt{rt}" if int(rt) else "")
                                   + (f" pk{ph}" if ph is not None else "") + (f" dm{dm}" if dm is not None else ""),
                                   None, kenvs[k], int(rt), None if ph is None else float(ph),
                                   None if dm is None else float(dm)) for k in a.kernels.split(",")]
            for tree in trees:
                for loop_hz, delay, per_key, reader, subs, key, slow, label in cases:
                    r = case(tmp, loop_hz, delay, per_key, reader, subs, key, a.seconds, tree[1], slow, a.nice,
                             tree[2], tree[3], tree[4], tree[5])
                    where = config.LoopConfig(rate_hz=loop_hz, io_reader=reader).io_in_process
                    slow_s = f"{100 * r['got_slow']:5.1f}%" if r["got_slow"] is not None else "     -"
                    shown = delay if r["delay"] is None else r["delay"]
                    io_s = f"{r['io']:5.1f}" if r["io"] is not None else "    -"
                    print(f"{tree[0]:>12} {label:<17} {loop_hz:5.0f} {str(shown):>6} "
                          f"{'process' if where else 'thread':>7} {subs:4d} | {r['cpu']:6.1f} {io_s} {r['rss']:7.1f} "
                          f"{r['pss']:7.1f} {r['unit']:7.1f} | "
                          f"{r['jit50']:6.0f}us {r['jit99']:6.0f}us {r['work50']:6.0f}us {r['work99']:5.0f}us "
                          f"{r['over']:5d}/{r['ticks']:<5d}"
                          f"{r['skipped']:4d} | {100 * r['got_min']:6.2f}% {r['fps']:6.1f} {slow_s} | "
                          f"{r['lat50']:6.2f}ms {r['lat99']:6.2f}ms | {r['steal']:4.1f}%"
                          + (" (normal: SCHED_FIFO refused)" if r["refused"] else ""), flush=True)
                    if a.threads:
                        print(" " * 14 + "threads, % of a core: " + ", ".join(
                            f"{k} {v:.1f}" for k, v in sorted(r["threads"].items(), key=lambda kv: -kv[1])
                            if v >= 0.05), flush=True)
        finally:
            sim.send_signal(signal.SIGTERM)
            sim.wait(10)
    print("frames: the share of ticks the worst consumer received (by tick number; skipped ticks have no number),")
    print("per s: the frames it received per second (the loop's rate less its skipped ticks); lat: from the instant a")
    print("frame describes to its receipt, so it includes the loop's delay; pss: the daemon's and its I/O process's")
    print("proportional set size (shared pages counted once); all: the same with the waiting spare I/O process")
    print("(loop.io_spare): every process of the service; steal: the share of this machine's CPU time its")
    print("hypervisor gave other guests meanwhile (/proc/stat), which no priority inside the machine gets back")


if __name__ == "__main__":
    main()
