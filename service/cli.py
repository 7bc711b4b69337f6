"""``isptrack``: the command-line tools around the daemon.

    isptrack decode FILE|-          decode a capture of a serial line: one JSON object per message
    isptrack list [PORT ...]        the ISPs attached, with their serial numbers (from INFO)
    isptrack sim --dir DIR          simulated ISPs on pseudo-terminals (ports DIR/<segment>)
    isptrack record OUT             the frames published on zenoh, to a file
    isptrack recording ACTION       start, stop or inquire the daemon's own raw recording
    isptrack export IN --format F   frames to BVH, CSV or OpenSim .sto
    isptrack plot IN OUT.png        frames to a picture: joint angles over time, paths of segment ends
    isptrack echo KEYEXPR           every zenoh message under KEYEXPR as a JSON line
    isptrack health                 the daemon's health report; exit 0 only when running and healthy
    isptrack calibrate              N-pose (or functional: N-pose then movement) calibration of the packs'
                                    mounting on the body; per-ISP sensor calibrations
    isptrack body                   the body model a configuration makes (offsets, lengths, heights)
    isptrack watch                  live terminal view of joint angles, rates and validity
    isptrack view                   live view in the browser: the body in 3D, joint angles, health
    isptrack bridge vmc|osc         frames to OSC over UDP: avatars (VMC) or plain OSC

Zenoh tools take ``--mode/--connect/--listen/--config`` like zenoh's own examples.
"""

from __future__ import annotations

import argparse
import json
import sys
import threading
import time

import numpy as np


def _jsonable(obj):
    if isinstance(obj, bytes):
        return obj.hex()
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    return obj


def cmd_decode(args) -> int:
    from isptrack import protocol

    lsb = None
    if args.lsb:
        try:
            a, g, m = (float(x) for x in args.lsb.split(","))
        except ValueError:
            print("isptrack decode: --lsb wants ACC,GYR,MAG (three numbers)", file=sys.stderr)
            return 2
        lsb = {d: (a, g, m) for d in range(256)}
    dec = protocol.make_decoder(args.protocol, lsb)
    src = sys.stdin.buffer if args.file == "-" else open(args.file, "rb")
    out = sys.stdout
    try:
        while True:
            chunk = src.read(1 << 16)
            if not chunk:
                break
            res = dec.feed(chunk)
            for info in res.infos:
                out.write(json.dumps({"type": "info", **info.__dict__}) + "\n")
            s = res.samples
            for k in range(len(s)):
                out.write(json.dumps({"type": "sample", "dev": int(s.dev[k]), "seq": int(s.seq[k]),
                                      "t_us": int(s.t_us[k]), "acc": s.acc[k].round(6).tolist(),
                                      "gyr": s.gyr[k].round(6).tolist(),
                                      "mag": s.mag[k].round(4).tolist()}) + "\n")
    except BrokenPipeError:
        return 0
    finally:
        if src is not sys.stdin.buffer:
            src.close()
    out.write(json.dumps({"type": "counters", **dec.counters.as_dict()}) + "\n")
    return 0


