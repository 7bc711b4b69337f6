"""Motions through the room with the feet on the floor: walks with turns, stairs, forward jumps, and their
truth (foot contacts, floor heights, flight phases, the root's path).

A :class:`Locomotion` is given by where its feet are put (:class:`Placement`: each foot's stance on the
floor, from touch-down to lift-off) and by the pelvis's path; the legs follow by inverse kinematics (hip,
knee and ankle in the plane of the foot's heading), so that a foot in stance is exactly still, flat on its
floor. Between placements a foot swings along a smooth arc (position, velocity and acceleration
continuous: zero rates at touch-down and lift-off). The upper body swings its arms with the gait.

Every path is a C2 function of time (uniform cubic B-splines, smootherstep ramps, ballistic arcs that meet
the ground phase with matching velocity), so the simulated accelerometers see no impulses; derivatives
come from :func:`isptrack.sim.motion.derivatives` as for every motion.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from isptrack import rotations as rot
from isptrack.body import PARENT, SEGMENTS
from isptrack.sim.motion import MOTIONS, Motion, ramp, ramp_integral

G = 9.80665
S = len(SEGMENTS)
_IDX = {s: i for i, s in enumerate(SEGMENTS)}
FEET = ("foot_r", "foot_l")
_UPPER = [s for s in SEGMENTS if PARENT[s] is not None and not s.startswith(("thigh", "shank", "foot"))]


@dataclass
class Placement:
    """One foot's stance: on the floor from ``t_on`` to ``t_off`` s, its ankle above ``xy`` (m, in the
    motion's own frame, before its heading), on the floor at ``z`` m, turned ``psi`` rad."""

    t_on: float
    t_off: float
    xy: tuple[float, float]
    z: float
    psi: float


def bspline(t: np.ndarray, t0: float, dt: float, ctrl: np.ndarray) -> np.ndarray:
    """Uniform cubic B-spline (C2) with control values ``ctrl`` (M, ...) at knots t0 + j dt, held at its
    first and last control value beyond them."""
    ctrl = np.asarray(ctrl, dtype=float)
    M = len(ctrl)
    pad = np.concatenate([ctrl[:1], ctrl[:1], ctrl, ctrl[-1:], ctrl[-1:]])
    u = (np.asarray(t, dtype=float) - t0) / dt + 1.0
    u = np.clip(u, 0.0, M + 1.0 - 1e-9)
    i = np.floor(u).astype(np.int64)
    f = u - i
    b = np.stack([(1 - f) ** 3, 3 * f**3 - 6 * f**2 + 4, -3 * f**3 + 3 * f**2 + 3 * f + 1, f**3], -1) / 6.0
    idx = i[:, None] + np.arange(4)[None, :]
    sh = (slice(None),) * 2 + (None,) * (ctrl.ndim - 1)
    return (b[sh] * pad[idx]).sum(1)


