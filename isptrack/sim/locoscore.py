"""How well a tracked run of a :class:`isptrack.sim.gait.Locomotion` follows the body through the room:
the figures ``bench/bench_locomotion.py`` prints and the tests hold (docs/body.md)."""

from __future__ import annotations

import dataclasses

import numpy as np

from isptrack.locomotion import centre_of_mass, com_points, foot_points
from isptrack.sim.gait import FEET, Locomotion
from isptrack.sim.session import BodyRun
from isptrack.smoothing import RootSmoother, SmootherParams


def score(run: BodyRun, motion: Locomotion) -> dict:
    """Root path (final horizontal error, % of the path; vertical and horizontal RMS), foot skating (the
    estimated sole centre's largest excursion within a true stance, m), contact agreement per frame,
    floors (learned against true), flights (detected against true), centre of mass (RMS, m, absolute and
    with the root's error taken out)."""
    b = run.body
    err = run.P_est[:, 0] - run.P_true[:, 0]
    path = motion.path_length()
    truth = motion.contacts(run.t)
    out = {"path_m": path,
           "final_horizontal_m": float(np.linalg.norm(err[-1, :2])),
           "final_horizontal_pct": float(100 * np.linalg.norm(err[-1, :2]) / path),
           "vertical_rms_m": float(np.sqrt(np.mean(err[:, 2] ** 2))),
           "horizontal_rms_m": float(np.sqrt(np.mean((err[:, :2] ** 2).sum(-1)))),
           "contact_agreement": float((run.contact == truth).mean())}
    # skating: within each true stance (past its first 50 ms), how far the estimated sole centre wanders
    skate = []
    for f in FEET:
        i = b.index[f]
        heel, toe = foot_points(b.distal[i])
        c = run.P_est[:, i] + run.R_est[:, i] @ (0.5 * (heel + toe))
        for p in motion.placements[f]:
            k = (run.t >= p.t_on + 0.05) & (run.t <= p.t_off)
            if k.sum() > 2:
                d = c[k] - c[k][0]
                skate.append(float(np.linalg.norm(d, axis=1).max()))
    out["skating_max_m"] = max(skate) if skate else 0.0
    out["skating_p95_m"] = float(np.percentile(skate, 95)) if skate else 0.0
    true_floors = sorted({round(p.z, 6) for pl in motion.placements.values() for p in pl})
    learned = sorted(run.tracker.locomotion.state.floors)
    out["floors_true"] = true_floors
    out["floors_learned"] = [round(x, 4) for x in learned]
    out["floor_error_max_m"] = (max(min(abs(t - x) for x in learned) for t in true_floors)
                                if len(learned) == len(true_floors) else float("inf"))
    flight_true = int(np.sum(np.diff(motion.in_flight(run.t).astype(int)) == 1))
    out["flights_true"], out["flights_detected"] = flight_true, run.tracker.locomotion.state.flights
    mass, c_seg = com_points(list(b.segments), b.distal)
    com_t = centre_of_mass(run.R_true, run.P_true, mass, c_seg)
    e = run.com - com_t
    out["com_rms_m"] = float(np.sqrt(np.mean((e**2).sum(-1))))
    out["com_rel_rms_m"] = float(np.sqrt(np.mean(((e - err) ** 2).sum(-1))))
    return out


def smoothed(run: BodyRun, params: SmootherParams | None = None) -> tuple[BodyRun, RootSmoother]:
    """The run as a recording's fixed-lag smoother (:mod:`isptrack.smoothing`) revises it: a copy whose
    positions and centre of mass carry each frame's correction, and the smoother (its counts)."""
    sm = RootSmoother(params)
    corr = np.zeros((len(run.t), 3))
    for k in range(len(run.t)):
        out = sm.push(float(run.t[k]), run.P_est[k, 0], bool(run.contact[k].any()), k)
        if out is not None:
            corr[out[0]] = out[1]
    for k, c in sm.flush():
        corr[k] = c
    return dataclasses.replace(run, P_est=run.P_est + corr[:, None], com=run.com + corr), sm
