"""Ground-truth motions: segment orientations and positions as smooth analytic functions of time.

A motion gives, at any times t (N,) in seconds, ``R_world_seg`` (N, S, 3, 3) and the world position of
each segment's origin ``p_prox`` (N, S, 3) for the 15 segments of :data:`isptrack.body.SEGMENTS`. Body
motions are joint rotation vectors (sums of sinusoids) composed along the tree, with a C2 ramp from a
still N-pose at the start (``hold_s`` seconds, for calibration). Derivatives are taken by
:func:`derivatives` with central differences of these analytic functions (step 0.5 ms: errors about
1e-6 rad/s and 1e-4 m/s^2 for human motion), never from sampled data.
"""

from __future__ import annotations

import numpy as np

from isptrack import rotations as rot
from isptrack.body import JOINT_LIMITS_DEG, JOINT_OF, PARENT, SEGMENTS, Geometry

S = len(SEGMENTS)
_IDX = {s: i for i, s in enumerate(SEGMENTS)}
_CHILDREN = [s for s in SEGMENTS if PARENT[s] is not None]


def ramp(t: np.ndarray, t0: float, dur: float = 1.0) -> np.ndarray:
    """C2 ramp (smootherstep) from 0 before t0 to 1 after t0 + dur."""
    u = np.clip((t - t0) / dur, 0.0, 1.0)
    return u * u * u * (u * (6 * u - 15) + 10)


def ramp_integral(t: np.ndarray, t0: float, dur: float = 1.0) -> np.ndarray:
    """Integral of :func:`ramp` from -inf to t, seconds."""
    u = np.clip((t - t0) / dur, 0.0, 1.0)
    inside = dur * (u**6 - 3 * u**5 + 2.5 * u**4)
    return inside + np.maximum(t - t0 - dur, 0.0)


