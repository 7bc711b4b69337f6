"""The paper's arm experiment (section V, eq. 13): position error of the end of the lower arm.

Trunk fixed facing a wall; ISPs on the upper trunk, right upper arm and right lower arm (paper geometry:
shoulder 13 cm right of and 19 cm above the trunk pack, upper arm 31.5 cm, lower arm 30.5 cm); the end of
the lower arm traces a horizontal and then a vertical line on the wall (+-15 cm, 0.25 Hz). Simulated
sensors at the defaults (noise, biases, scale and cross-axis errors, quantisation; hard/soft iron off, as
the paper calibrates it), packs mounted askew and corrected by N-pose calibration during the first hold.
The whole pipeline (isptrack.tracker: fusion, calibration, forward kinematics) runs at 100 Hz.
Paper: under 1 cm. Target: under 5 mm RMS. Also prints the cost of forward kinematics for 15 segments.
"""

from __future__ import annotations

import time

import numpy as np

from isptrack.body import SEGMENTS, BodyModel
from isptrack.sim.motion import ArmWall
from isptrack.sim.sensors import BodySim, DeviceParams, EmulatedIsp, SensorParams
from isptrack.tracker import Tracker

SEGS = ["upper_trunk", "upper_arm_r", "lower_arm_r"]


def run(line: str, method: str, rate=100.0, dur=40.0, hold=4.0, seed=5):
    g = ArmWall.paper_geometry()
    motion = ArmWall(g, line=line, hold_s=hold)
    params = SensorParams(mag_hard=0.0, mag_soft=0.0)
    isps = [EmulatedIsp(motion, s, DeviceParams(rate_hz=rate, dev=i), params, seed=seed) for i, s in enumerate(SEGS)]
    sim = BodySim(isps)
    body = BodyModel(SEGS, g)
    tr = Tracker(SEGS, method, rate_hz=rate, body=body, still_s=1.0, loop_hz=rate, reference="upper_trunk")
    errs, ts = [], []
    calibrated = False
    period = 1.0 / rate
    for k in range(1, int(dur * rate)):
        t = k * period
        out = sim.step(t)
        for i, e in enumerate(isps):
            rows = e.last_rows
            if rows is not None and len(rows):
                tr.push(i, rows)
        res = tr.tick(int(round(t * 1e9)))
        if not calibrated and t > 0.5 * hold - 0.2:   # ArmWall leaves the N-pose at hold / 2
            tr.calibrate(heading_rad=0.0)
            calibrated = True
        if t > hold + 4.0:
            end = res.pose.p_dist[2] - res.pose.p_prox[0]
            R, P = motion.frames(np.array([t]))
            true_end = motion.target(np.array([t]))[0] - P[0, SEGMENTS.index("upper_trunk")]
            errs.append(np.linalg.norm(end - true_end))
            ts.append(t)
        del out
    e = np.array(errs) * 1000
    return np.sqrt(np.mean(e**2)), np.percentile(e, 95), e.max()


def fk_cost():
    m = BodyModel()
    R = np.repeat(np.eye(3)[None], 15, 0)
    n = 3000
    t0 = time.perf_counter()
    for _ in range(n):
        m.positions(R)
    pos = (time.perf_counter() - t0) / n * 1e6
    t0 = time.perf_counter()
    for _ in range(n):
        m.pose(R)
    pose = (time.perf_counter() - t0) / n * 1e6
    return pos, pose


def main():
    print(__doc__.strip().splitlines()[0])
    seeds = tuple(range(1, 11))
    print(f"RMS error of the lower arm's end over {len(seeds)} noise realisations (seeds), mm")
    print(f"{'line':<11} {'method':<15} {'mean RMS':>9} {'worst RMS':>10} {'worst p95':>10} {'worst max':>10}")
    for method in ("zhu2004_robust", "zhu2004_bias", "zhu2004"):
        for line in ("horizontal", "vertical"):
            r = np.array([run(line, method, seed=sd) for sd in (seeds if method == "zhu2004_robust" else seeds[:2])])
            print(f"{line:<11} {method:<15} {r[:, 0].mean():9.2f} {r[:, 0].max():10.2f} {r[:, 1].max():10.2f} "
                  f"{r[:, 2].max():10.2f}")
    print("paper: under 10 mm; target: under 5 mm RMS")
    pos, pose = fk_cost()
    print(f"forward kinematics, 15 segments: {pos:.1f} us per tick (target < 50 us); "
          f"with joint angles and limits: {pose:.1f} us")


if __name__ == "__main__":
    main()