def cmd_list(args) -> int:
    """Open each serial port briefly and report the ISPs on it from their INFO messages."""
    import glob
    import os

    import serial

    from isptrack import protocol

    ports = args.ports or sorted(set(glob.glob("/dev/isp/*") + glob.glob("/dev/ttyUSB*") + glob.glob("/dev/ttyACM*")))
    if not ports:
        print("isptrack list: no serial ports found (give their paths)", file=sys.stderr)
        return 1
    found = []
    for port in ports:
        try:
            ser = serial.serial_for_url(port, baudrate=args.baud, timeout=0.1)
        except (serial.SerialException, OSError, ValueError) as e:
            print(f"{port}: cannot open: {e}", file=sys.stderr)
            continue
        dec = protocol.make_decoder(args.protocol)
        infos = {}
        t_end = time.monotonic() + args.seconds
        try:
            while time.monotonic() < t_end and not infos:
                data = ser.read(4096)
                if data:
                    for info in dec.feed(data).infos:
                        infos[info.dev] = info
        except (serial.SerialException, OSError) as e:
            print(f"{port}: read failed: {e}", file=sys.stderr)
        finally:
            ser.close()
        real = os.path.realpath(port)
        if not infos:
            c = dec.counters
            print(f"{port}: no INFO in {args.seconds:g} s ({c.bytes} bytes, {c.frames} frames)", file=sys.stderr)
        for info in infos.values():
            found.append((port, real, info))
    if args.json:
        print(json.dumps([{"port": p, "device_node": r, **i.__dict__} for p, r, i in found], indent=1))
    else:
        print(f"{'port':<28} {'dev':>3} {'serial':<13} {'fw':<6} {'rate':>6}")
        for p, _, i in found:
            print(f"{p:<28} {i.dev:>3} {i.serial:<13} {i.fw_major}.{i.fw_minor:<4} {i.rate_hz:>6}")
    return 0 if found else 1


def cmd_export(args) -> int:
    from service import export

    try:
        frames = export.read_frames(args.input)
    except (OSError, ValueError) as e:
        print(f"isptrack export: {e}", file=sys.stderr)
        return 66
    out = args.out or str(args.input).rsplit(".", 1)[0] + "." + args.format
    export.WRITERS[args.format](frames, out)
    print(f"{len(frames)} frames -> {out}")
    return 0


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


def _names(v: str | None) -> list[str] | None:
    return [x for x in v.split(",") if x] if v else None


def cmd_plot(args) -> int:
    from service import export
    try:
        import matplotlib  # noqa: F401

        from service import plot
    except ImportError:
        print("isptrack plot: needs matplotlib (pip install 'isptrack[plot]')", file=sys.stderr)
        return 69
    try:
        frames = export.read_frames(args.input)
        plot.plot(frames, args.out, _names(args.joints), _names(args.ends), args.title)
    except (OSError, ValueError) as e:
        print(f"isptrack plot: {e}", file=sys.stderr)
        return 66 if isinstance(e, OSError) else 2
    print(f"{len(frames)} frames -> {args.out}")
    return 0


def cmd_record(args) -> int:

    from isptrack import messages

    n = {"frames": 0}
    done = threading.Event()
    lock = threading.Lock()
    f = open(args.out, "ab")
    raw = _RawWriter(f) if args.raw else None
    if raw is not None:
        # the header: the configuration and calibrations in effect, the daemon's clock
        got = _query(args, f"body/{args.subject}/record?action=header", "record")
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
        rc = _subscribe_until(args, keys, on, done, "record")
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


def cmd_recording(args) -> int:
    """Start, stop or inquire the daemon's own raw recording (on its disk)."""
    replies = _query(args, f"body/{args.subject}/record?action={args.action}", "recording")
    if replies is None:
        return 69
    for r in replies:
        if r.ok is not None:
            out = json.loads(r.ok.payload.to_bytes())
            print(json.dumps(out, indent=1) if args.json else
                  (f"recording to {out.get('file')} ({out.get('records', 0)} records)" if out.get("recording")
                   else f"not recording (last file {out.get('file')})"))
            return 0
        if r.err is not None:
            print(f"isptrack recording: {json.loads(r.err.payload.to_bytes()).get('error')}", file=sys.stderr)
            return 1
    print(f"isptrack recording: no daemon answered body/{args.subject}/record", file=sys.stderr)
    return 69


