"""``isptrack sim``: simulated ISPs on pseudo-terminals."""

from __future__ import annotations

import sys


def add_arguments(p) -> None:
    p.add_argument("--dir", required=True, help="where the port links DIR/<segment> are made")
    p.add_argument("--motion", default="walk")
    p.add_argument("--bvh", metavar="FILE", help="play this motion-capture clip (BVH: CMU, Bandai Namco, Mixamo "
                   "or isptrack's own skeleton) after the hold, instead of --motion (docs/simulator.md)")
    p.add_argument("--mount", choices=["any", "askew", "aligned"], help="how the packs sit on their segments: any "
                   "(a uniformly random rotation, as packs are strapped on), askew (10-30 deg), aligned "
                   "(default: 10-40 deg, the lower trunk's only tilted)")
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


def run(args) -> int:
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
                   corrupt=args.corrupt, burst_ms=args.burst_ms, askew=args.askew,
                   mount=args.mount or "", bvh=args.bvh or "")
    try:
        o.make_motion()
    except (OSError, ValueError) as e:
        print(f"isptrack sim: {e}", file=sys.stderr)
        return 2
    return simpty.run(args.dir, o, segs, rates, args.truth, args.truth_hz, args.duration, unplug)