class Locomotion(Motion):
    """Base of the motions that move through the room. Subclasses fill ``self.placements`` (per foot, in
    time order; the first at the N-pose's stance, from -inf) and implement :meth:`pelvis`."""

    name = "locomotion"
    knee_drop_m = 0.09        # how much lower the hips go than in the N-pose while moving
    clearance_m = 0.08        # how high a swinging foot lifts
    pitch_rad = 0.5           # how far a swinging foot's toes point down after lift-off (up before touch-down)

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        g = self.geometry
        self.L1 = {f: float(-g.offset[f.replace("foot", "shank")][2]) for f in FEET}   # thigh lengths
        self.L2 = {f: float(-g.offset[f][2]) for f in FEET}                             # shank lengths
        self.ankle_h = float(-g.distal["foot_r"][2])
        self.hip_h = float(g.offset["lower_trunk"][2])
        self.start = self.hold_s + 1.0            # first lift-off: after the N-pose and a second of knee bend
        self.placements: dict[str, list[Placement]] = {f: [] for f in FEET}

    # --- what subclasses give
    def pelvis(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(hip-centre position (N, 3) in the motion's frame, heading (N,) rad)."""
        raise NotImplementedError

    def arm_phase(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(gait phase (N,) rad, how much the arms swing (N,) 0..1)."""
        z = np.zeros_like(t)
        return z, z

    # --- the truth a tracker is scored against
    def contacts(self, t: np.ndarray) -> np.ndarray:
        """(N, 2) bool, foot_r and foot_l on the floor."""
        t = np.asarray(t, dtype=float)
        out = np.zeros((len(t), 2), dtype=bool)
        for j, f in enumerate(FEET):
            for p in self.placements[f]:
                out[:, j] |= (t >= p.t_on) & (t <= p.t_off)
        return out

    def in_flight(self, t: np.ndarray) -> np.ndarray:
        """(N,) bool: no foot on the floor (a jump's flight)."""
        return ~self.contacts(t).any(1)

    def floors(self, t: np.ndarray) -> np.ndarray:
        """(N, 2) the floor height of each foot's last (or current) placement, m (world: the motion's frame
        turned by its heading, so heights are the same)."""
        t = np.asarray(t, dtype=float)
        out = np.zeros((len(t), 2))
        for j, f in enumerate(FEET):
            pl = self.placements[f]
            i = np.clip(np.searchsorted([p.t_on for p in pl], t, side="right") - 1, 0, len(pl) - 1)
            out[:, j] = np.array([p.z for p in pl])[i]
        return out

    def path_length(self) -> float:
        """Horizontal distance the pelvis travels, m (from its path sampled at 100 Hz)."""
        t = np.arange(0.0, self.end_s, 0.01)
        p, _ = self.pelvis(t)
        return float(np.linalg.norm(np.diff(p[:, :2], axis=0), axis=1).sum())

    @property
    def end_s(self) -> float:
        return max(p.t_on for pl in self.placements.values() for p in pl) + 1.0

    # --- kinematics
    def _feet(self, t: np.ndarray, f: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(ankle (N, 3), heading (N,), pitch (N,)) of foot ``f``: still in stance, a smooth arc between."""
        pl = self.placements[f]
        on = np.array([p.t_on for p in pl])
        off = np.array([p.t_off for p in pl])
        xyz = np.array([[p.xy[0], p.xy[1], p.z + self.ankle_h] for p in pl])
        psi = np.array([p.psi for p in pl])
        i = np.clip(np.searchsorted(on, t, side="right") - 1, 0, len(pl) - 1)
        j = np.minimum(i + 1, len(pl) - 1)
        swing = (t > off[i]) & (j > i)
        dur = np.where(swing, on[j] - off[i], 1.0)
        u = np.where(swing, np.clip((t - off[i]) / dur, 0.0, 1.0), 0.0)
        s = u * u * u * (u * (6 * u - 15) + 10)
        bump = np.sin(np.pi * u) ** 2
        rise = np.maximum(xyz[j, 2] - xyz[i, 2], 0.0)
        a = xyz[i] + s[:, None] * (xyz[j] - xyz[i])
        a[:, 2] += bump * (self.clearance_m + rise)
        # toes down after lift-off, up before touch-down: the foot turns fastest mid-swing (~4 rad/s)
        return a, psi[i] + s * (psi[j] - psi[i]), -self.pitch_rad * bump * np.cos(np.pi * u)

    def frames(self, t):
        t = np.asarray(t, dtype=float)
        n = len(t)
        g = self.geometry
        Rz0 = rot.rot_z(self.heading)
        p_pel, psi_p = self.pelvis(t)
        R = np.empty((n, S, 3, 3))
        P = np.empty((n, S, 3))
        R[:, 0] = rot.rot_z(self.heading + psi_p)
        P[:, 0] = p_pel @ Rz0.T
        ph, amp = self.arm_phase(t)
        z = np.zeros_like(t)
        v = lambda x, y=z, zz=z: np.stack([x + z, y + z, zz + z], -1)  # noqa: E731
        rvs = {"upper_trunk": v(0.03 * amp, z, -0.08 * amp * np.sin(ph)), "head": v(0.05 * amp)}
        for side, sgn, off in (("r", 1.0, 0.0), ("l", -1.0, np.pi)):
            rvs[f"upper_arm_{side}"] = v(-0.3 * amp * np.sin(ph + off), -sgn * 0.1 * amp)
            rvs[f"lower_arm_{side}"] = v(amp * (0.35 + 0.1 * np.sin(ph + off)))
        for c in _UPPER:
            i, p = _IDX[c], _IDX[PARENT[c]]
            rv = rvs.get(c)
            Rl = np.eye(3) if rv is None else rot.rotvec_to_matrix(rv)
            R[:, i] = R[:, p] @ Rl
            P[:, i] = P[:, p] + np.einsum("nij,j->ni", R[:, p], g.offset[c])
        for f in FEET:
            th, sh, ft = _IDX[f.replace("foot", "thigh")], _IDX[f.replace("foot", "shank")], _IDX[f]
            hip = P[:, 0] + np.einsum("nij,j->ni", R[:, 0], g.offset[SEGMENTS[th]])
            ankle, psi_f, pitch = self._feet(t, f)
            ankle = ankle @ Rz0.T
            psi_f = psi_f + self.heading
            d = ankle - hip
            D = np.linalg.norm(d, axis=-1)
            L1, L2 = self.L1[f], self.L2[f]
            if np.any(D > L1 + L2 + 1e-9):
                raise ValueError(f"{self.name}: {f} cannot reach its ankle ({D.max():.3f} m > {L1 + L2:.3f})")
            zl = -d / D[:, None]
            fwd = np.stack([-np.sin(psi_f), np.cos(psi_f), z], -1)
            x = np.cross(fwd, zl)
            x /= np.linalg.norm(x, axis=-1, keepdims=True)
            y = np.cross(zl, x)
            Lf = np.stack([x, y, zl], -1)                       # columns: the leg's plane
            a1 = np.arccos(np.clip((L1 * L1 + D * D - L2 * L2) / (2 * L1 * D), -1.0, 1.0))
            a2 = np.arccos(np.clip((L2 * L2 + D * D - L1 * L1) / (2 * L2 * D), -1.0, 1.0))
            R[:, th] = Lf @ _rx(a1)
            R[:, sh] = Lf @ _rx(-a2)
            R[:, ft] = rot.rot_z(psi_f) @ _rx(pitch)
            P[:, th] = hip
            P[:, sh] = hip + np.einsum("nij,j->ni", R[:, th], g.offset[SEGMENTS[sh]])
            P[:, ft] = P[:, sh] + np.einsum("nij,j->ni", R[:, sh], g.offset[f])
        return R, P

    def _hip_z(self, t: np.ndarray) -> np.ndarray:
        """The hips' drop from the N-pose height as the subject starts (ramp squared: the straight knees
        bend with zero rate and acceleration), rises back as it ends."""
        d = ramp(t, self.hold_s) ** 2 * (1.0 - ramp(t, self.end_s - 0.6, 0.5)) ** 2
        return self.hip_h - self.knee_drop_m * d


def _rx(a: np.ndarray) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


class Course(Locomotion):
    """A walk along a course: ``legs`` is a list of ("straight", metres), ("turn", degrees, metres of path
    the turn takes; left positive) and ("stairs", steps, rise m, tread m; down with a negative rise).
    Steps of ``step_m`` (``tread`` on stairs) every ``step_s`` s, the feet ``2 hw`` apart; the pelvis
    follows the course's centre line, its height above the floor under it with a 2 cm bob."""

    name = "course"

    def __init__(self, *a, legs=(("straight", 4.0), ("turn", 90.0, 1.5), ("straight", 4.0),
                                 ("turn", -120.0, 2.0), ("straight", 4.0), ("turn", 180.0, 3.5),
                                 ("straight", 2.0)),
                 step_m: float = 0.5, step_s: float = 0.55, swing_s: float = 0.42, **k):
        super().__init__(*a, **k)
        self.step_s, self.swing_s = step_s, swing_s
        stance = 2 * step_s - swing_s
        hw = float(self.geometry.offset["thigh_r"][0])
        # the course's centre line: heading psi(s) changes by smootherstep turns; floor z(s) by stairs
        turns, stairs = [], []
        s_at, marks = 0.0, []             # arc positions of footsteps
        for leg in legs:
            kind = leg[0]
            if kind == "straight":
                n = max(1, int(round(leg[1] / step_m)))
                marks += [(s_at + (i + 1) * leg[1] / n, None) for i in range(n)]
                s_at += leg[1]
            elif kind == "turn":
                turns.append((s_at, float(leg[2]), np.radians(leg[1])))
                n = max(1, int(round(leg[2] / step_m)))
                marks += [(s_at + (i + 1) * leg[2] / n, None) for i in range(n)]
                s_at += leg[2]
            elif kind == "stairs":
                steps, rise, tread = int(leg[1]), float(leg[2]), float(leg[3])
                z0 = stairs[-1][1] if stairs else 0.0
                for i in range(steps):
                    marks.append((s_at + (i + 1) * tread, z0 + (i + 1) * rise))
                stairs.append((s_at + steps * tread, z0 + steps * rise))
                s_at += steps * tread
            else:
                raise ValueError(f"unknown course leg {kind!r}")
        self.turns = turns
        self.length = s_at
        self._grid = np.linspace(0.0, s_at + 1.0, int((s_at + 1.0) / 0.002) + 1)
        psi = self._psi(self._grid)
        dxy = np.stack([-np.sin(psi), np.cos(psi)], -1)
        ds = self._grid[1] - self._grid[0]
        self._xy = np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (dxy[1:] + dxy[:-1]) * ds, axis=0)])
        # footsteps: right first; the floor of a step is that of the last stair mark reached
        z = 0.0
        steps = []
        for s, zz in marks:
            z = zz if zz is not None else z
            steps.append((s, z))
        steps.append(steps[-1])           # the last foot comes alongside
        t_on = [self.start + swing_s + k * step_s for k in range(len(steps))]
        home = {"foot_r": hw, "foot_l": -hw}
        for f in FEET:
            self.placements[f].append(Placement(-np.inf, 0.0, (home[f], 0.0), 0.0, 0.0))
        for k, (s, zk) in enumerate(steps):
            f = FEET[k % 2]
            c, ps = self._at(np.array([s]))
            nrm = np.array([np.cos(ps[0]), np.sin(ps[0])])        # to the right of the heading
            xy = c[0] + home[f] * nrm
            self.placements[f].append(Placement(t_on[k], np.inf, (float(xy[0]), float(xy[1])), zk, float(ps[0])))
        for f in FEET:                    # lift-off: a swing before the next touch-down
            pl = self.placements[f]
            for i in range(len(pl) - 1):
                pl[i].t_off = pl[i + 1].t_on - swing_s
        # the pelvis passes over each footstep at mid-stance (its arc position a B-spline over time)
        mid = [t_on[k] + stance / 2 for k in range(len(steps))]
        self._knots = (mid[0], step_s)
        self._s_ctrl = np.array([0.0] + [s for s, _ in steps[:-1]] + [steps[-1][0]])
        # its height follows the floors, half a stair behind on stairs (the trailing foot within reach)
        zs = np.array([0.0] + [zz for _, zz in steps])
        self._z_ctrl = np.concatenate([[0.0], 0.5 * (zs[1:-1] + zs[:-2]), [zs[-1]]])
        self._t_first = mid[0] - step_s

    def _psi(self, s):
        out = np.zeros_like(s)
        for s0, length, dpsi in self.turns:
            out = out + dpsi * ramp(s, s0, length)
        return out

    def _at(self, s):
        """(centre line position (N, 2), heading (N,)) at arc positions s, m."""
        i = np.clip(np.searchsorted(self._grid, s) - 1, 0, len(self._grid) - 2)
        h = self._grid[1] - self._grid[0]
        u = ((s - self._grid[i]) / h)[:, None]
        # cubic Hermite with the exact tangents: C1 here, errors far below a millimetre
        p0, p1 = self._xy[i], self._xy[i + 1]
        q0, q1 = self._psi(self._grid[i]), self._psi(self._grid[i + 1])
        m0 = np.stack([-np.sin(q0), np.cos(q0)], -1) * h
        m1 = np.stack([-np.sin(q1), np.cos(q1)], -1) * h
        u2, u3 = u * u, u * u * u
        p = (2 * u3 - 3 * u2 + 1) * p0 + (u3 - 2 * u2 + u) * m0 + (-2 * u3 + 3 * u2) * p1 + (u3 - u2) * m1
        return p, self._psi(s)

    def _arc(self, t):
        return bspline(t, self._t_first, self.step_s, self._s_ctrl)

    def pelvis(self, t):
        t = np.asarray(t, dtype=float)
        s = self._arc(t)
        c, psi = self._at(s)
        moving = ramp(t, self.start - 0.3, 0.6) * (1.0 - ramp(t, self.end_s - 1.3, 0.6))
        bob = 0.02 * moving * np.cos(2 * np.pi * (t - self._knots[0]) / self.step_s)
        zf = bspline(t, self._t_first, self.step_s, self._z_ctrl)
        return np.concatenate([c, (zf + self._hip_z(t) + bob)[:, None]], -1), psi

    def arm_phase(self, t):
        t = np.asarray(t, dtype=float)
        moving = ramp(t, self.start - 0.3, 0.6) * (1.0 - ramp(t, self.end_s - 1.3, 0.6))
        return np.pi * (t - self.start) / self.step_s, moving


class ForwardJumps(Locomotion):
    """``jumps`` two-footed jumps forward, ``flight_s`` s in the air each, at ``speed`` m/s: on the ground
    the pelvis dips and pushes up as :class:`isptrack.sim.motion.Jump` does (velocity continuous), in the
    air it follows the ballistic arc, the feet swinging forward under it."""

    name = "jumps"
    knee_drop_m = 0.14
    clearance_m = 0.25

    def __init__(self, *a, jumps: int = 6, speed: float = 1.0, period_s: float = 0.95, flight_s: float = 0.35,
                 **k):
        super().__init__(*a, **k)
        self.speed, self.period, self.flight, self.n = speed, period_s, flight_s, jumps
        hw = float(self.geometry.offset["thigh_r"][0])
        ground = period_s - flight_s
        self.t0 = self.start + 0.5                   # the first landing-like ground phase starts here
        for f, x in (("foot_r", hw), ("foot_l", -hw)):
            self.placements[f].append(Placement(-np.inf, self.t0 + ground, (x, 0.0), 0.0, 0.0))
            for j in range(1, jumps + 1):
                on = self.t0 + j * period_s
                y = speed * (j * period_s)            # the pelvis passes over the feet mid-ground
                self.placements[f].append(Placement(on, on + ground if j < jumps else np.inf, (x, y), 0.0, 0.0))

    def _y(self, t):
        """The pelvis's forward position: still, then speed up over the first ground phase's first half
        (to be over the feet mid-ground), on at ``speed``, and slowing to a stop over the last one's."""
        ground = self.period - self.flight
        a = self.t0 + 0.5 * ground
        t_end = self.t0 + self.n * self.period + 0.5 * ground
        # ramps that keep the pelvis over the feet at the middle of the first and last ground phases
        r_in = ramp_integral(t, a - 0.5 * ground, ground)
        r_out = ramp_integral(t, t_end - 0.5 * ground, ground)
        return self.speed * (r_in - r_out)

    def pelvis(self, t):
        t = np.asarray(t, dtype=float)
        ground = self.period - self.flight
        v0 = 0.5 * G * self.flight
        u = t - self.t0
        k = np.floor(u / self.period)
        w = u - k * self.period                       # 0: landing ... ground ... take-off ... flight
        on = (u >= 0) & (k < self.n)
        air = on & (w >= ground)
        s = np.clip(w / ground, 0.0, 1.0)
        tau = w - ground - 0.5 * self.flight
        h = np.where(air, 0.5 * G * ((0.5 * self.flight) ** 2 - tau**2), -ground * v0 * s * (1.0 - s))
        # the first push starts from rest, the last landing comes to rest (velocity continuous)
        h = np.where(on & (k == 0) & ~air, -v0 * ground * s**3 * (1.0 - s), h)
        last = (u >= 0) & (k == self.n)
        h = np.where(last, np.where(w < ground, -v0 * ground * s * (1.0 - s) ** 3, 0.0), np.where(on, h, 0.0))
        y = self._y(t)
        z = self._hip_z(t) + h
        return np.stack([np.zeros_like(t), y, z], -1), np.zeros_like(t)

    @property
    def end_s(self) -> float:
        return self.t0 + self.n * self.period + (self.period - self.flight) + 1.5



MOTIONS.update({m.name: m for m in (Course, ForwardJumps)})