def cmd_sim(args) -> int:
    from isptrack.body import SEGMENTS
    from service import simpty
    from service.simhub import SimOptions

    segs = list(SEGMENTS) if not args.segments else args.segments.split(",")
    bad = [s for s in segs if s not in SEGMENTS]
    if bad:
        print(f"isptrack sim: unknown segments {bad}", file=sys.stderr)
        return 2
    rates = {}
    for item in (args.rates.split(",") if args.rates else []):
        seg, _, r = item.partition("=")
        rates[seg] = float(r)
    unplug = []
    for item in args.unplug or []:
        seg, at, dur = item.split(":")
        unplug.append((seg, float(at), float(dur)))
    o = SimOptions(motion=args.motion, rate=args.rate, seed=args.seed, hold=args.hold, heading=args.heading,
                   protocol=args.protocol, drift_ppm=args.drift_ppm, noise=not args.ideal, loss=args.loss,
                   corrupt=args.corrupt, burst_ms=args.burst_ms, askew=args.askew)
    return simpty.run(args.dir, o, segs, rates, args.truth, args.truth_hz, args.duration, unplug)


def _session(args):
    import zenoh

    from service.zsession import config_from_args
    return zenoh.open(config_from_args(args))


def _query(args, selector: str, name: str) -> list | None:
    """The replies to one zenoh get (``args.timeout``), or None after printing why zenoh failed."""
    import zenoh

    try:
        with _session(args) as s:
            return list(s.get(selector, timeout=args.timeout))
    except zenoh.ZError as e:
        print(f"isptrack {name}: zenoh: {e}", file=sys.stderr)
        return None


def _decode_payload(sample) -> object:
    from isptrack.messages import unpack

    data = sample.payload.to_bytes()
    enc = str(sample.encoding)
    if "msgpack" in enc:
        return unpack(data)
    if "json" in enc:
        return json.loads(data)
    try:
        return data.decode()
    except UnicodeDecodeError:
        return data.hex()


def cmd_echo(args) -> int:

    done = threading.Event()
    count = {"n": 0}
    lock = threading.Lock()

    def on_sample(sample):
        line = json.dumps({"key": str(sample.key_expr), "kind": str(sample.kind),
                           "payload": _jsonable(_decode_payload(sample))})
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
    return _subscribe_until(args, args.keyexpr, on_sample, done, "echo")


def _subscribe_until(args, keyexpr: str | list[str], callback, done: threading.Event, name: str) -> int:
    """Subscribe ``callback`` to ``keyexpr`` (or several) until ``done`` is set, ``--duration`` passes or
    Ctrl-C."""
    import zenoh

    try:
        with _session(args) as s:
            subs = [s.declare_subscriber(k, callback) for k in ([keyexpr] if isinstance(keyexpr, str) else keyexpr)]
            try:
                done.wait(args.duration or None)
            except KeyboardInterrupt:
                pass
            for sub in subs:
                sub.undeclare()
    except zenoh.ZError as e:
        print(f"isptrack {name}: zenoh: {e}", file=sys.stderr)
        return 69
    return 0


def cmd_health(args) -> int:
    replies = _query(args, f"body/{args.subject}/health", "health")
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
              f"p99 {lp['jitter_us_p99']:.0f} us  overruns {lp['overruns']}")
        k = lp.get("kernels") or {}
        print("kernels: " + (f"compiled (numba {k.get('numba')})" if k.get("compiled") else
                             f"numpy ({k.get('reason') or 'unknown'})"))
        print(f"calibration: {h['calibration'].get('state')}")
        print(f"{'segment':<12} {'ok':<3} {'rate':>7} {'lost':>6} {'bad':>5} {'drift':>8} {'age':>7}  ignoring")
        for x in h["isp"]:
            age = "-" if x["last_sample_age_s"] is None else f"{x['last_sample_age_s']:.3f}"
            unit = "p" if x.get("clock_converged", True) else "?"      # ?: the clock fit is still young
            print(f"{x['segment']:<12} {'yes' if x['valid'] else 'NO':<3} {x['rate_hz']:>7.1f} {x['lost']:>6} "
                  f"{x['corrupt']:>5} {x['clock_drift_ppm']:>7.1f}{unit} {age:>7}  {','.join(x['ignoring'])}")
    return 0 if h["state"] == "running" else 1


