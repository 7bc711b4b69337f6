"""Body-level accuracy the way packs are worn: every pack at a uniformly random rotation on its segment (the
lower trunk's too: isptrack.sim.sensors.mounts("any")), the subject facing a random direction, the whole
pipeline (simulated samples -> fusion -> N-pose -> calibration from motion -> body model) at 100 Hz,
scored against the simulator's truth in anatomical frames (isptrack/sim/session.py). Each row: the mean
and worst over seeds, and the N-pose alone (the previous release's calibration) in the same run as the
baseline.

Usage: python bench/bench_body.py [--seeds N]
"""

from __future__ import annotations

import argparse

import numpy as np

from isptrack.body import SEGMENTS, Geometry
from isptrack.sim.motion import make_motion
from isptrack.sim.sensors import Disturbance, SensorParams
from isptrack.sim.session import run_body

DIMS = dict(hip_height=0.84, knee_height=0.45, ankle_height=0.07, shoulder_height=1.33, shoulder_width=0.36,
            elbow_span=0.94, wrist_span=1.38, arm_span=1.62, hip_width=0.30, foot_length=0.24, neck=0.04)


def body_case(motion, seed, noisy, functional="online", dims=False, dur=12.0, t_from=6.0, true_heading=False):
    h = float(np.random.default_rng(seed).uniform(-180, 180))
    geom = Geometry.from_dimensions(1.62, DIMS) if dims else None
    mot = make_motion(motion, hold_s=2.0, heading_deg=h, seed=seed, **({"geometry": geom} if geom else {}))
    r = run_body(mot, dur, seed=seed, sensors=SensorParams() if noisy else None, functional=functional,
                 geometry=Geometry.from_dimensions(1.62, DIMS) if dims else None,
                 heading_rad=np.radians(h) if true_heading else None)
    return r.summary(t_from)


def recovery_case(seed):
    """A +-1000 deg/s gyro on the right hand, two flicks peaking at 1700 deg/s (1 s): the time from the
    end of the flicks until the hand is within 2 deg and stays there, s (inf: never)."""
    lsb = np.radians(1000.0) / 32767
    out = []
    for recover in (True, False):
        mot = make_motion("flick", hold_s=2.0, heading_deg=30.0, seed=seed, start_s=3.0, flicks=2)
        kw = {} if recover else dict(gyr_range_rps=1e9, recover_deg=180.0)
        r = run_body(mot, 14.0, seed=seed, sensors=SensorParams(), functional="off", heading_rad=np.radians(30.0),
                     gyr_lsb=lsb, tracker_kw=kw)
        e = r.orientation_errors_deg()[:, SEGMENTS.index("hand_r")]
        end = 6.0
        bad = r.t[(r.t >= end) & (e > 2.0)]
        out.append(0.0 if not len(bad) else (np.inf if bad.max() > r.t[-1] - 0.5 else bad.max() - end))
    return out


def magnet_case(seed):
    """An 18 uT magnet at the right thigh for 6 s of walking: RMS of hip_r and knee_r, deg."""
    out = []
    for hold in (True, False):
        h = float(np.random.default_rng(seed).uniform(-180, 180))
        mot = make_motion("walk", hold_s=2.0, heading_deg=h, seed=seed)
        r = run_body(mot, 16.0, seed=seed, sensors=SensorParams(), tracker_kw=dict(hold_heading=hold),
                     disturbances=(Disturbance("thigh_r", 8.0, 14.0, (15.0, 10.0, -5.0)),))
        je = dict(zip(r.body.joints, np.sqrt((r.joint_errors_deg(8.0) ** 2).mean(0))))
        out.append(max(je["hip_r"], je["knee_r"]))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=4)
    a = ap.parse_args(argv)
    seeds = range(1, a.seeds + 1)
    print(__doc__.strip().splitlines()[0])
    print(f"{a.seeds} seeds; 10 s of movement after a 2 s N-pose, scored from 4 s into the movement\n")
    print(f"{'case':<58}{'target':>8}{'mean':>8}{'worst':>8}{'N-pose alone':>14}")

    def row(label, target, vals, base):
        vals, base = np.array(vals), np.array(base)
        print(f"{label:<58}{target:>8}{vals.mean():8.2f}{vals.max():8.2f}{base.mean():14.2f}", flush=True)

    for motion in ("daily", "walk"):
        on = [body_case(motion, s, False) for s in seeds]
        off = [body_case(motion, s, False, "off") for s in seeds]
        row(f"ideal, {motion}: joint-angle RMS, deg", "<= 0.5", [x["joint_rms_deg"] for x in on],
            [x["joint_rms_deg"] for x in off])
        row(f"ideal, {motion}: segment heading RMS, deg", "<= 1", [x["heading_rms_deg"] for x in on],
            [x["heading_rms_deg"] for x in off])
    on = [body_case("daily", s, False, dims=True) for s in seeds]
    off = [body_case("daily", s, False, "off", dims=True) for s in seeds]
    row("ideal, daily, own dimensions configured: joint positions, cm", "<= 1",
        [100 * x["position_rms_m"] for x in on], [100 * x["position_rms_m"] for x in off])
    for motion, dur, t_from in (("walk", 14.0, 8.0), ("wave", 14.0, 8.0), ("jump", 14.0, 8.0),
                                ("functional", 16.0, 10.0), ("daily", 14.0, 8.0)):
        on = [body_case(motion, s, True, dur=dur, t_from=t_from) for s in seeds]
        off = [body_case(motion, s, True, "off", dur=dur, t_from=t_from) for s in seeds]
        row(f"sensor errors, {motion}: joint-angle RMS, deg", "<= 2", [x["joint_rms_deg"] for x in on],
            [x["joint_rms_deg"] for x in off])
        row(f"sensor errors, {motion}: joint positions, cm", "<= 2", [100 * x["position_rms_m"] for x in on],
            [100 * x["position_rms_m"] for x in off])
        if motion in ("wave", "jump"):      # what the fusion alone allows: the true heading given to the N-pose
            tru = [body_case(motion, s, True, "off", dur=dur, t_from=t_from, true_heading=True) for s in seeds]
            floor = [x["joint_rms_deg"] for x in tru]
            row(f"  {motion}, the true heading given instead (the fusion's floor)", "", floor, floor)
    rec = np.array([recovery_case(s) for s in seeds])
    print(f"{'recovery after 1 s of gyro saturation, s (without: never)':<58}{'<= 2':>8}{rec[:, 0].mean():8.2f}"
          f"{rec[:, 0].max():8.2f}{'inf' if np.isinf(rec[:, 1]).all() else f'{rec[:, 1].mean():.2f}':>14}")
    mag = np.array([magnet_case(s) for s in seeds])
    print(f"{'magnet at the thigh: hip_r / knee_r RMS, deg (without hold)':<58}{'<= 3':>8}{mag[:, 0].mean():8.2f}"
          f"{mag[:, 0].max():8.2f}{mag[:, 1].mean():14.2f}")


if __name__ == "__main__":
    main()
