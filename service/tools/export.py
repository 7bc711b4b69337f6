"""``isptrack export``: frames to BVH, CSV, OpenSim .sto or C3D."""

from __future__ import annotations

import sys


def add_arguments(p) -> None:
    p.add_argument("input", help="a frames file (isptrackd --frames-out, isptrack record)")
    p.add_argument("--format", choices=["bvh", "csv", "sto", "c3d"], default="bvh")
    p.add_argument("--out", default=None)
    p.add_argument("--smooth", metavar="S", type=float, nargs="?", const=1.0, default=None,
                   help="revise the root's flights first, as isptrackd --replay --smooth S does (default 1 s; "
                        "docs/recording.md)")


def run(args) -> int:
    from service import export

    try:
        frames = export.read_frames(args.input)
    except (OSError, ValueError) as e:
        print(f"isptrack export: {e}", file=sys.stderr)
        return 66
    if args.smooth is not None:
        from isptrack.smoothing import SmootherParams, lag_problem, smooth_frames

        if lag_problem(args.smooth):
            print(f"isptrack export: --smooth: {lag_problem(args.smooth)}", file=sys.stderr)
            return 64
        try:
            frames = smooth_frames(frames, SmootherParams(lag_s=args.smooth))
        except ValueError as e:
            print(f"isptrack export: {e}", file=sys.stderr)
            return 65
    out = args.out or str(args.input).rsplit(".", 1)[0] + "." + args.format
    try:
        export.WRITERS[args.format](frames, out)
    except RuntimeError as e:          # a writer's missing library
        print(f"isptrack export: {e}", file=sys.stderr)
        return 69
    print(f"{len(frames)} frames -> {out}")
    return 0
