"""``isptrack plot``: frames to a picture: joint angles over time, paths of segment ends."""

from __future__ import annotations

import sys

from service.tools import common


def add_arguments(p) -> None:
    p.add_argument("input", help="a frames file (isptrackd --frames-out, isptrack record)")
    p.add_argument("--out", required=True, help="picture file (.png, .svg, .pdf)")
    p.add_argument("--joints", help="comma-separated joints (default knees, hips, elbows)")
    p.add_argument("--ends", help="comma-separated segments whose distal end paths to draw (default hands, feet)")
    p.add_argument("--title", default="")


def run(args) -> int:
    from service import export
    try:
        import matplotlib  # noqa: F401

        from service import plot
    except ImportError:
        print("isptrack plot: needs matplotlib (pip install 'isptrack[plot]')", file=sys.stderr)
        return 69
    try:
        frames = export.read_frames(args.input)
        plot.plot(frames, args.out, common.names(args.joints), common.names(args.ends), args.title)
    except (OSError, ValueError) as e:
        print(f"isptrack plot: {e}", file=sys.stderr)
        return 66 if isinstance(e, OSError) else 2
    print(f"{len(frames)} frames -> {args.out}")
    return 0
