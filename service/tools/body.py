"""``isptrack body``: print the body model a configuration makes: segments, joints, offsets."""

from __future__ import annotations

import json
import sys


def add_arguments(p) -> None:
    p.add_argument("--config", default=None, help="configuration file (default: the embedded one)")
    p.add_argument("--json", action="store_true")


def run(args) -> int:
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
