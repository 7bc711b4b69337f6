"""Functional calibration: each pack's turn about its segment's long axis, and with it the body's heading,
from the motion of the joints (knees, elbows, hips, ankles, the lumbar joint). Pure: rotations in, angles
out.

What the N-pose leaves unknown (../shared/BODY-CALIBRATION.md): with a heading error d at calibration,
every segment frame comes out turned by d about its own long axis (z), R_world_seg_est = R_world_seg
R_z(d); an imperfect N-pose (a foot turned out) adds a segment's own d_i. Joint angles keep their
magnitude and their axes turn by d: flexion leaks into ab/adduction.

Joints that flex fix it. A knee, an elbow, a hip in gait, an ankle, the lumbar joint in a squat flex
about the x axis (right) of their parent segment, so the child's long axis u(t) = R_pc(t) z, seen from
the parent, sweeps the plane normal to that axis. In the estimated frames the normal is n_p = R_z(-d_p) x:
the eigenvector of the smallest eigenvalue of the second moment S_p = mean_t u u^T, and
d_p = atan2(-n_p.y, n_p.x). Seen from the child, the parent's long axis v(t) = R_pc(t)^T z sweeps the
plane normal to the child's axis n_c = R_z(-d_c) x, for a hinge; an elbow that also pronates (a 2-DoF
joint, Laidig et al. 2019) or a hip that rotates smears that plane, and only the parent's side counts.
The eigenvalues say how far to trust it:

- the middle one, lambda_2 (about the variance of the flexion angle, rad^2), is the excitation: a joint
  that did not flex leaves it at 0 and the axis unknown;
- lambda_1 / lambda_2 is the planarity: large when the motion was not about one axis.

Each mean is a 3x3 sufficient statistic updated with one addition per tick (with exponential forgetting
online). The axis sign follows anatomy (the mean of z x u turns the way the joint flexes); the turn
would be ambiguous by 180 deg without it. The body's heading error is the excitation-weighted circular
mean of all usable estimates; segments without a usable estimate of their own (head, hands, feet without
ankle motion) take it, the others their best own. Correcting is R_sensor_seg <- R_sensor_seg R_z(-d_i).

Reference: Seel, Raisch & Schauer, "IMU-based joint angle measurement for gait analysis", Sensors 14
(2014) 6891, fit the hinge constraint from gyroscopes alone; from orientations it becomes an
eigenproblem of 3x3 matrices, which also serves 2-DoF joints from their parent's side.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from isptrack import kernels
from isptrack import rotations as rot

# joint -> (parent segment, child segment, sign of flexion about the parent's +x; 0: either way,
# whether the child's side counts: its long axis is not the axis of a second degree of freedom)
JOINTS: dict[str, tuple[str, str, float, bool]] = {
    "knee_r": ("thigh_r", "shank_r", -1.0, True), "knee_l": ("thigh_l", "shank_l", -1.0, True),
    "elbow_r": ("upper_arm_r", "lower_arm_r", 1.0, False), "elbow_l": ("upper_arm_l", "lower_arm_l", 1.0, False),
    "hip_r": ("lower_trunk", "thigh_r", 1.0, False), "hip_l": ("lower_trunk", "thigh_l", 1.0, False),
    "ankle_r": ("shank_r", "foot_r", 0.0, True), "ankle_l": ("shank_l", "foot_l", 0.0, True),
    "lumbar": ("lower_trunk", "upper_trunk", -1.0, True),
}
HINGES = ("knee_r", "knee_l", "elbow_r", "elbow_l")
# what the subject is asked to do when a joint was not excited
ADVICE = {"knee_r": "walk a few steps or squat", "knee_l": "walk a few steps or squat",
          "elbow_r": "bend the right elbow a few times", "elbow_l": "bend the left elbow a few times",
          "hip_r": "walk a few steps", "hip_l": "walk a few steps", "ankle_r": "walk a few steps",
          "ankle_l": "walk a few steps", "lumbar": "bend forward or squat"}


@dataclass(frozen=True)
class FunctionalParams:
    """Tunables of the functional calibration."""

    tau_s: float = 20.0            # forgetting time of the online statistics, s
    min_excitation: float = 0.01   # lambda_2 a joint needs to count, rad^2 (flexion spread of about 6 deg rms)
    full_excitation: float = 0.05  # excitation at which an estimate's confidence is 1
    max_planarity: float = 0.05    # lambda_1 / lambda_2 above this: the motion was not about one axis
    update_s: float = 1.0          # online: refit this often, s
    own_excitation: float = 0.04   # and only from joints that flexed this much (about 11 deg rms): a small
                                   # flexion turns the axis with any tilt error in phase with it
    own_planarity: float = 0.01    # and only from joints that moved as clean hinges (an elbow that pronates
                                   # and abducts, as real ones do, turns its axis by tens of degrees)
    own_max_deg: float = 45.0      # but never when they differ by more than this: no N-pose is held that far
                                   # off (a foot turned out is 10-30 deg); such a fit caught the wrong axis
    own_deg: float = 8.0           # a segment's own estimate replaces the body's when they differ by more
                                   # (an N-pose held imperfectly: a foot turned out); closer, the body's
                                   # mean of all joints is the better estimate


@dataclass
class AxisFit:
    """One side of one joint: the flexion axis in that segment's estimated frame (unit, anatomical sign),
    the turn d it implies (rad), the excitation lambda_2 (rad^2), the planarity lambda_1 / lambda_2."""

    joint: str
    segment: str
    axis: np.ndarray
    d: float
    excitation: float
    planarity: float
    usable: bool
    reason: str = ""
    signed: bool = True            # the sign came from anatomy (the way the joint flexed); False: either way,
                                   # resolved by :func:`solve` against the signed joints' heading

    @property
    def weight(self) -> float:
        """How far to trust the fit: its excitation, times how planar the motion was (a joint that also
        rotated about another axis, a lumbar spine that bends sideways, turns its axis)."""
        if not self.usable:
            return 0.0
        p = FunctionalParams
        return min(1.0, self.excitation / p.full_excitation) * max(0.0, 1.0 - self.planarity / p.max_planarity)

    def to_dict(self) -> dict:
        return {"joint": self.joint, "segment": self.segment, "axis": self.axis.round(6).tolist(),
                "d_deg": round(float(np.degrees(self.d)), 3), "excitation": round(self.excitation, 5),
                "planarity": round(self.planarity, 5), "usable": self.usable, "reason": self.reason}


@dataclass
class FunctionalResult:
    """Per-segment turns about the long axis d (S,) rad, to undo with R_z(-d), confidences (S,) in [0, 1],
    the body's heading error (rad, the weighted mean of every usable estimate), the fits, and the reasons
    of those that could not be used."""

    segments: list[str]
    d: np.ndarray
    confidence: np.ndarray
    heading_error: float
    fits: list[AxisFit]
    missing: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return any(f.usable for f in self.fits)

    def hinge_missing(self) -> list[str]:
        """Reasons for the hinges (knees, elbows) present that were not excited."""
        return [f.reason for f in self.fits if f.joint in HINGES and not f.usable and f.segment == JOINTS[f.joint][0]]

    def to_dict(self) -> dict:
        return {"d_deg": {s: round(float(np.degrees(x)), 3) for s, x in zip(self.segments, self.d)},
                "confidence": {s: round(float(c), 3) for s, c in zip(self.segments, self.confidence)},
                "heading_error_deg": round(float(np.degrees(self.heading_error)), 3),
                "fits": [f.to_dict() for f in self.fits], "missing": self.missing}


def fit_axis(joint: str, segment: str, S: np.ndarray, m: np.ndarray, sign: float,
             params: FunctionalParams = FunctionalParams()) -> AxisFit:
    """The flexion axis in ``segment``'s frame from the second moment ``S`` (3, 3) of the other segment's
    long axis seen from it and ``m`` (3,), the mean of z x that axis (its sign says which way it turned);
    ``sign`` the anatomical direction of flexion about +x (0: unknown). Where the sign or the joint's mean
    turn does not tell, the axis is returned nearest +x and ``signed`` False: it is right only while the
    heading error is under 90 deg, so :func:`solve` turns it by 180 deg where the signed joints say so."""
    lam, vec = np.linalg.eigh(0.5 * (S + S.T))
    n = vec[:, 0]
    turn = float(np.dot(m, n))
    signed = bool(sign) and abs(turn) > 0.02
    flip = (turn * sign < 0) if signed else (n[0] < 0)
    if flip:
        n = -n
    exc = float(max(lam[1], 0.0))
    plan = float(max(lam[0], 0.0) / max(lam[1], 1e-12))
    usable, reason = True, ""
    if exc < params.min_excitation:
        usable, reason = False, f"{joint} did not flex enough ({ADVICE[joint]})"
    elif plan > params.max_planarity:
        usable, reason = False, f"{joint} did not move about one axis (seen from {segment})"
    return AxisFit(joint, segment, n, float(np.arctan2(-n[1], n[0])), exc, plan, usable, reason, signed)


def _circular_mean(d: np.ndarray, w: np.ndarray, near_deg: float) -> float:
    """Weighted circular mean of angles ``d`` (rad), then again without those more than ``near_deg`` from
    it (segments held differently in the N-pose must not pull the body's heading)."""
    keep = np.ones(len(d), dtype=bool)
    heading = 0.0
    for _ in range(3):
        heading = float(np.arctan2((w * keep * np.sin(d)).sum(), (w * keep * np.cos(d)).sum()))
        near = np.abs((d - heading + np.pi) % (2 * np.pi) - np.pi) <= np.radians(near_deg)
        if not near.any() or (near == keep).all():
            break
        keep = near
    return heading


def resolve_signs(fits: list[AxisFit]) -> list[AxisFit]:
    """The fits whose sign anatomy could not give (ankles; a hip or knee whose mean turn was too small)
    turned by 180 deg where that brings them nearer the heading of the signed, usable ones; without any
    signed one they cannot be used (the heading error may exceed 90 deg)."""
    signed = [f for f in fits if f.signed and f.weight > 0]
    if signed:
        ref = _circular_mean(np.array([f.d for f in signed]), np.array([f.weight for f in signed]), 90.0)
    out = []
    for f in fits:
        if f.signed or not f.usable:
            out.append(f)
        elif not signed:
            out.append(replace(f, usable=False, reason=f"{f.joint}'s axis has no sign until a knee or elbow flexes"))
        elif abs((f.d - ref + np.pi) % (2 * np.pi) - np.pi) > np.pi / 2:
            out.append(replace(f, axis=-f.axis, d=float((f.d + 2 * np.pi) % (2 * np.pi) - np.pi)))   # f.d + pi
        else:
            out.append(f)
    return out


def solve(segments: list[str], fits: list[AxisFit], own_deg: float = 8.0,
          own_excitation: float = 0.04, own_planarity: float = 0.01, own_max_deg: float = 45.0) -> FunctionalResult:
    """Per-segment turns from axis fits. The body's heading error is the weighted circular mean of every
    usable estimate. A segment whose own usable estimates (their weighted mean) differ from it by more
    than ``own_deg`` takes its own (only estimates of joints excited by ``own_excitation`` and as planar as
    ``own_planarity`` count for that, and never beyond ``own_max_deg``),
    every other segment the body's. Confidence: the largest weight among
    the estimates used, min(1, excitation / full_excitation)."""
    fits = resolve_signs(fits)
    S = len(segments)
    idx = {s: i for i, s in enumerate(segments)}
    cs = np.zeros((S, 2))
    conf = np.zeros(S)
    used = [f for f in fits if f.weight > 0]
    for f in used:
        if f.excitation < own_excitation or f.planarity > own_planarity:
            continue
        i = idx[f.segment]
        cs[i] += f.weight * np.array([np.cos(f.d), np.sin(f.d)])
        conf[i] = max(conf[i], f.weight)
    w_best = float(conf.max()) if S else 0.0
    heading = 0.0
    if used:
        # the body's heading error: a weighted circular mean, then again without the estimates more than
        # own_deg from it (segments held differently in the N-pose must not pull the body's heading)
        heading = _circular_mean(np.array([f.d for f in used]), np.array([f.weight for f in used]), own_deg)
    d_own = np.arctan2(cs[:, 1], cs[:, 0])
    apart = np.abs((d_own - heading + np.pi) % (2 * np.pi) - np.pi)
    use_own = (conf > 0) & (apart > np.radians(own_deg)) & (apart <= np.radians(own_max_deg))
    d = np.where(use_own, d_own, heading)
    conf = np.where(use_own, conf, w_best)
    missing = sorted({f.reason for f in fits if not f.usable})
    return FunctionalResult(list(segments), d, conf, heading, fits, missing)


_Z = np.array([0.0, 0.0, 1.0])


class AxisStats:
    """Online statistics of the joints of :data:`JOINTS` present in ``segments``: per joint and side, the
    (forgetting) second moment of the other segment's long axis and the mean of z x it, in the frames of
    a fixed base calibration. ``add`` once a tick, ``solve`` whenever wanted."""

    def __init__(self, segments: list[str], params: FunctionalParams = FunctionalParams(),
                 compiled: bool | None = None):
        self.params = params
        self.segments = list(segments)
        idx = {s: i for i, s in enumerate(segments)}
        self.joints = [j for j, (p, c, _, _) in JOINTS.items() if p in idx and c in idx]
        self.parent = np.array([idx[JOINTS[j][0]] for j in self.joints], dtype=np.int64)
        self.child = np.array([idx[JOINTS[j][1]] for j in self.joints], dtype=np.int64)
        self.compiled = kernels.use(compiled)     # add_sensor in one call (kernels.axis_add)
        self.reset()

    def reset(self) -> None:
        n = len(self.joints)
        self.S = np.zeros((2, n, 3, 3))      # [parent side, child side]
        self.m = np.zeros((2, n, 3))
        self.wj = np.zeros(n)                # each joint's own weight (instants with both segments valid)
        self.weight = 0.0
        self.seconds = 0.0

    def _moments(self, Rpc: np.ndarray):
        u = Rpc[..., :, 2]                   # the child's long axis in the parent's frame
        v = Rpc[..., 2, :]                   # the parent's long axis in the child's frame
        uv = np.stack([u, v])
        return uv[..., :, None] * uv[..., None, :], np.cross(_Z, uv)

    def add(self, R_world_seg: np.ndarray, dt: float, valid: np.ndarray | None = None) -> None:
        """One instant of segment orientations (S, 3, 3) in the base calibration's frames, ``dt`` s since
        the last; a joint with an invalid segment adds nothing that instant."""
        if not self.joints:
            return
        lam = np.exp(-dt / self.params.tau_s)
        Rpc = np.swapaxes(R_world_seg[self.parent], -1, -2) @ R_world_seg[self.child]
        uu, zu = self._moments(Rpc)
        w = dt if valid is None else dt * (valid[self.parent] & valid[self.child]).astype(float)
        w = np.broadcast_to(w, (len(self.joints),))
        self.S *= lam
        self.S += uu * w[:, None, None]
        self.m *= lam
        self.m += zu * w[:, None]
        self.wj *= lam
        self.wj += w
        self.weight = self.weight * lam + dt
        self.seconds += dt

    def add_sensor(self, R_ws: np.ndarray, R_sensor_seg: np.ndarray, dt: float, valid: np.ndarray) -> None:
        """:meth:`add` of the packs' orientations R_ws (S, 3, 3) turned into their segments' by R_sensor_seg
        (S, 3, 3), valid (S,) bool. Compiled: one call (kernels.axis_add); else ``add(R_ws @ R_sensor_seg)``,
        its reference."""
        if not self.compiled:
            self.add(R_ws @ R_sensor_seg, dt, valid)
            return
        if not self.joints:
            return
        a = kernels.arg
        lam = float(np.exp(-dt / self.params.tau_s))
        kernels.axis_add(a(R_ws), a(R_sensor_seg), self.parent, self.child, a(valid, np.bool_), float(dt), lam,
                         self.S, self.m, self.wj)
        self.weight = self.weight * lam + dt
        self.seconds += dt

    def add_batch(self, R_world_seg: np.ndarray, dt: float) -> None:
        """Many instants (N, S, 3, 3), ``dt`` apart, without forgetting among them (offline)."""
        if not self.joints:
            return
        Rpc = np.swapaxes(R_world_seg[:, self.parent], -1, -2) @ R_world_seg[:, self.child]
        uu, zu = self._moments(Rpc)
        self.S += uu.sum(axis=1) * dt
        self.m += zu.sum(axis=1) * dt
        n = len(R_world_seg)
        self.wj += n * dt
        self.weight += n * dt
        self.seconds += n * dt

    def fits(self) -> list[AxisFit]:
        out = []
        wj = self.wj
        for k, j in enumerate(self.joints):
            if wj[k] <= 0:
                continue
            p, c, sign, child_side = JOINTS[j]
            out.append(fit_axis(j, p, self.S[0, k] / wj[k], self.m[0, k] / wj[k], sign, self.params))
            if child_side:
                out.append(fit_axis(j, c, self.S[1, k] / wj[k], self.m[1, k] / wj[k], -sign, self.params))
        return out

    def solve(self) -> FunctionalResult:
        return solve(self.segments, self.fits(), self.params.own_deg, self.params.own_excitation,
                     self.params.own_planarity, self.params.own_max_deg)


def corrected(R_sensor_seg: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Mounting rotations with each segment's turn about its long axis undone: R_sensor_seg R_z(-d)."""
    return R_sensor_seg @ rot.rot_z(-np.asarray(d, dtype=float))
