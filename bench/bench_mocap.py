"""Real human motion through the simulator: every motion-capture clip of ../shared/data/mocap/ (or --clips)
played by isptrack.sim.bvh after a standing hold, 15 ISPs strapped on at any angle (a uniformly random
rotation each, the lower trunk's too), the subject facing a random direction, ideal sensors and the
simulator's sensor errors, several seeds; tracked offline (isptrack.sim.session.run_body) with each
body-level feature on and off in the same run.

Printed per clip and case, from the instant the heading is known (frames flagged before it): joints RMS
(deg, anatomical frames), the segments' heading RMS (deg), the root's final horizontal position error (cm
and % of the path travelled meanwhile) and its vertical error (cm); and the joints RMS over every frame
after the blend into the clip, flagged ones included.

Usage: python bench/bench_mocap.py [--clips a.bvh,b.bvh] [--seeds N] [--variants ...] [--quick]
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from isptrack.locomotion import LocomotionParams
from isptrack.sim.bvh import BvhMotion
from isptrack.sim.sensors import SensorParams, mounts
from isptrack.sim.session import run_body
from isptrack.tracker import FLAG_HEADING_UNKNOWN

HERE = Path(__file__).resolve().parent
DEFAULT_DATA = HERE.parent.parent / "shared" / "data" / "mocap"
HOLD = 3.0

# name -> (functional, tracker keywords): the refinement with each other feature added alone, all of them
# (the daemon's features as configured by default are "default"), none
_NOLOCK = LocomotionParams(lock_max_m=0.0)
VARIANTS = {
    "all-on": ("online", {}),
    "only-refine": ("online", dict(accel_aid=False, hold_heading=False, locomotion_params=_NOLOCK)),
    "refine+footlock": ("online", dict(accel_aid=False, hold_heading=False)),
    "refine+accel-aid": ("online", dict(hold_heading=False, locomotion_params=_NOLOCK)),
    "refine+heading-hold": ("online", dict(accel_aid=False, locomotion_params=_NOLOCK)),
    "all-off": ("off", dict(accel_aid=False, hold_heading=False, locomotion_params=_NOLOCK)),
}


def path_errors(run, motion, t_from: float = 0.0) -> tuple[float, float, float]:
    """(final horizontal error cm, as % of the true path, final vertical error cm) of the root's travel
    from ``t_from`` s (the instant the heading is known: before it the legs may be turned about their long
    axes and step backwards) to the end."""
    k = run.t >= t_from
    if not k.any():
        return float("nan"), float("nan"), float("nan")
    pe, pt = run.P_est[k, 0], run.P_true[k, 0]
    de, dt = pe[-1] - pe[0], pt[-1] - pt[0]
    length = float(np.linalg.norm(np.diff(pt[:, :2], axis=0), axis=1).sum())
    h = float(np.linalg.norm((de - dt)[:2])) * 100
    pct = 100 * h / 100 / length if length > 0.25 else float("nan")     # no % of a path of a few steps
    return h, pct, abs(float(de[2] - dt[2])) * 100


def case(clip: Path, seed: int, noisy: bool, variant: str) -> dict:
    heading = float(np.random.default_rng(seed).uniform(-180, 180))
    m = BvhMotion(path=str(clip), hold_s=HOLD, heading_deg=heading, seed=seed)
    fn, kw = VARIANTS[variant]
    r = run_body(m, m.end_s + 0.5, mounts=mounts("any", seed), seed=seed, functional=fn,
                 sensors=SensorParams() if noisy else SensorParams.ideal(), tracker_kw=kw)
    t_from = HOLD + m.blend_s
    # frames flagged "heading not yet known" (FLAG_HEADING_UNKNOWN) are scored apart: a consumer is told
    # not to trust their heading; the time until it is known is printed beside
    unknown = (r.flags & FLAG_HEADING_UNKNOWN).any(1)
    t_known = float(r.t[~unknown][0]) if (~unknown).any() else float("inf")
    s = r.summary(max(t_from, t_known)) if np.isfinite(t_known) else {"joint_rms_deg": np.nan,
                                                                        "heading_rms_deg": np.nan}
    s_all = r.summary(t_from)
    h, pct, v = path_errors(r, m, t_known)
    return {"joints": s["joint_rms_deg"], "heading": s["heading_rms_deg"], "all": s_all["joint_rms_deg"],
            "known_s": t_known - HOLD, "path_cm": h, "path_pct": pct, "vert_cm": v}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clips", help="comma-separated BVH files (default: every clip in ../shared/data/mocap)")
    ap.add_argument("--seeds", type=int, default=2)
    ap.add_argument("--variants", default=",".join(VARIANTS))
    ap.add_argument("--sensors", default="ideal,errors")
    ap.add_argument("--quick", action="store_true", help="one seed, the simulator's sensor errors only")
    a = ap.parse_args(argv)
    clips = [Path(c) for c in a.clips.split(",")] if a.clips else sorted(DEFAULT_DATA.glob("*.bvh"))
    if not clips:
        print(f"bench_mocap: no clips at {DEFAULT_DATA}; skipped")
        return 0
    seeds = range(1, 2 if a.quick else a.seeds + 1)
    sensors = ["errors"] if a.quick else a.sensors.split(",")
    variants = a.variants.split(",")
    t0 = time.perf_counter()
    print(f"{'clip':40s} {'sensors':7s} {'variant':18s} {'joints':>7s} {'heading':>8s} {'all':>7s} {'known s':>8s} "
          f"{'path cm':>8s} {'path %':>7s} {'vert cm':>8s}   (mean over seeds; worst joints)")
    print("  joints, heading: RMS deg once the heading is known; all: joints over every frame after the blend; "
          "known s: from the clip's start")
    summary = {}
    for clip in clips:
        for sens in sensors:
            for v in variants:
                rs = [case(clip, sd, sens == "errors", v) for sd in seeds]
                mean = {k: float(np.mean([r[k] for r in rs])) for k in rs[0]}
                worst = max(r["joints"] for r in rs)
                summary[(clip.stem, sens, v)] = mean
                print(f"{clip.stem:40s} {sens:7s} {v:18s} {mean['joints']:7.2f} {mean['heading']:8.1f} "
                      f"{mean['all']:7.2f} {mean['known_s']:8.1f} {mean['path_cm']:8.1f} {mean['path_pct']:7.1f} "
                      f"{mean['vert_cm']:8.1f}   ({worst:.2f})",
                      flush=True)
    print()
    for sens in sensors:
        for v in variants:
            js = [summary[(c.stem, sens, v)]["joints"] for c in clips]
            print(f"{'ALL CLIPS':40s} {sens:7s} {v:18s} mean {np.nanmean(js):6.2f}  worst clip {np.nanmax(js):6.2f}  "
                  f"(heading never known on {int(np.isnan(js).sum())} clips)")
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