class Motion:
    """Base of all motions. ``frames(t)`` -> (R_world_seg (N,S,3,3), p_prox (N,S,3))."""

    name = "base"

    def __init__(self, geometry: Geometry | None = None, hold_s: float = 2.0, heading_deg: float = 0.0,
                 seed: int = 0, npose_twist_deg: dict[str, float] | None = None):
        self.geometry = geometry or Geometry.from_height()
        self.hold_s = hold_s
        self.heading = np.radians(heading_deg)
        self.seed = seed
        # an N-pose held imperfectly: these segments turned about their long axis during the hold (a foot
        # turned out), the turn going away as the motion ramps in
        self.npose_twist = {s: np.radians(v) for s, v in (npose_twist_deg or {}).items()}

    # body motions override these two
    def joint_rotvecs(self, t: np.ndarray) -> dict[str, np.ndarray]:
        """Rotation vector of R_parent_child per child segment, (N, 3), before the ramp."""
        return {}

    def root(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(rotation vector of the pelvis in the heading frame (N,3), pelvis translation (N,3) in world)."""
        return np.zeros((len(t), 3)), np.zeros((len(t), 3))

    def frames(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        n = len(t)
        s = ramp(t, self.hold_s)[:, None]
        rvs = self.joint_rotvecs(t)
        rv_root, p_root = self.root(t)
        Rz = rot.rot_z(self.heading)
        R = np.empty((n, S, 3, 3))
        P = np.empty((n, S, 3))
        R[:, 0] = Rz @ rot.rotvec_to_matrix(rv_root * s)
        P[:, 0] = Rz @ self.geometry.offset["lower_trunk"] + p_root
        for c in _CHILDREN:
            i, p = _IDX[c], _IDX[PARENT[c]]
            rv = rvs.get(c)
            Rl = np.eye(3) if rv is None else rot.rotvec_to_matrix(rv * s)
            if c in self.npose_twist:       # turned in the hold, relative to its parent; gone once moving
                Rl = Rl @ rot.rot_z(self.npose_twist[c] * (1.0 - s[:, 0]))
            R[:, i] = R[:, p] @ Rl
            P[:, i] = P[:, p] + np.einsum("nij,j->ni", R[:, p], self.geometry.offset[c])
        return R, P


class NPose(Motion):
    name = "npose"


class Walk(Motion):
    """Walking forward at ``speed`` m/s with a 1.1 s gait cycle, arms swinging against the legs."""

    name = "walk"

    def __init__(self, *a, speed: float = 1.2, period_s: float = 1.1, **k):
        super().__init__(*a, **k)
        self.speed = speed
        self.period = period_s

    def joint_rotvecs(self, t):
        ph = 2 * np.pi * t / self.period
        z = np.zeros_like(t)
        v = lambda x, y, zz: np.stack([x + z, y + z, zz + z], axis=-1)  # noqa: E731
        out = {}
        for side, sgn, off in (("r", 1.0, 0.0), ("l", -1.0, np.pi)):
            p = ph + off
            out[f"thigh_{side}"] = v(0.1 + 0.35 * np.sin(p), 0.0, 0.05 * sgn * np.sin(p))
            knee = 0.1 + 0.6 * (1 + np.cos(p + 0.3)) / 2   # flexed in swing (thigh moving forward)
            out[f"shank_{side}"] = v(-knee, 0.0, 0.0)
            out[f"foot_{side}"] = v(0.2 * np.sin(p - 0.5), 0.0, 0.0)
            out[f"upper_arm_{side}"] = v(-0.3 * np.sin(p), -sgn * 0.1, 0.0)
            out[f"lower_arm_{side}"] = v(0.35 + 0.1 * np.sin(p), 0.0, 0.0)
            out[f"hand_{side}"] = v(0.05 * np.sin(p), 0.0, 0.0)
        out["upper_trunk"] = v(0.03, 0.0, -0.08 * np.sin(ph))
        out["head"] = v(0.05 * np.sin(0.5 * ph), 0.0, 0.1 * np.sin(0.31 * t))
        return out

    def root(self, t):
        ph = 2 * np.pi * t / self.period
        z = np.zeros_like(t)
        rv = np.stack([0.04 * np.sin(2 * ph) + z, 0.03 * np.sin(ph), 0.1 * np.sin(ph)], axis=-1)
        s = ramp(t, self.hold_s)
        fwd = self.speed * ramp_integral(t, self.hold_s)
        bob = s * 0.02 * np.cos(2 * ph)
        north = np.stack([-np.sin(self.heading) + z, np.cos(self.heading) + z, z], -1)
        return rv, north * fwd[:, None] + np.stack([z, z, bob], -1)


class Wave(Motion):
    """Right arm raised, waving from the elbow and wrist; the rest standing."""

    name = "wave"

    def joint_rotvecs(self, t):
        z = np.zeros_like(t)
        w = 2 * np.pi * 1.2 * t
        return {
            "upper_arm_r": np.stack([0.3 + z, -2.4 + 0.1 * np.sin(0.5 * w), z], -1),
            "lower_arm_r": np.stack([0.8 + 0.5 * np.sin(w), z, 0.3 + z], -1),
            "hand_r": np.stack([0.3 * np.sin(w + 0.5), z, z], -1),
            "head": np.stack([z, z, 0.3 + 0.1 * np.sin(0.2 * w)], -1),
        }


class RandomMotion(Motion):
    """Smooth random motion inside the joint limits: three sinusoids of 0.1-0.8 Hz per joint axis.

    With ``hinges`` the knees and elbows move as the hinges they are: flexion alone, about the segment's x
    axis (knees bend backwards, elbows forwards), over most of their range; the other joints keep three
    degrees of freedom. Motion ``daily`` is this with hinges on: ordinary movement, for calibration from
    motion (isptrack.functional)."""

    name = "random"

    def __init__(self, *a, amplitude: float = 0.3, hinges: bool = False, **k):
        super().__init__(*a, **k)
        rng = np.random.default_rng(self.seed)
        self.hinges = hinges
        self.terms = {}
        for c in _CHILDREN:
            swing = np.radians(JOINT_LIMITS_DEG[JOINT_OF[c]][0])
            amp = amplitude * swing / 3 * rng.uniform(0.5, 1.0, (3, 3))
            freq = rng.uniform(0.1, 0.8, (3, 3))
            phase = rng.uniform(0, 2 * np.pi, (3, 3))
            self.terms[c] = (amp, freq, phase)
        self.root_terms = (0.1 * rng.uniform(0.5, 1, (3, 3)), rng.uniform(0.1, 0.5, (3, 3)),
                           rng.uniform(0, 2 * np.pi, (3, 3)))

    @staticmethod
    def _eval(terms, t):
        amp, freq, phase = terms  # (axis, term)
        return (amp[None] * np.sin(2 * np.pi * freq[None] * t[:, None, None] + phase[None])).sum(-1)

    def joint_rotvecs(self, t):
        out = {c: self._eval(k, t) for c, k in self.terms.items()}
        if self.hinges:
            for c, (lo, hi) in HINGE_RANGE.items():
                amp = self.terms[c][0][0]
                u = out[c][:, 0] / amp.sum()                       # in [-1, 1]
                flex = lo + (hi - lo) * 0.5 * (1.0 + u)
                z = np.zeros_like(t)
                out[c] = np.stack([flex, z, z], -1)
        return out

    def root(self, t):
        return self._eval(self.root_terms, t), np.zeros((len(t), 3))


# flexion ranges of the hinge joints in ``daily`` and ``functional`` motion, rad about the child's x axis
HINGE_RANGE = {"shank_r": (-0.05, -1.4), "shank_l": (-0.05, -1.4),
               "lower_arm_r": (0.1, 1.9), "lower_arm_l": (0.1, 1.9)}


class Daily(RandomMotion):
    """Ordinary movement: :class:`RandomMotion` with the knees and elbows as hinges (seeded)."""

    name = "daily"

    def __init__(self, *a, **k):
        k.setdefault("hinges", True)
        super().__init__(*a, **k)


class Functional(Motion):
    """The guided calibration procedure after the N-pose hold: 4 s of steps on the spot, a 3 s squat, 4 s
    of elbow bends (both arms), then standing; each phase blends in and out smoothly. The knees, hips and
    elbows flex about their segments' x axes, as ``procedure=functional`` asks the subject to."""

    name = "functional"
    PHASES = (("steps", 0.0, 4.0), ("squat", 4.5, 3.0), ("elbows", 8.0, 4.0))

    def _window(self, t, start, dur):
        t0 = self.hold_s + start
        return ramp(t, t0, 0.5) * (1.0 - ramp(t, t0 + dur - 0.5, 0.5))

    def joint_rotvecs(self, t):
        z = np.zeros_like(t)
        v = lambda x, y=z, zz=z: np.stack([x + z, y + z, zz + z], -1)  # noqa: E731
        w_steps = self._window(t, 0.0, 4.0)
        w_squat = self._window(t, 4.5, 3.0)
        w_elb = self._window(t, 8.0, 4.0)
        ph = 2 * np.pi * 0.8 * (t - self.hold_s)
        sq = np.sin(np.pi * np.clip((t - self.hold_s - 4.5) / 3.0, 0, 1)) ** 2     # down and up once
        out = {}
        for side, off, sgn in (("r", 0.0, 1.0), ("l", np.pi, -1.0)):
            lift = np.maximum(np.sin(ph + off), 0.0) ** 2           # one leg at a time
            out[f"thigh_{side}"] = v(w_steps * 0.9 * lift + w_squat * 1.3 * sq, z, sgn * 0.05 * w_squat * sq)
            out[f"shank_{side}"] = v(-(w_steps * 1.3 * lift + w_squat * 1.9 * sq))
            out[f"foot_{side}"] = v(w_steps * 0.3 * lift + w_squat * 0.9 * sq)      # the foot stays flat
            bend = 0.5 * (1 - np.cos(2 * np.pi * 0.6 * (t - self.hold_s - 8.0 + 0.3 * off)))
            out[f"lower_arm_{side}"] = v(w_elb * 1.8 * bend + 0.15 * w_steps)
            out[f"upper_arm_{side}"] = v(0.4 * w_squat * sq + 0.1 * w_elb * bend, -sgn * 0.05 * w_elb, z)
        out["upper_trunk"] = v(-0.2 * w_squat * sq)                                # leaning forward
        return out

    def root(self, t):
        z = np.zeros_like(t)
        w_squat = self._window(t, 4.5, 3.0)
        sq = np.sin(np.pi * np.clip((t - self.hold_s - 4.5) / 3.0, 0, 1)) ** 2
        rv = np.stack([-0.3 * w_squat * sq, z, z], -1)                               # pelvis tilted forward
        return rv, np.stack([z, z, -0.35 * w_squat * sq], -1)


class Jump(Motion):
    """Jumps on the spot every ``period_s``, ``flight_s`` of it in the air. On the ground the pelvis follows
    the parabola that lands at the take-off speed and leaves at it (velocity continuous, a constant push of
    2 v0 / ground time upwards), in the air the ballistic path; hips, knees and ankles flex with a smooth
    bump that is zero, with zero rate, at take-off and landing; the arms swing with it."""

    name = "jump"

    def __init__(self, *a, period_s: float = 1.0, flight_s: float = 0.35, **k):
        super().__init__(*a, **k)
        self.period = period_s
        self.flight = flight_s

    def _phase(self, t):
        """(on: jumping has begun, s: 0..1 through the ground phase, air: in flight, tau: s from mid-flight)."""
        t1 = t - self.hold_s - 1.0                      # after the ramp out of the N-pose
        on = t1 > 0
        u = np.mod(np.maximum(t1, 0.0), self.period)    # 0: landing ... ground ... take-off ... flight
        ground = self.period - self.flight
        air = on & (u >= ground)
        return on, np.clip(u / ground, 0.0, 1.0), air, u - ground - 0.5 * self.flight

    def joint_rotvecs(self, t):
        on, s, air, _ = self._phase(t)
        c = np.where(on & ~air, np.sin(np.pi * s) ** 2, 0.0)
        z = np.zeros_like(t)
        v = lambda x: np.stack([x, z, z], -1)  # noqa: E731
        out = {}
        for side in ("r", "l"):
            out[f"thigh_{side}"] = v(1.0 * c)
            out[f"shank_{side}"] = v(-1.6 * c)
            out[f"foot_{side}"] = v(0.6 * c)
            out[f"upper_arm_{side}"] = v(-0.7 * c)
            out[f"lower_arm_{side}"] = v(0.4 + 0.6 * c)
        out["upper_trunk"] = v(-0.3 * c)
        return out

    def root(self, t):
        z = np.zeros_like(t)
        on, s, air, tau = self._phase(t)
        g = 9.80665
        v0 = 0.5 * g * self.flight
        ground = self.period - self.flight
        h = np.where(air, 0.5 * g * ((0.5 * self.flight) ** 2 - tau**2), -ground * v0 * s * (1.0 - s))
        h = np.where(on, h, 0.0)
        c = np.where(on & ~air, np.sin(np.pi * s) ** 2, 0.0)
        return np.stack([-0.2 * c, z, z], -1), np.stack([z, z, h], -1)


class Flick(Motion):
    """Standing; the right hand flicked about its forward (y) axis ``flicks`` times, fast one way (a peak of
    about ``peak_dps``) and slowly back, from ``start_s`` after the hold: a gyro past its range loses
    angle on every fast stroke (PROTOCOL.md's counts saturate), the track of a lost hand."""

    name = "flick"

    def __init__(self, *a, start_s: float = 3.0, flicks: int = 2, period_s: float = 0.5,
                 peak_dps: float = 1700.0, **k):
        super().__init__(*a, **k)
        self.start = start_s
        self.flicks = flicks
        self.period = period_s
        self.rise = 0.15 * period_s
        self.amp = np.radians(peak_dps) * self.rise / 1.875      # smootherstep's peak slope is 1.875

    def joint_rotvecs(self, t):
        u = t - self.hold_s - self.start
        k = np.floor(u / self.period)
        f = u - k * self.period
        up = ramp(f, 0.0, self.rise)
        down = ramp(f, self.rise, self.period - self.rise)
        a = np.where((k >= 0) & (k < self.flicks), self.amp * (up - down), 0.0)
        z = np.zeros_like(t)
        return {"hand_r": np.stack([z, a, z], -1)}


class ArmWall(Motion):
    """The paper's arm experiment (section V, eq. 13): trunk fixed facing a wall, the end of the right
    lower arm tracing a horizontal (``line="horizontal"``) or vertical line on the wall.

    Geometry: the upper-trunk ISP at the trunk's origin, the right shoulder 13 cm to the right and 19 cm
    up from it, upper arm 31.5 cm, lower arm 30.5 cm (use :meth:`paper_geometry`). The wall is ``wall_m``
    in front of the trunk; the line is ``amp_m`` either side of its centre at ``freq_hz``.
    """

    name = "arm_wall"

    def __init__(self, *a, line: str = "horizontal", wall_m: float = 0.45, amp_m: float = 0.15,
                 freq_hz: float = 0.25, **k):
        super().__init__(*a, **k)
        self.line = line
        self.wall = wall_m
        self.amp = amp_m
        self.freq = freq_hz

    @staticmethod
    def paper_geometry() -> Geometry:
        g = Geometry.from_height(1.75, lengths={"upper_arm_r": 0.315, "lower_arm_r": 0.305})
        g.offset["upper_arm_r"] = np.array([0.13, 0.0, 0.19])
        g.offset["lower_arm_r"] = np.array([0.0, 0.0, -0.315])
        g.offset["hand_r"] = np.array([0.0, 0.0, -0.305])
        g.distal["upper_arm_r"] = np.array([0.0, 0.0, -0.315])
        g.distal["lower_arm_r"] = np.array([0.0, 0.0, -0.305])
        return g

    def target(self, t):
        """World position of the lower arm's end, (N, 3), on the wall."""
        g = self.geometry
        sh = g.offset["lower_trunk"] + g.offset["upper_trunk"] + g.offset["upper_arm_r"]
        s = ramp(t, self.hold_s) * self.amp * np.sin(2 * np.pi * self.freq * np.maximum(t - self.hold_s, 0))
        c = sh + np.array([0.0, self.wall, -0.19])
        z = np.zeros_like(t)
        d = np.stack([s, z, z], -1) if self.line == "horizontal" else np.stack([z, z, s], -1)
        return c + d

    def frames(self, t):
        t = np.asarray(t, dtype=float)
        R, P = NPose(self.geometry, hold_s=self.hold_s).frames(t)
        g = self.geometry
        i_ua, i_la, i_h = _IDX["upper_arm_r"], _IDX["lower_arm_r"], _IDX["hand_r"]
        Sh = P[:, i_ua]
        L1 = -g.distal["upper_arm_r"][2]
        L2 = -g.distal["lower_arm_r"][2]
        T = self.target(t)
        # ramp from the N-pose (arm hanging) to the wall: blend the target from the hanging hand position
        hang = Sh + np.array([0, 0, -(L1 + L2)])            # the N-pose: arm straight down
        w = ramp(t, self.hold_s * 0.5, self.hold_s * 0.5)[:, None]
        T = hang + w * (T - hang)
        d_vec = T - Sh
        d = np.linalg.norm(d_vec, axis=-1, keepdims=True)
        u = d_vec / d
        cos_a = np.clip((L1**2 + d**2 - L2**2) / (2 * L1 * d), -1, 1)
        # elbow bends backwards out of the N-pose, so the elbow's hinge stays the segment x axis
        pref = np.array([0.0, -1.0, 0.0])
        pref = np.broadcast_to(pref, u.shape)
        n = pref - (pref * u).sum(-1, keepdims=True) * u
        alt = np.cross(u, np.array([1.0, 0, 0]))
        n = np.where(np.linalg.norm(n, axis=-1, keepdims=True) < 1e-6, alt, n)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        E = Sh + L1 * (cos_a * u + np.sqrt(1 - cos_a**2) * n)
        a = (E - Sh) / L1
        b = (T - E) / np.linalg.norm(T - E, axis=-1, keepdims=True)
        x = np.cross(a, b)
        xn = np.linalg.norm(x, axis=-1, keepdims=True)
        x = np.where(xn < 1e-9, np.array([1.0, 0, 0]), x / np.maximum(xn, 1e-12))
        for idx, zax in ((i_ua, -a), (i_la, -b)):
            y = np.cross(zax, x)
            R[:, idx] = np.stack([x, y, zax], axis=-1)
        R[:, i_h] = R[:, i_la]
        P[:, i_la] = E
        P[:, i_h] = E + L2 * b
        return R, P


class Plane(Motion):
    """Paper's Fig. 4: the pack moved back and forth on a horizontal plane, no rotation. Every segment
    gets the same motion (a rig, not a body): ``amp_m`` along east at ``freq_hz``."""

    name = "plane"

    def __init__(self, *a, amp_m: float = 0.3, freq_hz: float = 0.5, **k):
        super().__init__(*a, **k)
        self.amp = amp_m
        self.freq = freq_hz

    def frames(self, t):
        t = np.asarray(t, dtype=float)
        n = len(t)
        x = ramp(t, self.hold_s) * self.amp * np.sin(2 * np.pi * self.freq * t)
        R = np.broadcast_to(rot.rot_z(self.heading), (n, S, 3, 3)).copy()
        P = np.zeros((n, S, 3))
        P[..., 0] = x[:, None]
        P[..., 2] = 1.0
        return R, P


class Table(Motion):
    """Paper's Fig. 5: a single-axis rotating table swinging the pack in pitch, ``amp_deg`` at
    ``freq_hz``, the pack ``radius_m`` from the axis. ``pitch(t)`` is the table's angle (truth)."""

    name = "table"

    def __init__(self, *a, amp_deg: float = 30.0, freq_hz: float = 0.25, radius_m: float = 0.1, **k):
        super().__init__(*a, **k)
        self.amp = np.radians(amp_deg)
        self.freq = freq_hz
        self.radius = radius_m

    def pitch(self, t):
        t = np.asarray(t, dtype=float)
        return ramp(t, self.hold_s) * self.amp * np.sin(2 * np.pi * self.freq * t)

    def frames(self, t):
        t = np.asarray(t, dtype=float)
        n = len(t)
        a = self.pitch(t)
        Rx = rot.rot_axis_angle(np.array([1.0, 0, 0]), a)   # pitch about the sensor's x (east) axis
        R = np.broadcast_to((rot.rot_z(self.heading) @ Rx)[:, None], (n, S, 3, 3)).copy()
        P = np.einsum("nij,j->ni", Rx, np.array([0.0, self.radius, 0.0]))[:, None, :] + np.array([0, 0, 1.0])
        return R, np.broadcast_to(P, (n, S, 3)).copy()


class Tumble(Motion):
    """Calibration motion: every pack turned smoothly through all orientations (a magnetometer
    calibration); rigid, like a box of packs rotated by hand."""

    name = "tumble"

    def frames(self, t):
        t = np.asarray(t, dtype=float)
        n = len(t)
        s = ramp(t, self.hold_s)[:, None]
        rv = np.stack([2.5 * np.sin(2 * np.pi * 0.11 * t), 2.5 * np.sin(2 * np.pi * 0.07 * t + 1.0),
                       3.0 * np.sin(2 * np.pi * 0.05 * t + 2.0)], axis=-1) * s
        R = rot.rot_z(self.heading) @ rot.rotvec_to_matrix(rv)
        return np.broadcast_to(R[:, None], (n, S, 3, 3)).copy(), np.broadcast_to([0.0, 0.0, 1.0], (n, S, 3)).copy()


class Faces(Motion):
    """Calibration motion: the packs rested on each of six faces in turn (``dwell_s`` still, then a
    1 s turn to the next): the accelerometer's six-pose calibration."""

    name = "faces"

    def __init__(self, *a, dwell_s: float = 2.0, **k):
        super().__init__(*a, **k)
        self.dwell = dwell_s
        ups = [(0.0, 0, 0), (np.pi, 0, 0), (np.pi / 2, 0, 0), (-np.pi / 2, 0, 0), (0, np.pi / 2, 0),
               (0, -np.pi / 2, 0)]
        self.poses = rot.rotvec_to_matrix(np.array(ups, dtype=float))

    def frames(self, t):
        t = np.asarray(t, dtype=float)
        n = len(t)
        period = self.dwell + 1.0
        u = np.maximum(t - self.hold_s, 0.0) / period
        k = np.floor(u).astype(int)
        frac = np.clip((u - k) * period - self.dwell, 0.0, 1.0)
        a = self.poses[k % 6]
        b = self.poses[(k + 1) % 6]
        rel = rot.quat_from_matrix(np.swapaxes(a, -1, -2) @ b)
        axis, th = rot.axis_angle_from_quat(rel)
        w = ramp(frac, 0.0, 1.0)
        R = rot.rot_z(self.heading) @ a @ rot.rot_axis_angle(axis, th * w)
        return np.broadcast_to(R[:, None], (n, S, 3, 3)).copy(), np.broadcast_to([0.0, 0.0, 1.0], (n, S, 3)).copy()


MOTIONS = {m.name: m for m in (NPose, Walk, Wave, RandomMotion, Daily, Functional, Jump, Flick, ArmWall, Plane,
                                Table, Tumble, Faces)}


def make_motion(name: str, **kw) -> Motion:
    """The motion ``name`` of :data:`MOTIONS` (or ``"bvh"``: a clip, ``path=`` its file) made with ``kw``."""
    from isptrack.sim import gait  # noqa: F401  (registers the motions through the room)
    if name == "bvh":
        from isptrack.sim.bvh import BvhMotion
        return BvhMotion(**kw)
    try:
        cls = MOTIONS[name]
    except KeyError:
        raise ValueError(f"unknown motion {name!r} (known: {', '.join(MOTIONS)})") from None
    return cls(**kw)


_H = 5e-4
_D1 = np.array([-1.0, 0.0, 1.0]) / (2 * _H)
_D2 = np.array([1.0, -2.0, 1.0]) / (_H * _H)
_OFF = np.array([-1.0, 0.0, 1.0]) * _H
_NS = len(_OFF)


def derivatives(motion: Motion, t: np.ndarray, mount_pos: np.ndarray):
    """Truth at the sensors: for times t (N,) and mounting points ``mount_pos`` (S, 3) in segment frames:

    returns R_world_seg (N,S,3,3), omega_seg (N,S,3) angular velocity in segment axes (rad/s),
    p_mount (N,S,3) world position of each mounting point (m), a_mount (N,S,3) its world acceleration.
    """
    t = np.asarray(t, dtype=float)
    n = len(t)
    tt = (t[:, None] + _OFF[None, :]).reshape(-1)
    R, P = motion.frames(tt)
    R = R.reshape(n, _NS, S, 3, 3)
    P = P.reshape(n, _NS, S, 3)
    pm = P + np.einsum("nkaij,aj->nkai", R, mount_pos)
    Rdot = np.einsum("k,nkaij->naij", _D1, R)
    R0 = R[:, _NS // 2]
    omega = _vee(np.swapaxes(R0, -1, -2) @ Rdot)
    acc = np.einsum("k,nkai->nai", _D2, pm)
    return R0, omega, pm[:, _NS // 2], acc


def _vee(W: np.ndarray) -> np.ndarray:
    """The vector of the antisymmetric part of (..., 3, 3) matrices: R^T dR/dt -> omega."""
    return 0.5 * np.stack([W[..., 2, 1] - W[..., 1, 2], W[..., 0, 2] - W[..., 2, 0], W[..., 1, 0] - W[..., 0, 1]],
                          axis=-1)


def derivatives_on_grid(motion: Motion, t: np.ndarray, seg: np.ndarray, mount_pos: np.ndarray, h: float = _H,
                        t_prev: np.ndarray | None = None):
    """What :func:`derivatives` gives, for many sensors at once, each row its own segment: rows at times
    t (N,) on segments ``seg`` (N,). The body is evaluated once on a uniform grid of step ``h`` covering
    the times (central differences on the grid itself), then each row is interpolated: angular velocity
    and acceleration linearly, orientation by the grid step's rotation scaled to the row's fraction.
    For N rows spread over many segments this costs one body per grid step instead of three bodies per
    row; the interpolation error (h^2/8 times the second derivative) is far below any sensor's noise.

    Returns R_world_seg (N,3,3), omega_seg (N,3) rad/s in segment axes, a_mount (N,3) world, m/s^2. With
    ``t_prev`` (N,), each row's previous sample instant, omega is instead the mean rate over
    [t_prev, t] (:func:`interval_rates`).
    """
    t = np.asarray(t, dtype=float)
    lo = t.min() if t_prev is None else min(t.min(), np.min(t_prev))
    k0 = int(np.floor(lo / h)) - 1
    k1 = int(np.floor(t.max() / h)) + 2
    tg = np.arange(k0, k1 + 1) * h                          # G points: the interior ones get derivatives
    R, P = motion.frames(tg)                                # (G, S, 3, 3), (G, S, 3)
    R0 = R[1:-1]

    def at(tt):                                             # grid index and fraction of each time
        u = tt / h - (k0 + 1)
        i = np.minimum(np.floor(u).astype(np.int64), len(tg) - 4)
        return i, (u - i)[:, None]

    def orientation(i, f):
        Ra = R0[i, seg]
        theta, _ = rotvec_between(Ra, R0[i + 1, seg])       # the grid step's rotation, a few mrad
        return Ra @ rot.rotvec_to_matrix(f * theta)

    i, f = at(t)
    Rt = orientation(i, f)
    pm = P + (R @ mount_pos[None, :, :, None])[..., 0]
    acc = (pm[2:] - 2 * pm[1:-1] + pm[:-2]) / (h * h)
    a = acc[i, seg] + f * (acc[i + 1, seg] - acc[i, seg])
    if t_prev is not None:
        return Rt, interval_rates(orientation(*at(np.asarray(t_prev, dtype=float))), Rt, t - t_prev), a
    om = _vee(np.swapaxes(R0, -1, -2) @ ((R[2:] - R[:-2]) / (2 * h)))   # (G-2, S, 3)
    w = om[i, seg] + f * (om[i + 1, seg] - om[i, seg])
    return Rt, w, a


def rotvec_between(Ra: np.ndarray, Rb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation vector (N, 3) and angle (N,) of Ra^T Rb, in Ra's axes."""
    axis, theta = rot.axis_angle_from_matrix(np.swapaxes(Ra, -1, -2) @ Rb)
    return axis * theta[:, None], theta


def interval_rates(R_prev: np.ndarray, R: np.ndarray, dt: np.ndarray) -> np.ndarray:
    """The mean angular velocity over each sample interval, in segment axes (N, 3) rad/s: the rotation
    vector of R_prev^T R (both world_seg, (N, 3, 3)) divided by dt (N,). Integrating it reproduces the
    orientations exactly: what a gyro that averages over its sample interval (a digital MEMS part's
    decimation filter, an integrating ADC) delivers."""
    rv, _ = rotvec_between(R_prev, R)
    return rv / np.maximum(dt, 1e-12)[:, None]