def cmd_calibrate(args) -> int:
    import zenoh

    from isptrack.messages import unpack

    sel = f"body/{args.subject}/calibrate?procedure={args.procedure}"
    if args.heading is not None:
        sel += f"&heading_deg={args.heading}"
    if args.isp:
        sel += f"&isp={args.isp}"
    final = {}
    done = threading.Event()

    def on_progress(sample):
        m = unpack(sample.payload.to_bytes())
        if m.get("procedure") != args.procedure:
            return
        if m.get("state") in ("done", "failed"):
            final.update(m)
            done.set()
            return
        parts = [f"{seg} [{'#' * int(20 * x['progress']):<20}] {100 * x['progress']:3.0f} %  {x['hint']}"
                 for seg, x in (m.get("isp") or m.get("joints") or {}).items()]
        sys.stdout.write("\x1b[2K\r" + " | ".join(parts)[:200] if sys.stdout.isatty() else " | ".join(parts) + "\n")
        sys.stdout.flush()
    try:
        with _session(args) as s:
            sub = s.declare_subscriber(f"body/{args.subject}/calibration/progress", on_progress)
            replies = list(s.get(sel, timeout=args.timeout))
            if not replies:
                print(f"isptrack calibrate: no daemon answered for subject {args.subject!r}", file=sys.stderr)
                sub.undeclare()
                return 3
            r = replies[0]
            if r.err is not None:
                res = json.loads(r.err.payload.to_bytes())
                print(f"calibration refused: {res.get('error')}", file=sys.stderr)
                sub.undeclare()
                return 1
            res = json.loads(r.ok.payload.to_bytes())
            if args.procedure in ("npose", "tpose"):
                print(f"calibrated: subject heading {res['heading_deg']:.1f} deg, saved to {res['file']}")
                sub.undeclare()
                return 0
            if args.procedure == "functional":
                print(f"N-pose done (heading {res['npose']['heading_deg']:.1f} deg); now "
                      f"{', '.join(res['steps'])} (within {res['timeout_s']:g} s)")
            else:
                print(f"{args.procedure} calibration started for {', '.join(res['isp'])}")
            done.wait(args.max_wait)
            sub.undeclare()
    except zenoh.ZError as e:
        print(f"isptrack calibrate: zenoh: {e}", file=sys.stderr)
        return 69
    if not final:
        print("\nisptrack calibrate: no result (the daemon stopped?)", file=sys.stderr)
        return 1
    print()
    if args.procedure == "functional":
        if not final.get("ok"):
            print(f"functional calibration refused: {final.get('error')}", file=sys.stderr)
            return 1
        conf = ", ".join(f"{k} {v:.2f}" for k, v in final["confidence"].items())
        print(f"calibrated from motion: heading {final['heading_deg']:.1f} deg (corrected by "
              f"{final['heading_correction_deg']:.1f} deg), saved to {final['file']}\nconfidence: {conf}")
        return 0
    for seg, x in final["isp"].items():
        if x["ok"]:
            figures = {k: v for k, v in x.items() if k not in ("ok", "date", "saved")}
            print(f"{seg}: ok {json.dumps(figures)}")
        else:
            print(f"{seg}: refused: {x['error']}")
    return 0 if final.get("ok") else 1


