"""A whole body run offline: simulated ISPs into the tracker, tick by tick, with the truth beside it, and
the scores a body-level feature is judged by (joint angles in anatomical frames, segment headings, joint
positions). Pure: simulated time only. Used by the tests and ``bench/bench_body.py``.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field

import numpy as np

from isptrack import calib
from isptrack import rotations as rot
from isptrack.body import SEGMENTS, BodyModel, Geometry, heading_of
from isptrack.rows import MAG
from isptrack.sim.motion import Motion
from isptrack.sim.sensors import BodySim, DeviceParams, Disturbance, EmulatedIsp, SensorParams
from isptrack.sim.sensors import mounts as packs_at
from isptrack.tracker import Tracker


def magnetometer_fits(isps: list, seconds: float = 30.0, rate_hz: float = 100.0, seed: int = 0) -> list:
    """Each pack's magnetometer calibration as a user makes it (``isptrack calibrate --procedure
    magnetometer``: the pack tumbled for ``seconds``): its own hard and soft iron and noise (a copy of its
    error model, so that its run's noise is unchanged) seen through orientations turned smoothly through
    every direction, fitted by :func:`isptrack.calib.fit_magnetometer` at the field's strength."""
    rng = np.random.default_rng(seed + 991)
    t = np.arange(0.0, seconds, 1.0 / rate_hz)
    out = []
    for e in isps:
        model = copy.deepcopy(e.model)
        ph = rng.normal(0, 1, (3, 2))              # a smooth tumble: rotation vector of three sinusoids
        rv = np.stack([np.sin(2 * np.pi * (0.05 + 0.07 * k) * t + ph[k, 0]) * np.pi * (1.0 + 0.5 * ph[k, 1])
                       for k in range(3)], -1)
        R = rot.rotvec_to_matrix(rv)
        n = len(t)
        _, _, mag = model.apply(R, np.zeros((n, 3)), np.zeros((n, 3)))
        out.append(calib.fit_magnetometer(mag, field_ut=float(np.linalg.norm(model.field))))
    return out


@dataclass
class BodyRun:
    """Ticks (N,) s; truth and estimate of every segment: R (N, S, 3, 3), joint positions p (N, S, 3)."""

    t: np.ndarray
    R_true: np.ndarray
    P_true: np.ndarray
    R_est: np.ndarray
    P_est: np.ndarray
    flags: np.ndarray
    tracker: Tracker
    body: BodyModel
    events: list = field(default_factory=list)
    contact: np.ndarray | None = None     # (N, 2) bool, estimated, foot_r and foot_l
    contact_conf: np.ndarray | None = None
    com: np.ndarray | None = None         # (N, 3) estimated centre of mass, m

    def joint_errors_deg(self, t_from: float = 0.0) -> np.ndarray:
        """(n, J) angle of R_pc_est^T R_pc_true for every joint, deg, from ``t_from`` s."""
        k = self.t >= t_from
        b = self.body
        Rt, Re = self.R_true[k], self.R_est[k]
        pc_t = np.swapaxes(Rt[:, b.joint_parent], -1, -2) @ Rt[:, b.joint_child]
        pc_e = np.swapaxes(Re[:, b.joint_parent], -1, -2) @ Re[:, b.joint_child]
        _, th = rot.axis_angle_from_matrix(np.swapaxes(pc_e, -1, -2) @ pc_t)
        return np.degrees(th)

    def heading_errors_deg(self, t_from: float = 0.0) -> np.ndarray:
        """(n, S) heading of R_est R_true^T (the turn about the vertical between estimate and truth), deg."""
        k = self.t >= t_from
        d = heading_of(self.R_est[k] @ np.swapaxes(self.R_true[k], -1, -2))
        return np.degrees((d + np.pi) % (2 * np.pi) - np.pi)

    def orientation_errors_deg(self, t_from: float = 0.0) -> np.ndarray:
        k = self.t >= t_from
        _, th = rot.axis_angle_from_matrix(np.swapaxes(self.R_est[k], -1, -2) @ self.R_true[k])
        return np.degrees(th)

    def position_errors_m(self, t_from: float = 0.0) -> np.ndarray:
        """(n, S) distance between estimated and true joint positions (every segment's proximal joint),
        both taken relative to the pelvis origin, m."""
        k = self.t >= t_from
        e = (self.P_est[k] - self.P_est[k][:, :1]) - (self.P_true[k] - self.P_true[k][:, :1])
        return np.linalg.norm(e, axis=-1)

    def summary(self, t_from: float = 0.0) -> dict:
        rms = lambda x: float(np.sqrt(np.mean(np.square(x))))  # noqa: E731
        return {"joint_rms_deg": rms(self.joint_errors_deg(t_from)),
                "heading_rms_deg": rms(self.heading_errors_deg(t_from)),
                "orientation_rms_deg": rms(self.orientation_errors_deg(t_from)),
                "position_rms_m": rms(self.position_errors_m(t_from))}


def run_body(motion: Motion, duration_s: float, *, sensors: SensorParams | None = None,
             mounts: np.ndarray | None = None, seed: int = 0, rate_hz: float = 100.0, loop_hz: float = 100.0,
             method: str = "zhu2004_robust", geometry: Geometry | None = None, calibrate_at: float | None = None,
             heading_rad: float | None = None, functional: str = "online", gyr_lsb: float | None = None,
             disturbances: tuple[Disturbance, ...] = (), tracker_kw: dict | None = None,
             record_every: int = 1, mag_calibrated: bool = False) -> BodyRun:
    """Simulate ``motion`` for ``duration_s`` s with 15 ISPs (``mounts`` R_seg_sensor, default: every pack
    at a uniformly random rotation, the lower trunk's too: isptrack.sim.sensors.mounts("any")) and track
    it: N-pose calibration at ``calibrate_at`` (default the end of
    the motion's hold), functional calibration as ``functional`` ("online" or "off"). ``geometry`` is the
    tracker's body model (default: the motion's own). ``mag_calibrated``: each pack's magnetometer
    calibrated first, as a user does (:func:`magnetometer_fits`), and the fit applied to its samples as the
    daemon does (mag' = A (mag - offset))."""
    sensors = SensorParams.ideal() if sensors is None else sensors
    mounts = packs_at("any", seed) if mounts is None else mounts
    lsb = DeviceParams().lsb if gyr_lsb is None else (DeviceParams().lsb[0], gyr_lsb, DeviceParams().lsb[2])
    isps = [EmulatedIsp(motion, s, DeviceParams(dev=i, rate_hz=rate_hz, lsb=lsb), sensors, seed=seed,
                        mounts=mounts, disturbances=disturbances) for i, s in enumerate(SEGMENTS)]
    sim = BodySim(isps)
    fits = magnetometer_fits(isps, seed=seed) if mag_calibrated else None
    body = BodyModel(list(SEGMENTS), geometry or motion.geometry)
    kw = dict(rate_hz=rate_hz, loop_hz=loop_hz, still_s=0.5, functional=functional)
    kw.update(tracker_kw or {})
    if gyr_lsb is not None:
        kw.setdefault("gyr_range_rps", 32767 * gyr_lsb)
    tr = Tracker(list(SEGMENTS), method, body=body, **kw)
    cal_t = motion.hold_s - 0.1 if calibrate_at is None else calibrate_at
    period = 1.0 / loop_hz
    n = int(duration_s * loop_hz)
    ts, Re, Pe, fl, ct, cc, cm = [], [], [], [], [], [], []
    events = []
    calibrated = False
    for k in range(1, n):
        t = k * period
        sim.step(t)
        for i, e in enumerate(isps):
            if e.last_rows is not None and len(e.last_rows):
                rows = e.last_rows
                if fits is not None:
                    rows = rows.copy()
                    rows[:, MAG] = (rows[:, MAG] - fits[i].offset_ut) @ fits[i].soft.T
                tr.push(i, rows)
        res = tr.tick(int(round(t * 1e9)))
        if not calibrated and t >= cal_t:
            tr.calibrate(heading_rad)
            calibrated = True
            events.append((t, "npose"))
        elif calibrated and k % record_every == 0:     # from the first tick with the calibration
            ts.append(t)
            Re.append(res.pose.R_world_seg.copy())
            Pe.append(res.pose.p_prox.copy())
            fl.append(res.flags.copy())
            if res.contact is not None:
                ct.append(res.contact)
                cc.append(res.contact_conf)
                cm.append(res.com)
    t = np.array(ts)
    R_true, P_true = motion.frames(t)
    loco = (np.array(ct), np.array(cc), np.array(cm)) if ct else (None, None, None)
    return BodyRun(t, R_true, P_true, np.array(Re), np.array(Pe), np.array(fl), tr, body, events, *loco)
