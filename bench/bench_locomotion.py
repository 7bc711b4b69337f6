"""The body through the room (isptrack/locomotion.py) against the simulator's truth: a 21 m walk with three
turns, a flight of six stairs, six forward jumps, by a 1.68 m body of its own dimensions; every pack
askew (the lower trunk's too), the subject facing anywhere, realistic sensor errors, 3 seeds. Prints,
per case, mean / worst over the seeds: the root's final horizontal error (% of the path), vertical RMS,
foot skating in stance, contact agreement, floors, flights, the centre of mass. ``--smooth`` adds a row per
case as a recording's fixed-lag smoother (isptrack/smoothing.py, 1 s) revises it. ``--mag-calibrated``
calibrates each pack's magnetometer first, as a user does (a simulated tumble through the product's
ellipsoid fit, applied to the samples as the daemon does). ``--no-accel-aid`` runs without ``body.accel_aid``
(the body's acceleration from the root's path taken out of every accelerometer; on by default). Each case
also prints the joints' and the segments' orientation RMS (deg, after 4 s). ``--lock-cost`` runs each
also without the foot lock (body.foot_lock = false) and prints what the lock does to the legs' joints:
the RMS error against the truth of the hip, knee and ankle rotations (deg, after the 4 s warm-up).
`python bench/bench_locomotion.py [--seeds N] [--ideal] [--mag-calibrated] [--no-accel-aid] [--smooth]
[--lock-cost]`."""

import argparse
import time

import numpy as np

from isptrack.body import Geometry
from isptrack.locomotion import LocomotionParams
from isptrack.sim.gait import Course, ForwardJumps
from isptrack.sim.locoscore import score, smoothed
from isptrack.sim.sensors import SensorParams, mounts
from isptrack.sim.session import run_body

# a body of its own dimensions (tape measurements configured as body.dimensions), not the height ratios
BODY = Geometry.from_dimensions(1.68, {"hip_height": 0.87, "knee_height": 0.47, "shoulder_width": 0.37,
                                       "foot_length": 0.25})
CASES = {
    "walk 21 m, turns": lambda seed, h: Course(hold_s=2.0, heading_deg=h, seed=seed, geometry=BODY),
    "stairs 6 x 0.15 m": lambda seed, h: Course(hold_s=2.0, heading_deg=h, seed=seed, geometry=BODY,
                                                legs=(("straight", 2.0), ("stairs", 6, 0.15, 0.3),
                                                      ("straight", 1.5))),
    "6 forward jumps": lambda seed, h: ForwardJumps(hold_s=2.0, heading_deg=h, seed=seed, geometry=BODY),
}


LEGS = ("thigh_r", "shank_r", "foot_r", "thigh_l", "shank_l", "foot_l")   # the hips', knees', ankles' children


def leg_joint_rms_deg(run) -> float:
    """The legs' six joint rotations (parent to child) against the truth: RMS angle of the difference, deg,
    over both sides and every frame after 4 s."""
    b, k = run.body, run.t > 4.0
    errs = []
    for n in LEGS:
        c = b.index[n]
        p = b.parent_idx[c]
        Re = np.swapaxes(run.R_est[k, p], -1, -2) @ run.R_est[k, c]
        Rt = np.swapaxes(run.R_true[k, p], -1, -2) @ run.R_true[k, c]
        D = np.swapaxes(Re, -1, -2) @ Rt
        errs.append(np.degrees(np.arccos(np.clip((np.trace(D, axis1=-2, axis2=-1) - 1) / 2, -1, 1))))
    return float(np.sqrt(np.mean(np.square(errs))))


