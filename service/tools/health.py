"""``isptrack health``: query the daemon's health."""

from __future__ import annotations

import json
import sys

from service.tools import common


def add_arguments(p) -> None:
    common.add_common(p, timeout=3.0, json_out=True)


def run(args) -> int:
    replies = common.query(args, f"body/{args.subject}/health", "health")
    if replies is None:
        return 69
    ok = [r.ok for r in replies if r.ok is not None]
    if not ok:
        print(f"isptrack health: no daemon answered for subject {args.subject!r}", file=sys.stderr)
        return 3
    h = json.loads(ok[0].payload.to_bytes())
    if args.json:
        print(json.dumps(h, indent=2))
    else:
        lp = h["loop"]
        print(f"{h['subject']}: {h['state']}  (isptrack {h['version']}, up {h['uptime_s']:.0f} s)")
        print(f"loop {lp['measured_hz']:.1f}/{lp['rate_hz']:.0f} Hz  jitter p50 {lp['jitter_us_p50']:.0f} us "
              f"p99 {lp['jitter_us_p99']:.0f} us  overruns {lp['overruns']}"
              + ("  SCHED_FIFO" if lp.get("realtime") else ""))
        if not lp.get("realtime") and lp.get("realtime_reason"):
            print(f"real-time priority: {lp['realtime_reason']}")
        if "delay_ms" in lp:
            print(f"delay {lp['delay_ms']:.1f} ms" + (f" (auto, target {lp['delay_target_ms']:.1f} ms)"
                                                      if lp.get("delay_auto") else " (fixed)"))
        k = lp.get("kernels") or {}
        # as isptrack.kernels.describe, which this tool does not import (it would load numba where it runs)
        if k.get("backend") == "aot":
            print("kernels: compiled ahead of time")
        elif k.get("compiled"):
            print(f"kernels: compiled at run time (numba {k.get('numba')}; {k.get('reason')})")
        else:
            print(f"kernels: numpy ({k.get('reason') or 'unknown'})")
        print(f"calibration: {h['calibration'].get('state')}")
        print(f"{'segment':<12} {'ok':<3} {'rate':>7} {'lost':>6} {'bad':>5} {'drift':>8} {'age':>7} {'arrive':>7}"
              f"  ignoring")
        for x in h["isp"]:
            age = "-" if x["last_sample_age_s"] is None else f"{x['last_sample_age_s']:.3f}"
            unit = "p" if x.get("clock_converged", True) else "?"      # ?: the clock fit is still young
            if x.get("clock_drift_carried"):
                unit = "c"              # carried over from the pack's epoch before its restart
            arrive = "-" if x.get("arrival_ms_p999") is None else f"{x['arrival_ms_p999']:.1f}"   # ms, p99.9
            print(f"{x['segment']:<12} {'yes' if x['valid'] else 'NO':<3} {x['rate_hz']:>7.1f} {x['lost']:>6} "
                  f"{x['corrupt']:>5} {x['clock_drift_ppm']:>7.1f}{unit} {age:>7} {arrive:>7}  "
                  f"{','.join(x['ignoring'])}")
        slow = [x["segment"] for x in h["isp"] if x.get("low_latency") is False]
        if slow:        # their driver refused the low-latency mode: an FTDI adapter then delivers in bursts
            print(f"no low-latency mode on {len(slow)} port(s) ({', '.join(slow)}): deliveries in bursts of the "
                  f"adapter's latency timer (docs/configuration.md, isp low_latency)")
    return 0 if h["state"] == "running" else 1