def cmd_body(args) -> int:
    """The body model of a configuration: every segment's joint, offset, distal end, length and N-pose
    height (docs/body.md)."""
    from isptrack import config as cfgmod
    try:
        cfg = cfgmod.load(args.config or cfgmod.default_path())
    except cfgmod.ConfigError as e:
        print(e, file=sys.stderr)
        return cfgmod.EX_CONFIG
    rows = cfg.body.geometry().describe()
    if args.json:
        print(json.dumps({"height_m": cfg.body.height_m, "dimensions": cfg.body.dimensions, "segments": rows}))
        return 0
    print(f"body height {cfg.body.height_m:.3f} m; measured: "
          f"{', '.join(f'{k} {v:.3f}' for k, v in cfg.body.dimensions.items()) or 'nothing (ratios of height)'}")
    print(f"{'segment':<12} {'joint':<11} {'offset in parent (x, y, z) m':<30} {'length m':>8} {'height m':>9}")
    for r in rows:
        off = "(" + ", ".join(f"{c:+.3f}" for c in r["offset_m"]) + ")"
        print(f"{r['segment']:<12} {r['joint']:<11} {off:<30} {r['length_m']:8.3f} {r['height_m']:9.3f}")
    return 0


def cmd_watch(args) -> int:
    import zenoh

    from isptrack.messages import unpack
    latest = {"frame": None, "status": None, "n": 0}
    cond = threading.Condition()

    def on_frame(sample):
        with cond:
            latest["frame"] = unpack(sample.payload.to_bytes())
            latest["n"] += 1
            cond.notify_all()

    def on_status(sample):
        latest["status"] = unpack(sample.payload.to_bytes())

    shown = 0
    try:
        with _session(args) as s:
            subs = [s.declare_subscriber(f"body/{args.subject}/frame", on_frame),
                    s.declare_subscriber(f"body/{args.subject}/status", on_status)]
            t_last, n_last = time.monotonic(), 0
            try:
                while not args.count or shown < args.count:
                    with cond:
                        cond.wait(1.0)
                        fr = latest["frame"]
                        n = latest["n"]
                    now = time.monotonic()
                    if fr is None or now - t_last < 1.0 / args.refresh:
                        continue
                    rate = (n - n_last) / (now - t_last)
                    t_last, n_last = now, n
                    shown += 1
                    _draw(fr, latest["status"], rate, clear=not args.count)
            except KeyboardInterrupt:
                pass
            for sub in subs:
                sub.undeclare()
    except zenoh.ZError as e:
        print(f"isptrack watch: zenoh: {e}", file=sys.stderr)
        return 69
    return 0


def _draw(fr, status, rate, clear=True):
    lines = [f"subject {fr['subject']}  tick {fr['tick']}  {rate:.0f} frames/s"]
    if status:
        lines.append(f"state {status['state']}  loop {status['loop_hz']:.1f} Hz  overruns {status['overruns']}")
    lines.append(f"{'joint':<11} {'angle':>7}  {'axis (parent frame)':<22} ok")
    for j, name in enumerate(fr["joints"]):
        ax = " ".join(f"{a:+.2f}" for a in fr["axis"][j])
        ok = "yes" if fr["joint_valid"][j] else "NO"
        lim = " LIMIT" if fr["limit"][j] else ""
        lines.append(f"{name:<11} {np.degrees(fr['angle'][j]):7.1f}  {ax:<22} {ok}{lim}")
    if status:
        lines.append(f"{'ISP':<12} {'rate':>7} {'lost':>6} {'bad':>5} {'drift':>8}")
        for x in status["isp"]:
            lines.append(f"{x['segment']:<12} {x['rate_hz']:>7.1f} {x['lost']:>6} {x['corrupt']:>5} "
                         f"{x['drift_ppm']:>7.1f}p{'' if x['valid'] else '  INVALID'}")
    out = ("\x1b[H\x1b[2J" if clear else "") + "\n".join(lines) + "\n"
    sys.stdout.write(out)
    sys.stdout.flush()