def print_row(name: str, rows: list, took: float) -> None:
    def f(k, s=1.0):
        return np.mean([x[k] for x in rows]) * s, max(x[k] for x in rows) * s
    ca = [x["contact_agreement"] * 100 for x in rows]
    fl = f("floor_error_max_m", 100)
    print(f"{name:<20} {'%.2f / %.2f' % f('final_horizontal_pct'):>14} "
          f"{'%.1f / %.1f' % f('vertical_rms_m', 100):>12} "
          f"{'%.2f / %.2f' % f('skating_max_m', 100):>12} {'%.1f / %.1f' % (np.mean(ca), min(ca)):>12} "
          f"{fl[1]:>9.1f} {'%d/%d' % (min(x['flights_detected'] for x in rows), rows[0]['flights_true']):>8} "
          f"{'%.1f / %.1f' % f('com_rel_rms_m', 100):>12}  ({took:.0f} s; path "
          f"{rows[0]['path_m']:.1f} m; COM absolute {f('com_rms_m', 100)[0]:.1f} cm)")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--ideal", action="store_true", help="ideal sensors instead of realistic errors")
    ap.add_argument("--lock-cost", action="store_true", help="also without the foot lock: its effect on the legs")
    ap.add_argument("--smooth", action="store_true", help="also as the fixed-lag smoother revises each run")
    ap.add_argument("--mag-calibrated", action="store_true", help="magnetometers calibrated first, as a user does")
    ap.add_argument("--no-accel-aid", action="store_true", help="with body.accel_aid = false")
    a = ap.parse_args()
    costs = []
    rng = np.random.default_rng(7)
    print(f"{'case':<20} {'final %':>14} {'vert cm':>12} {'skate cm':>12} {'contacts %':>12} "
          f"{'floor cm':>9} {'flights':>8} {'COM cm':>12}  (mean / worst of {a.seeds} seeds)")
    for name, make in CASES.items():
        rows, srows, orient = [], [], []
        t0 = time.perf_counter()
        for seed in range(1, a.seeds + 1):
            m = make(seed, float(rng.uniform(0, 360)))
            sensors = None if a.ideal else SensorParams()
            # askew packs: the scores count every frame from the N-pose on (at any mounting the first seconds'
            # legs are turned until the heading is known; bench_mocap.py scores the path from then)
            r = run_body(m, m.end_s, seed=seed, sensors=sensors, mag_calibrated=a.mag_calibrated,
                         mounts=mounts("askew", seed),
                         tracker_kw={"accel_aid": False} if a.no_accel_aid else None)
            rows.append(score(r, m))
            sm = r.summary(4.0)
            orient.append((sm["joint_rms_deg"], sm["orientation_rms_deg"]))
            if a.smooth:
                srows.append(score(smoothed(r)[0], m))
            if a.lock_cost:
                r0 = run_body(m, m.end_s, seed=seed, sensors=sensors, mag_calibrated=a.mag_calibrated,
                              mounts=mounts("askew", seed),
                              tracker_kw={"locomotion_params": LocomotionParams(lock_max_m=0.0),
                                          **({"accel_aid": False} if a.no_accel_aid else {})})
                costs.append((name, seed, leg_joint_rms_deg(r0), leg_joint_rms_deg(r), score(r0, m)["skating_max_m"],
                              rows[-1]["skating_max_m"]))
        took = time.perf_counter() - t0
        print_row(name, rows, took)
        o = np.array(orient)
        print(f"{'':20} joints {o[:, 0].mean():.2f} deg, segments {o[:, 1].mean():.2f} deg RMS (mean of seeds)")
        if srows:
            print_row("  + smoother", srows, took)
    if costs:
        print(f"\nthe foot lock's effect: {'case':<20} seed | legs' joints RMS deg without -> with | skating cm")
        for name, seed, j0, j1, s0, s1 in costs:
            print(f"{'':23}{name:<20} {seed:4d} | {j0:6.2f} -> {j1:6.2f} ({j1 - j0:+.2f})"
                  f"               | {100 * s0:5.2f} -> {100 * s1:5.2f}")
    print("final %: the root's horizontal error at the end over the path; contacts: frames whose both flags "
          "agree with the truth (worst: the lowest seed); floor: the worst learned floor's error; COM: with "
          "the root's error taken out (absolute: what the root's path adds)")


if __name__ == "__main__":
    main()
