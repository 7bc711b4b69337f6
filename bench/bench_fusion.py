"""The paper's experiments (Figs. 4 and 5) with the simulator, for every fusion method, at 20 and 100 Hz,
and the cost of one tick for 15 segments.

- plane (Fig. 4): the pack moved back and forth on a horizontal plane (0.3 m, 0.5 Hz: up to 3 m/s^2):
  standard deviation of pitch and roll about zero, and of heading.
- table (Fig. 5): a single-axis table swinging the pack in pitch (30 deg, 0.25 Hz, 10 cm from the axis):
  dynamic error (RMS of estimated minus table pitch) and time lag (cross-correlation, sub-sample).
Sensors: the simulator's defaults (ADXL202 / ENV-05F-03 / HMC100x levels, biases, scale and cross-axis
errors, quantisation) with the hard- and soft-iron terms off, since the paper calibrates those first.
Paper: 0.2 deg pitch/roll, 1.5 deg heading, ~1 deg dynamic error, 0.9 s lag.
Target for the default filter: pitch/roll <= 0.2 deg, dynamic error <= 1 deg, lag under one sample period.
"""

from __future__ import annotations

import time

import numpy as np

from isptrack import fusion, kernels
from isptrack import rotations as rot
from isptrack.sim.motion import make_motion
from isptrack.sim.sensors import DeviceParams, EmulatedIsp, SensorParams

I15 = np.repeat(np.eye(3)[None], 15, 0)
PARAMS = SensorParams(mag_hard=0.0, mag_soft=0.0)
DUR = 60.0
SETTLE = 10.0


def record(motion, rate, seed=1):
    m = make_motion(motion, hold_s=2.0, heading_deg=20.0)
    e = EmulatedIsp(m, "upper_trunk", DeviceParams(rate_hz=rate), PARAMS, mounts=I15, seed=seed)
    _, t = e.pending(DUR)
    acc, gyr, mag = e.measure(t)
    return m, t, gyr, acc, mag


def euler(q):
    R = rot.matrix_from_quat(q)
    return rot.euler_from_matrix(np.swapaxes(R, -1, -2))   # eq. (5) of R_sensor_world


def lag_s(est, true, dt):
    """Delay of est behind true by cross-correlation, with parabolic sub-sample refinement."""
    est = est - est.mean()
    true = true - true.mean()
    n = len(est)
    max_lag = int(2.0 / dt)
    lags = np.arange(-max_lag, max_lag + 1)
    c = np.array([np.dot(est[max(0, k):n + min(0, k)], true[max(0, -k):n - max(0, k)]) for k in lags])
    i = int(np.argmax(c))
    if 0 < i < len(c) - 1:
        den = c[i - 1] - 2 * c[i] + c[i + 1]
        off = 0.5 * (c[i - 1] - c[i + 1]) / den if den else 0.0
    else:
        off = 0.0
    return (lags[i] + off) * dt


def experiments():
    rows = []
    for rate in (20.0, 100.0):
        m_p, t_p, *plane = record("plane", rate)
        m_t, t_t, *table = record("table", rate)
        truth_pitch = m_t.pitch(t_t)
        for method in fusion.METHODS:
            q = fusion.estimate(*plane, rate, method)
            a, g, p = euler(q)
            sel = t_p > SETTLE
            heading0 = np.radians(20.0)
            dpsi = np.angle(np.exp(1j * (p[sel] - heading0)))
            pr = (np.degrees(a[sel]).std(), np.degrees(g[sel]).std(), np.degrees(dpsi).std())
            q = fusion.estimate(*table, rate, method)
            # the table pitches about the sensor's x axis: that is eq. (5)'s roll angle gamma
            _, gam, _ = euler(q)
            sel = t_t > SETTLE
            est = np.degrees(gam[sel])
            tru = np.degrees(truth_pitch[sel])
            dyn = np.sqrt(np.mean((est - tru) ** 2))
            lag = lag_s(est, tru, 1.0 / rate)
            rows.append((rate, method, *pr, dyn, lag))
    return rows


def tick_cost():
    rng = np.random.default_rng(0)
    out = {}
    g = rng.normal(0, 0.5, (15, 3))
    a = np.tile([0.0, 0.0, 9.81], (15, 1)) + rng.normal(0, 0.2, (15, 3))
    m = np.tile([0.0, 21.0, -45.0], (15, 1))
    dt = np.full(15, 0.01)
    avail = kernels.ENABLED
    for method in fusion.METHODS:
        for compiled in ((True, False) if avail else (False,)):
            f = fusion.make_filter(method, 15, compiled=compiled)
            for _ in range(3):             # initialise, then compile (or load) the kernels
                f.update(g, a, m, dt)
            n = 2000
            t0 = time.perf_counter()
            for _ in range(n):
                f.update(g, a, m, dt)
            out[(method, "compiled" if compiled else "numpy")] = (time.perf_counter() - t0) / n * 1e6
    # baseline in the same run: one numpy matmul of (15, 6, 6), the cheapest batched step there is
    A = rng.normal(size=(15, 6, 6))
    t0 = time.perf_counter()
    for _ in range(20000):
        A @ A
    out["_matmul"] = (time.perf_counter() - t0) / 20000 * 1e6
    return out


def main():
    print(__doc__.strip().splitlines()[0])
    print(f"{'rate':>5} {'method':<15} | {'pitch std':>9} {'roll std':>9} {'head std':>9} | {'dyn err':>8} "
          f"{'lag':>8}")
    for rate, method, ps, rs, hs, dyn, lag in experiments():
        print(f"{rate:5.0f} {method:<15} | {ps:8.3f}d {rs:8.3f}d {hs:8.3f}d | {dyn:7.3f}d {lag * 1e3:6.1f}ms")
    print("paper (20 Hz): pitch/roll 0.2 deg, heading 1.5 deg; dynamic error ~1 deg, lag 0.9 s")
    cost = tick_cost()
    base = cost.pop("_matmul")
    print("cost of one tick, 15 segments, one sample each (target < 100 us for the paper's filter); the "
          "compiled kernels (isptrack.kernels) beside their numpy reference:")
    for (method, kind), v in cost.items():
        print(f"  {method:<15} {kind:<8} {v:7.1f} us  ({v / base:5.1f}x one (15,6,6) matmul = {base:.2f} us)")


if __name__ == "__main__":
    main()
