"""``isptrack export``: frames to BVH, CSV, OpenSim .sto or C3D."""

from __future__ import annotations

import sys


def add_arguments(p) -> None:
    p.add_argument("input", help="a frames file (isptrackd --frames-out, isptrack record)")
    p.add_argument("--format", choices=["bvh", "csv", "sto", "c3d"], default="bvh")
    p.add_argument("--out", default=None)


def run(args) -> int:
    from service import export

    try:
        frames = export.read_frames(args.input)
    except (OSError, ValueError) as e:
        print(f"isptrack export: {e}", file=sys.stderr)
        return 66
    out = args.out or str(args.input).rsplit(".", 1)[0] + "." + args.format
    try:
        export.WRITERS[args.format](frames, out)
    except RuntimeError as e:          # a writer's missing library
        print(f"isptrack export: {e}", file=sys.stderr)
        return 69
    print(f"{len(frames)} frames -> {out}")
    return 0