def main(argv: list[str] | None = None) -> int:
    from service.systemd import setup_logging
    from service.zsession import add_zenoh_args

    ap = argparse.ArgumentParser(prog="isptrack", description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)

    p = sub.add_parser("decode", help="decode a capture of ISP bytes (file or - for stdin)")
    p.add_argument("file")
    p.add_argument("--protocol", choices=["binary", "ascii"], default="binary")
    p.add_argument("--lsb", help="ACC,GYR,MAG sensitivities for captures that hold no INFO")
    p.set_defaults(fn=cmd_decode)

    p = sub.add_parser("export", help="frames to BVH, CSV or OpenSim .sto")
    p.add_argument("input", help="a frames file (isptrackd --frames-out, isptrack record)")
    p.add_argument("--format", choices=["bvh", "csv", "sto"], default="bvh")
    p.add_argument("--out", default=None)
    p.set_defaults(fn=cmd_export)

    p = sub.add_parser("plot", help="frames to a picture: joint angles over time, paths of segment ends")
    p.add_argument("input", help="a frames file (isptrackd --frames-out, isptrack record)")
    p.add_argument("--out", required=True, help="picture file (.png, .svg, .pdf)")
    p.add_argument("--joints", help="comma-separated joints (default knees, hips, elbows)")
    p.add_argument("--ends", help="comma-separated segments whose distal end paths to draw (default hands, feet)")
    p.add_argument("--title", default="")
    p.set_defaults(fn=cmd_plot)

    p = sub.add_parser("record", help="record the frames published on zenoh to a file")
    p.add_argument("out")
    p.add_argument("--subject", default="s1")
    p.add_argument("--count", type=int, default=0, help="stop after N frames")
    p.add_argument("--duration", type=float, default=0, help="stop after S seconds")
    p.add_argument("--flush-every", type=int, default=50, help="flush after this many frames")
    p.add_argument("--raw", action="store_true", help="also record the raw samples on body/<subject>/raw/* "
                   "(publish.raw on the daemon): the file then replays with isptrackd --replay")
    p.add_argument("--timeout", type=float, default=3.0, help="for the header query (--raw)")
    add_zenoh_args(p)
    p.set_defaults(fn=cmd_record)

    p = sub.add_parser("recording", help="start, stop or inquire the daemon's own raw recording (on its disk)")
    p.add_argument("action", choices=["start", "stop", "status"])
    p.add_argument("--subject", default="s1")
    p.add_argument("--json", action="store_true")
    p.add_argument("--timeout", type=float, default=3.0)
    add_zenoh_args(p)
    p.set_defaults(fn=cmd_recording)

    p = sub.add_parser("list", help="list attached ISPs with their serial numbers (from INFO)")
    p.add_argument("ports", nargs="*", help="ports to probe (default /dev/isp/*, /dev/ttyUSB*, /dev/ttyACM*)")
    p.add_argument("--baud", type=int, default=115200)
    p.add_argument("--protocol", choices=["binary"], default="binary")
    p.add_argument("--seconds", type=float, default=1.5, help="how long to wait for INFO on each port")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=cmd_list)

    p = sub.add_parser("sim", help="simulated ISPs on pseudo-terminals")
    p.add_argument("--dir", required=True, help="where the port links DIR/<segment> are made")
    p.add_argument("--motion", default="walk")
    p.add_argument("--rate", type=float, default=100.0, help="sample rate of every ISP, Hz")
    p.add_argument("--rates", help="per-segment rates, e.g. head=50,hand_r=200")
    p.add_argument("--segments", help="comma-separated subset (default: all 15)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--hold", type=float, default=3.0, help="seconds of still N-pose before moving")
    p.add_argument("--heading", type=float, default=0.0, help="subject heading, deg from north")
    p.add_argument("--protocol", choices=["binary", "ascii"], default="binary")
    p.add_argument("--drift-ppm", type=float, default=None, help="clock drift of every ISP (default random)")
    p.add_argument("--ideal", action="store_true", help="noise-free sensors")
    p.add_argument("--askew", action="store_true", help="every pack askew up to 30 deg, the lower trunk's too "
                   "(its heading must then come from motion: procedure=functional)")
    p.add_argument("--loss", type=float, default=0.0, help="frame loss probability")
    p.add_argument("--corrupt", type=float, default=0.0, help="per-byte corruption probability")
    p.add_argument("--burst-ms", type=float, default=0.0, help="deliver bytes in chunks this far apart")
    p.add_argument("--unplug", action="append", metavar="SEG:AT:DUR", help="unplug SEG at AT s for DUR s")
    p.add_argument("--truth", help="write the ground truth here (msgpack stream)")
    p.add_argument("--truth-hz", type=float, default=100.0)
    p.add_argument("--duration", type=float, default=None)
    p.set_defaults(fn=cmd_sim)

    p = sub.add_parser("echo", help="print every message under KEYEXPR as a JSON line")
    p.add_argument("keyexpr", nargs="?", default="body/**")
    p.add_argument("--count", type=int, default=0, help="stop after N messages")
    p.add_argument("--duration", type=float, default=0, help="stop after S seconds")
    add_zenoh_args(p)
    p.set_defaults(fn=cmd_echo)

    p = sub.add_parser("health", help="query the daemon's health")
    p.add_argument("--subject", default="s1")
    p.add_argument("--json", action="store_true")
    p.add_argument("--timeout", type=float, default=3.0)
    add_zenoh_args(p)
    p.set_defaults(fn=cmd_health)

    p = sub.add_parser("calibrate", help="calibration: N-pose (mounting on the body) or per-ISP sensors")
    p.add_argument("--subject", default="s1")
    p.add_argument("--procedure", default="npose",
                   choices=["npose", "tpose", "functional", "gyro", "magnetometer", "accelerometer"])
    p.add_argument("--isp", default=None, help="segments whose ISPs to calibrate, comma-separated (default all)")
    p.add_argument("--max-wait", type=float, default=180.0, help="give up waiting for a result after this, s")
    p.add_argument("--heading", type=float, default=None, help="subject heading, deg from north (default: "
                   "from the lower-trunk pack)")
    p.add_argument("--timeout", type=float, default=8.0)
    add_zenoh_args(p)
    p.set_defaults(fn=cmd_calibrate)

    p = sub.add_parser("body", help="print the body model a configuration makes: segments, joints, offsets")
    p.add_argument("--config", default=None, help="configuration file (default: the embedded one)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(fn=cmd_body)

    p = sub.add_parser("bridge", help="frames to OSC over UDP: VMC for avatars (vmc) or plain OSC (osc)")
    p.add_argument("kind", choices=["vmc", "osc"])
    p.add_argument("--subject", default="s1")
    p.add_argument("--target", default="127.0.0.1", help="receiver HOST[:PORT] (default port 39539 for vmc, "
                   "9000 for osc)")
    p.add_argument("--rate", type=float, default=60.0, help="bundles per second at most")
    p.add_argument("--height", type=float, default=1.75, help="subject height for the bones' offsets, m")
    p.add_argument("--duration", type=float, default=0, help="stop after S seconds")
    add_zenoh_args(p)
    p.set_defaults(fn=lambda a: __import__("service.bridge", fromlist=["run"]).run(a))

    p = sub.add_parser("view", help="live view in the browser: the body in 3D, joint angles, health",
                       description="Serves one web page (default http://127.0.0.1:8080/). --listen HOST:PORT "
                       "sets the page's address; --listen tcp/... stays a zenoh endpoint.")
    p.add_argument("--max-hz", type=float, default=30.0, help="frames per second to each browser at most")
    add_zenoh_args(p)
    p.set_defaults(fn=lambda a: __import__("service.viewer", fromlist=["run"]).run(a))

    p = sub.add_parser("watch", help="live view of joint angles, rates and validity")
    p.add_argument("--subject", default="s1")
    p.add_argument("--refresh", type=float, default=5.0, help="screen updates per second")
    p.add_argument("--count", type=int, default=0, help="print N views and stop (no screen clearing)")
    add_zenoh_args(p)
    p.set_defaults(fn=cmd_watch)

    args = ap.parse_args(argv)
    setup_logging("WARNING" if args.cmd != "sim" else "INFO")
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
