"""What a shorter loop delay costs in accuracy: the frame's orientations predicted forward with the gyro
from each segment's newest sample, against waiting for every sample.

15 ISPs at 1 kHz (the simulator, a body doing daily movements; ideal sensors, so that only the delay's
effect remains) delivered as the daemon receives them: bytes released every 2 ms (a USB latency timer),
read every 4 ms (``loop.io_period_ms``), and 1 % of reads held up by 5-25 ms (the reading thread waiting
on a busy machine: the tail the daemon measured on these machines, p99.9 ~ 25 ms). The loop ticks at
240 Hz and each tick describes the instant ``delay`` before it; every segment is propagated to that
instant from its newest sample (isptrack.tracker). Prints, per delay: the frames whose every segment was
measured up to the instant, the mean and largest extrapolation, and the orientation and joint errors
against the truth at the frame's instant, RMS and p99 (each segment's and joint's constant offset, which
the calibration leaves, taken out), with the same run at a 40 ms delay (everything measured) as the
baseline.

    python bench/bench_latency.py [--motion jump] [--io-ms 8]
"""

from __future__ import annotations

import numpy as np

from isptrack import rotations as rot
from isptrack.body import SEGMENTS, BodyModel
from isptrack.rows import T
from isptrack.sim.motion import make_motion
from isptrack.sim.sensors import BodySim, DeviceParams, EmulatedIsp, SensorParams
from isptrack.tracker import Tracker


def arrivals(t_s: np.ndarray, rng, burst=2e-3, io=4e-3, stall_p=0.01) -> np.ndarray:
    """Host receive time of samples taken at t_s (s): released at the next burst edge, read at the next
    read of the 4 ms cycle, that read held up now and then."""
    rel = (np.floor(t_s / burst) + 1) * burst
    read = (np.floor(rel / io) + 1) * io
    k = np.round(read / io).astype(np.int64)
    cyc = np.unique(k)
    hold = np.where(rng.random(len(cyc)) < stall_p, rng.uniform(5e-3, 25e-3, len(cyc)), 0.0)
    return read + hold[np.searchsorted(cyc, k)] + rng.uniform(0.05e-3, 0.3e-3, len(t_s))


def run(delay_s: float, seconds: float = 20.0, loop_hz: float = 240.0, seed: int = 0, motion: str = "daily",
        io_s: float = 4e-3):
    motion = make_motion(motion, hold_s=2.0)
    mounts = np.repeat(np.eye(3)[None], len(SEGMENTS), axis=0)   # packs aligned: the delay's effect alone
    isps = [EmulatedIsp(motion, s, DeviceParams(dev=i, rate_hz=1000.0), SensorParams.ideal(), seed=seed,
                        mounts=mounts) for i, s in enumerate(SEGMENTS)]
    sim = BodySim(isps)
    body = BodyModel(list(SEGMENTS), motion.geometry)
    tr = Tracker(list(SEGMENTS), "zhu2004_robust", body=body, rate_hz=1000.0, loop_hz=loop_hz, still_s=0.5,
                 functional="off")
    rng = np.random.default_rng(seed + 1)
    held = [np.zeros((0, 10)) for _ in SEGMENTS]
    due = [np.zeros(0) for _ in SEGMENTS]
    last_arr = np.zeros(len(SEGMENTS))
    period = 1.0 / loop_hz
    errs, ahead, complete = [], [], []
    calibrated = False
    for k in range(1, int(seconds * loop_hz)):
        t = k * period
        sim.step(t)
        for i, e in enumerate(isps):
            if e.last_rows is not None and len(e.last_rows):
                held[i] = np.concatenate([held[i], e.last_rows])
                # a read held up holds up every later one: arrivals in order
                arr = np.maximum.accumulate(np.maximum(arrivals(e.last_rows[:, T] * 1e-9, rng, io=io_s), last_arr[i]))
                last_arr[i] = arr[-1]
                due[i] = np.concatenate([due[i], arr])
            go = due[i] <= t
            if go.any():
                tr.push(i, held[i][go])
                held[i], due[i] = held[i][~go], due[i][~go]
        t_inst = t - delay_s
        if t_inst <= 0:
            continue
        res = tr.tick(int(round(t_inst * 1e9)))
        if not calibrated and t_inst >= motion.hold_s - 0.1:
            tr.calibrate(None)
            calibrated = True
        elif calibrated and t_inst > motion.hold_s + 1.0:
            R_true, _ = motion.frames(np.array([t_inst]))
            errs.append(np.swapaxes(res.pose.R_world_seg, -1, -2) @ R_true[0])      # (S, 3, 3)
            a = (t_inst * 1e9 - tr.last_ns) / 1e6
            ahead.append(np.maximum(a, 0.0))
            complete.append(bool((a <= 1.05).all()))    # newest sample within one sample period
    # the calibration leaves each segment a constant offset from the truth: take it out (the nearest
    # rotation to the mean difference), so that what remains is what the delay and the filter do over time
    D = np.array(errs)                                                  # (N, S, 3, 3)
    U, _, Vt = np.linalg.svd(D.mean(0))
    off = U @ Vt
    _, th = rot.axis_angle_from_matrix(D @ np.swapaxes(off, -1, -2)[None])
    e = np.degrees(th)
    Rj = D[:, body.joint_parent] @ np.swapaxes(D[:, body.joint_child], -1, -2)   # relative error per joint
    U, _, Vt = np.linalg.svd(Rj.mean(0))
    _, th = rot.axis_angle_from_matrix(Rj @ np.swapaxes(U @ Vt, -1, -2)[None])
    j = np.degrees(th)
    a = np.array(ahead)
    rms = lambda x: float(np.sqrt(np.mean(x ** 2)))  # noqa: E731
    return dict(complete=np.mean(complete), ahead_mean=a.mean(), ahead_max=a.max(), rms=rms(e),
                p99=float(np.percentile(e, 99)), jrms=rms(j), jp99=float(np.percentile(j, 99)))


def main():
    import argparse
    ap = argparse.ArgumentParser()
    ap.add_argument("--motion", default="daily", help="daily (default), jump, flick, walk, ...")
    ap.add_argument("--io-ms", type=float, default=4.0, help="the reads' cycle, ms (loop.io_period_ms; default 4)")
    a = ap.parse_args()
    print(__doc__.strip().splitlines()[0])
    print(f"motion: {a.motion}, reads every {a.io_ms:g} ms")
    base = run(0.040, motion=a.motion, io_s=a.io_ms / 1e3)
    print(f"{'delay':>6} | {'measured':>8} {'ahead mean':>10} {'max':>6} | {'orient rms':>10} {'p99':>6} | "
          f"{'joint rms':>9} {'p99':>6} | {'vs 40 ms':>8}")
    for d in (0.0, 0.001, 0.002, 0.004, 0.006, 0.010, 0.020, 0.040):
        r = base if d == 0.040 else run(d, motion=a.motion, io_s=a.io_ms / 1e3)
        print(f"{d * 1e3:4.0f}ms | {100 * r['complete']:7.1f}% {r['ahead_mean']:8.2f}ms {r['ahead_max']:5.1f} | "
              f"{r['rms']:8.3f}deg {r['p99']:6.3f} | {r['jrms']:7.3f}deg {r['jp99']:6.3f} | "
              f"{r['jrms'] - base['jrms']:+7.3f}", flush=True)


if __name__ == "__main__":
    main()
