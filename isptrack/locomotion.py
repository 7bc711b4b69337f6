"""The body moving through the room: foot contacts, the root's position, floors, the centre of mass.

Pure: per tick, from the body's pose (forward kinematics with the root held at its N-pose place) and each
foot pack's samples of that tick. Three stages:

1. **Contacts** (:meth:`Locomotion.update`): zero-velocity detection as pedestrian dead reckoning does it,
   on the foot pack: the largest gyro rate and accelerometer departure from 1 g among the tick's samples,
   below ``gyr_on`` and ``acc_on`` for ``hold_on_s``, with hysteresis (contact ends above ``gyr_off`` or
   ``acc_off``), and only while the foot's lowest point is within ``height_max_m`` of a floor. Each foot
   has a flag and a confidence (1 when still well below the thresholds and on a floor, 0 when off).
2. **Root**: a foot that touches down pins its sole's centre where it is; while any foot is down, the
   root is where the pinned feet say (weighted by confidence, a new contact fading in over ``blend_s``),
   so the stance foot does not skate. With no foot down (a jump, a run) the root flies ballistically from
   the velocity it had at take-off.
3. **Floors**: a touch-down within ``floor_snap_m`` of a known floor lands on it; anywhere else it starts
   a new floor. Stairs keep each step's height; level ground stays at the height of the N-pose's floor.
4. **Foot lock** (:meth:`Locomotion.lock`): with both feet down, the kinematics' foot-to-foot vector drifts
   with the orientations' errors (about 1 deg of tilt makes 1-2 cm), and the weighted root leaves each
   foot that share off its pin. Each foot in contact whose sole is within ``lock_max_m`` of its pin is
   put back on it by two-bone inverse kinematics of its leg (hip fixed, the knee in the leg's plane,
   the foot's orientation kept): the thigh and shank turn by the least rotation that does it, so the
   published hip, knee and ankle angles change by a degree or so where the feet would slide. A straight
   leg that cannot reach (a trailing leg on stairs) moves the whole body towards its pin by up to
   ``lock_hip_m``, and the other leg bends to keep its own foot. When a foot lifts, its last correction
   fades out over ``lock_release_s`` instead of letting the foot jump back by it.

5. **Acceleration aid** (:class:`AccelAid`): the root's path, twice differentiated and low-passed, is the
   body's horizontal acceleration, which the tracker takes out of every accelerometer before the fusion
   while standing feet carry the body.

The centre of mass (:func:`centre_of_mass`) is the mass-weighted mean of the segments' centres, de Leva
(1996) (docs/body.md has the table and how it maps onto these segments).

Shapes: S segments (the body model's), feet in the order ``FEET``; positions m, world frame (z up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from isptrack import kernels

G = 9.80665
FEET = ("foot_r", "foot_l")

# de Leva (1996), "Adjustments to Zatsiorsky-Seluyanov's segment inertia parameters", J. Biomech. 29(9),
# table 4, male: mass (fraction of body mass) and centre of mass (fraction of the way from our segment's
# proximal end to its distal end). Mapped onto these segments: lower trunk = LPT (omphalion to the hip
# centres, CoM 61.15 % from the omphalion); upper trunk = MPT + UPT (xiphoid taken at the segment's middle:
# 27.5 % and 74.7 %, mass-weighted 50.8 %); head = vertex to C7, 50.02 % from the vertex; hand = wrist to
# the 3rd metacarpal head, 79.0 %, taken as half our wrist-to-fingertip hand (39.5 %); the foot's CoM is
# 44.15 % of the way from heel to toe tip, half the ankle height above the sole.
MASS_FRACTION: dict[str, float] = {
    "lower_trunk": 0.1117, "upper_trunk": 0.3229, "head": 0.0694,
    "upper_arm_r": 0.0271, "upper_arm_l": 0.0271, "lower_arm_r": 0.0162, "lower_arm_l": 0.0162,
    "hand_r": 0.0061, "hand_l": 0.0061, "thigh_r": 0.1416, "thigh_l": 0.1416,
    "shank_r": 0.0433, "shank_l": 0.0433, "foot_r": 0.0137, "foot_l": 0.0137,
}
COM_FRACTION: dict[str, float] = {
    "lower_trunk": 0.3885, "upper_trunk": 0.508, "head": 0.4998,
    "upper_arm_r": 0.5772, "upper_arm_l": 0.5772, "lower_arm_r": 0.4574, "lower_arm_l": 0.4574,
    "hand_r": 0.395, "hand_l": 0.395, "thigh_r": 0.4095, "thigh_l": 0.4095,
    "shank_r": 0.4459, "shank_l": 0.4459, "foot_r": 0.4415, "foot_l": 0.4415,
}


def _unit(x: float) -> float:
    return 0.0 if x < 0.0 else 1.0 if x > 1.0 else x


def foot_points(distal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(heel, toe) in a foot's frame from its distal end (the toe, 3/4 of the foot ahead of the ankle, on
    the sole): the heel is the other quarter behind it, on the sole."""
    toe = np.asarray(distal, dtype=float)
    return np.array([0.0, -toe[1] / 3.0, toe[2]]), toe


def com_points(segments: list[str], distal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mass fractions (S,) normalised over ``segments``, each centre of mass in its segment's frame (S, 3))
    from the segments' distal ends (S, 3)."""
    m = np.array([MASS_FRACTION[s] for s in segments])
    c = np.array([COM_FRACTION[s] for s in segments])[:, None] * distal
    for i, s in enumerate(segments):
        if s.startswith("foot"):
            heel, toe = foot_points(distal[i])
            c[i] = heel + COM_FRACTION[s] * (toe - heel) + np.array([0.0, 0.0, -0.5 * toe[2]])
    return m / m.sum(), c


def _leg_ik(H: list, K: list, A: list, e: list, shift: list):
    """Two-bone IK of one leg: hip H, knee K, ankle A (3-lists, world m) moved by ``shift``; the ankle is
    to move by ``e`` (its foot's sole to its pin). Returns (the thigh's turn (3, 3), the shank's, the part
    of e - shift out of reach (3-list) or None); (None, None, None) where the leg is degenerate."""
    hk = [K[k] - H[k] for k in range(3)]
    ka = [A[k] - K[k] for k in range(3)]
    ht = [A[k] + e[k] - H[k] - shift[k] for k in range(3)]
    l1, l2, dt_ = _norm(hk), _norm(ka), _norm(ht)
    if dt_ < 1e-9 or l1 < 1e-9 or l2 < 1e-9:
        return None, None, None
    d = min(max(dt_, abs(l1 - l2) + 1e-6), l1 + l2 - 1e-6)
    u = [x / dt_ for x in ht]
    uk = u[0] * hk[0] + u[1] * hk[1] + u[2] * hk[2]
    v = [hk[k] - u[k] * uk for k in range(3)]      # the knee's side of the hip-to-target line
    nv = _norm(v)
    if nv < 1e-9:
        return None, None, None
    ca = (l1 * l1 + d * d - l2 * l2) / (2.0 * l1 * d)
    sa = math.sqrt(max(0.0, 1.0 - ca * ca))
    k2 = [l1 * (ca * u[k] + sa * v[k] / nv) for k in range(3)]          # new knee minus hip
    t2 = [d * u[k] - k2[k] for k in range(3)]                             # new ankle minus new knee
    short = [(dt_ - d) * u[k] for k in range(3)] if dt_ > d + 1e-5 else None
    return _turn(hk, k2), _turn(ka, t2), short


def _carried(w: list, pin: list, sole: list) -> list:
    """The root's offset (3-list, m) where the feet put it: each foot's pin less its sole's centre in the
    kinematics, weighted by ``w`` (2,; their sum > 0)."""
    sw = w[0] + w[1]
    return [(w[0] * (pin[0][k] - sole[0][k]) + w[1] * (pin[1][k] - sole[1][k])) / sw for k in range(3)]


def _nearest(floors: list, z: float) -> float:
    """The floor of ``floors`` (heights, m) closest to height z (m): the first of equals."""
    return min(floors, key=lambda f: abs(z - f))


def _norm(a: list) -> float:
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def _turn(a: list, b: list) -> np.ndarray:
    """The least rotation (3, 3) taking direction a to direction b (3-lists, any length): Rodrigues."""
    na, nb = _norm(a), _norm(b)
    ax, ay, az = a[0] / na, a[1] / na, a[2] / na
    bx, by, bz = b[0] / nb, b[1] / nb, b[2] / nb
    kx, ky, kz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    s, c = math.sqrt(kx * kx + ky * ky + kz * kz), ax * bx + ay * by + az * bz
    if s < 1e-12:
        return np.eye(3)
    kx, ky, kz = kx / s, ky / s, kz / s
    t = 1.0 - c
    return np.array([[c + t * kx * kx, t * kx * ky - s * kz, t * kx * kz + s * ky],
                     [t * kx * ky + s * kz, c + t * ky * ky, t * ky * kz - s * kx],
                     [t * kx * kz - s * ky, t * ky * kz + s * kx, c + t * kz * kz]])


def centre_of_mass(R_world_seg: np.ndarray, p_prox: np.ndarray, mass: np.ndarray, c_seg: np.ndarray) -> np.ndarray:
    """Centre of mass (..., 3), m, of segments with orientations R (..., S, 3, 3), proximal ends (..., S, 3),
    mass fractions (S,) and centres in their frames (S, 3) (:func:`com_points`)."""
    c = p_prox + (R_world_seg @ c_seg[:, :, None])[..., 0]
    return (mass[:, None] * c).sum(-2)


@dataclass
class LocomotionParams:
    """Tunables of contact detection, root tracking and floors (units in the names)."""

    gyr_on: float = 0.5          # rad/s: a foot turning slower than this may stand
    acc_on: float = 1.2          # m/s^2: |acc| within this of 1 g
    gyr_off: float = 1.2         # rad/s: a standing foot turning faster than this lifts
    acc_off: float = 3.0         # m/s^2
    hold_on_s: float = 0.0       # still this long (beyond one tick of samples) before it counts as down
    height_max_m: float = 0.05   # a foot's lowest point higher than this above its floor is not down
    blend_s: float = 0.10        # a new contact's weight in the root rises over this
    floor_snap_m: float = 0.05   # a touch-down this close to a known floor lands on it
    landing_snap_m: float = 0.15  # after a flight (no foot down), this close
    new_floor_s: float = 0.01    # a foot still this long is down even away from every known floor ...
    new_floor_speed: float = 0.25  # ... if the kinematics, from the feet down, see it this slow (m/s)
    flight_max_s: float = 0.6    # no foot down for longer than any jump: the root's travel glides to a stop
    glide_tau_s: float = 0.3
    vel_ticks: int = 10           # the root's velocity (the take-off's): a quadratic through this many ticks
    lock_max_m: float = 0.10      # a foot down this close to its pin is put on it by the leg's IK (0: off)
    lock_hip_m: float = 0.03      # a straight leg short of its pin moves the hips by up to this
    lock_release_s: float = 0.10  # a lifting foot's last correction fades out over this (no pop at lift-off)


# LocomotionState.sc, the scalars of the state (one float64 array, shared with kernels.locomotion): floors
# learned, root positions in the velocity's history, flights seen, time since the last foot lifted (s), the
# root's fading correction's weight, the last tick's length (s), whether each sole's world position is known
SC_FLOORS, SC_HIST, SC_FLIGHTS, SC_AIR, SC_CORR_W, SC_DT, SC_SOLE = 0, 1, 2, 3, 4, 5, 6
SC_N = 8


def _scalars() -> np.ndarray:
    sc = np.zeros(SC_N)
    sc[SC_FLOORS], sc[SC_DT] = 1.0, 0.01          # the N-pose's floor; a tick of 10 ms until the first
    return sc


@dataclass
class LocomotionState:
    """What evolves: the root's offset from its N-pose place ``root`` (3,) m and velocity ``vel`` (3,) m/s,
    per foot the contact flag, confidence, time down, time still, pin (its sole centre's world position),
    and the floors learned (heights, m; the N-pose's floor 0 first); the fading corrections of the root
    after a lift and of each foot's lock. Arrays throughout (the compiled update's arguments), the scalars
    in ``sc`` (SC_*), read through the properties below."""

    root: np.ndarray = field(default_factory=lambda: np.zeros(3))
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))
    contact: np.ndarray = field(default_factory=lambda: np.zeros(2, dtype=bool))
    conf: np.ndarray = field(default_factory=lambda: np.zeros(2))
    down_s: np.ndarray = field(default_factory=lambda: np.zeros(2))
    still_s: np.ndarray = field(default_factory=lambda: np.zeros(2))
    pin: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))
    floor: np.ndarray = field(default_factory=lambda: np.zeros(2))       # the floor each foot stands on, m
    floors_buf: np.ndarray = field(default_factory=lambda: np.zeros(16))  # the floors learned: the first
                                                                          # sc[SC_FLOORS]
    hist: np.ndarray = field(default_factory=lambda: np.zeros((10, 3)))  # the last root positions (vel_ticks
                                                                         # rows; the first sc[SC_HIST] used)
    w: np.ndarray = field(default_factory=lambda: np.zeros(2))           # each foot's weight in the root
    corr: np.ndarray = field(default_factory=lambda: np.zeros(3))        # the root's fading offset after a lift
    lock_e: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))   # each foot's last lock correction,
    lock_w: np.ndarray = field(default_factory=lambda: np.zeros(2))        # m, and its weight (fading)
    sole_w: np.ndarray = field(default_factory=lambda: np.zeros((2, 3)))   # each sole's centre in the world
                                                                           # last tick (sc[SC_SOLE + j]: known)
    sc: np.ndarray = field(default_factory=_scalars)

    @property
    def floors(self) -> list:
        """The floors learned (heights, m), in the order learned."""
        return self.floors_buf[:int(self.sc[SC_FLOORS])].tolist()

    @property
    def flights(self) -> int:
        """Flight phases seen (no foot down after one was)."""
        return int(self.sc[SC_FLIGHTS])

    @property
    def air_s(self) -> float:
        """Time since the last foot lifted, s."""
        return float(self.sc[SC_AIR])

    @property
    def dt(self) -> float:
        """The last tick's length, s."""
        return float(self.sc[SC_DT])

    @property
    def n_hist(self) -> int:
        """Root positions in the velocity's history (the first rows of ``hist``)."""
        return int(self.sc[SC_HIST])

    @n_hist.setter
    def n_hist(self, n: int) -> None:
        self.sc[SC_HIST] = n


class Locomotion:
    """Contacts, the root's position and floors (see the module's docstring) for a body model with both
    feet. ``mode``: ``"contacts"`` (the root moves through the room) or ``"fixed"`` (contacts and the
    centre of mass only; the root stays)."""

    def __init__(self, body, params: LocomotionParams | None = None, mode: str = "contacts",
                 compiled: bool | None = None):
        if mode not in ("contacts", "fixed"):
            raise ValueError(f"locomotion mode must be 'contacts' or 'fixed', not {mode!r}")
        self.p = params or LocomotionParams()
        self.mode = mode
        self.body = body
        self.feet = np.array([body.index.get(f, -1) for f in FEET])
        self.has_feet = bool((self.feet >= 0).all())
        fi = np.maximum(self.feet, 0)
        self._pts = np.array([np.stack(foot_points(body.distal[i]), -1) for i in fi])   # (2, 3, [heel, toe])
        self._fi = fi
        # the legs for the foot lock: (thigh, shank, foot) per foot, and the sole's centre in the foot's frame
        par = body.parent_idx
        legs = [(int(par[par[i]]), int(par[i]), int(i)) if i >= 0 and par[i] >= 0 and par[par[i]] >= 0 else None
                for i in self.feet]
        self._legs = legs if all(x is not None for x in legs) else None
        self._sole_l = self._pts.mean(-1).tolist()          # (2, 3)
        self.compiled = kernels.use(compiled)               # the update and the foot lock in one call each
                                                            # (kernels.loco_update, kernels.foot_lock)
        self._legs_a = np.array(self._legs if self._legs is not None else [(0, 0, 0)] * 2, dtype=np.int64)
        self._sole_a = np.ascontiguousarray(self._pts.mean(-1))
        self.locked = 0                                     # ticks on which a foot was put on its pin
        self.mass, self.c_seg = com_points(body.segments, body.distal)
        p = self.p
        self._prm = np.array([p.gyr_on, p.acc_on, p.gyr_off, p.acc_off, p.hold_on_s, p.height_max_m, p.blend_s,
                              p.floor_snap_m, p.landing_snap_m, p.new_floor_s, p.new_floor_speed, p.flight_max_s,
                              p.glide_tau_s, p.lock_release_s, float(p.vel_ticks)])   # kernels.loco_update's
        self._vw_table: tuple[float, np.ndarray] | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the root's travel and the floors (a new N-pose: the subject stands on floor 0)."""
        self.state = LocomotionState(hist=np.zeros((max(1, self.p.vel_ticks), 3)))

    def update(self, R_world_seg: np.ndarray, p_prox: np.ndarray, gyr_max: np.ndarray, acc_dev: np.ndarray,
               dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One tick: orientations (S, 3, 3), proximal ends (S, 3) with the root at its N-pose place, each
        foot pack's largest gyro rate (2,) rad/s and accelerometer departure from 1 g (2,) m/s^2 among the
        tick's samples (NaN: none), the tick's length s. Returns (the root's offset (3,) to add to every
        position, contact (2,) bool, confidence (2,)), new arrays.

        Per tick on the loop's path: compiled, one call (kernels.loco_update); else :meth:`_update`, its
        reference, in Python floats (two feet: numpy's per-call cost would be most of it)."""
        st = self.state
        st.sc[SC_DT] = dt
        if not self.has_feet:
            return st.root.copy(), st.contact.copy(), st.conf.copy()
        if self.compiled:
            if st.sc[SC_FLOORS] + 2 > len(st.floors_buf):      # room for this tick's touch-downs
                st.floors_buf = np.concatenate([st.floors_buf, np.zeros(len(st.floors_buf))])
            a = kernels.arg
            kernels.loco_update(a(R_world_seg), a(p_prox), self._fi, self._pts, a(gyr_max), a(acc_dev), float(dt),
                                self.mode == "contacts", self._prm, st.root, st.vel, st.contact, st.conf, st.down_s,
                                st.still_s, st.pin, st.floor, st.floors_buf, st.hist, st.w, st.corr, st.sole_w, st.sc,
                                self._vel_weights(dt))
        else:
            self._update(R_world_seg, p_prox, gyr_max, acc_dev, dt)
        return st.root.copy(), st.contact.copy(), st.conf.copy()

    def _update(self, R_world_seg: np.ndarray, p_prox: np.ndarray, gyr_max: np.ndarray, acc_dev: np.ndarray,
                dt: float) -> None:
        """kernels.loco_update's reference: :meth:`update` in Python floats, the state read into them and
        written back."""
        st, p = self.state, self.p
        sc = st.sc
        e = (R_world_seg[self._fi] @ self._pts + p_prox[self._fi][:, :, None]).tolist()   # (2, 3, [heel, toe])
        g, acc = gyr_max.tolist(), acc_dev.tolist()
        was = st.contact.tolist()
        any_was = was[0] or was[1]
        rx, ry, rz = st.root.tolist()
        vel = st.vel.tolist()
        if not any_was and self.mode != "fixed":          # flight: ballistic; else held by the feet below
            vx, vy, vz = vel
            rx, ry, rz = rx + vx * dt, ry + vy * dt, rz + vz * dt - 0.5 * G * dt * dt
        still_s, down_s = st.still_s.tolist(), st.down_s.tolist()
        floors, floor, pin, w_last = st.floors, st.floor.tolist(), st.pin.tolist(), st.w.tolist()
        n_floors = len(floors)
        sole_w = st.sole_w.tolist()
        known_sole = sc[SC_SOLE:SC_SOLE + 2].tolist()
        contact, conf, sole, low, z_low = [False, False], [0.0, 0.0], [None, None], [0.0, 0.0], [0.0, 0.0]
        # in the air, the ballistic height is only as good as the take-off's velocity: a still foot (which
        # free fall cannot fake: the accelerometer reads 0 g) lands within landing_snap_m of a floor
        h_max = p.height_max_m if any_was else max(p.height_max_m, p.landing_snap_m)
        for j in (0, 1):
            (hx, tx), (hy, ty), (hz, tz) = e[j]
            sole[j] = (0.5 * (hx + tx), 0.5 * (hy + ty), 0.5 * (hz + tz))   # the pinned point: the sole's centre
        # where the feet down last tick put the root now (as below; in the air, the ballistic step above):
        # each sole's world speed, so that a foot still away from every floor (a stair) is taken as down
        # only if the kinematics see it stopped too (a swing foot is never that slow)
        wl = [w_last[j] if was[j] and self.mode == "contacts" else 0.0 for j in (0, 1)]
        rw = _carried(wl, pin, sole) if wl[0] + wl[1] > 0.0 else [rx, ry, rz]
        speed = [0.0, 0.0]
        for j in (0, 1):
            w_ = [sole[j][k] + rw[k] for k in range(3)]
            o = sole_w[j]
            speed[j] = _norm([w_[k] - o[k] for k in range(3)]) / dt if known_sole[j] else 9.0
            sole_w[j] = w_
        for j in (0, 1):
            hz, tz = e[j][2]
            low[j] = min(hz, tz)                                          # the foot's lowest point
            gj, aj = g[j], acc[j]
            known = gj == gj and aj == aj                                  # NaN: no sample this tick
            moving = known and (gj > p.gyr_off or aj > p.acc_off)
            if known:       # zero-velocity detection with hysteresis; no sample: as it was
                still_s[j] = still_s[j] + dt if gj < p.gyr_on and aj < p.acc_on else 0.0
            z_low[j] = zl = low[j] + rz
            above = zl - _nearest(floors, zl)
            if was[j]:
                c = not moving
            else:           # gated by the height above the nearest floor; still for longer: down anywhere
                c = still_s[j] > p.hold_on_s and (above < h_max or (still_s[j] >= p.new_floor_s
                                                                    and speed[j] < p.new_floor_speed))
            if c:           # confidence: how far below the thresholds, and how close to the floor
                q = min(_unit((p.gyr_off - (gj if gj == gj else 9.0)) / (p.gyr_off - p.gyr_on)),
                        _unit((p.acc_off - (aj if aj == aj else 99.0)) / (p.acc_off - p.acc_on)))
                conf[j] = max(q * _unit(1.0 - above / (2 * p.height_max_m)), 0.05)
            contact[j] = c
        snap = p.floor_snap_m if any_was else p.landing_snap_m   # a landing: the flight's drift too
        landed = False
        for j in (0, 1):
            if contact[j] and not was[j]:                 # touch-down: the sole lands on a floor
                landed = True
                fl = _nearest(floors, z_low[j])
                if abs(z_low[j] - fl) > snap:
                    fl = z_low[j]
                    floors.append(fl)
                floor[j] = fl
                pin[j] = [sole[j][0] + rx, sole[j][1] + ry, fl + (sole[j][2] - low[j])]
                down_s[j] = 0.0
            down_s[j] = down_s[j] + dt if contact[j] else 0.0
        corr, corr_w = st.corr.tolist(), float(sc[SC_CORR_W])
        hist = st.hist[:int(sc[SC_HIST])].tolist()
        hist_in = len(hist)
        corr_in = corr
        if self.mode == "contacts" and (contact[0] or contact[1]):
            w = [conf[j] * min(1.0, max(0.05, down_s[j] / p.blend_s)) if contact[j] else 0.0 for j in (0, 1)]
            rx, ry, rz = _carried(w, pin, sole)
            lifted = [was[j] and not contact[j] and w_last[j] > 0.0 for j in (0, 1)]
            if (lifted[0] or lifted[1]) and p.lock_release_s > 0.0:
                # a foot lifted while the other stands: the root would jump by the lifted foot's share of
                # the feet's disagreement; that jump fades out over lock_release_s instead
                old = _carried(w_last, pin, sole)
                corr = [corr[k] * corr_w + old[k] - (rx, ry, rz)[k] for k in range(3)]
                corr_w = 1.0
            if corr_w > 0.0:
                corr_w = max(0.0, corr_w - dt / p.lock_release_s)
                rx, ry, rz = rx + corr[0] * corr_w, ry + corr[1] * corr_w, rz + corr[2] * corr_w
            w_last = w
            hist.append([rx, ry, rz])
            if len(hist) > p.vel_ticks:
                del hist[0]
            vel = self._velocity(hist, dt).tolist()
        elif self.mode == "contacts":
            w_last, corr_w = [0.0, 0.0], 0.0
            if any_was:     # take-off: this tick is the flight's first (the ballistic step above waited on it)
                sc[SC_FLIGHTS] += 1
                sc[SC_AIR] = 0.0
                vx, vy, vz = vel
                rx, ry, rz = rx + vx * dt, ry + vy * dt, rz + vz * dt - 0.5 * G * dt * dt
            sc[SC_AIR] += dt
            vel[2] -= G * dt
            hist = []
            # no foot goes through the floor it left (feet that never stand still, a shuffle, must not
            # make the body fall), and a "flight" longer than any jump glides to a stop
            below = max(floor[0], floor[1]) - (min(low) + rz)
            if below > 0:
                rz += below
                vel[2] = max(vel[2], 0.0)
            if sc[SC_AIR] > p.flight_max_s:
                f = math.exp(-dt / p.glide_tau_s)
                vel[0], vel[1] = vel[0] * f, vel[1] * f
        # written back (what may have changed: numpy's assignment from lists costs 1-2 us each)
        st.root[:], st.vel[:], st.contact[:], st.conf[:] = (rx, ry, rz), vel, contact, conf
        st.still_s[:], st.down_s[:], st.w[:], sc[SC_CORR_W] = still_s, down_s, w_last, corr_w
        if landed:
            st.floor[:], st.pin[:] = floor, pin
        if corr is not corr_in:
            st.corr[:] = corr
        if len(floors) != n_floors:                      # a new floor this tick
            if len(floors) > len(st.floors_buf):
                st.floors_buf = np.concatenate([st.floors_buf, np.zeros(len(st.floors_buf))])
            st.floors_buf[:len(floors)], sc[SC_FLOORS] = floors, len(floors)
        if hist and (len(hist) != hist_in or len(hist) == p.vel_ticks):   # a position added
            st.hist[:len(hist)] = hist
        sc[SC_HIST] = len(hist)
        st.sole_w[:] = sole_w
        sc[SC_SOLE:SC_SOLE + 2] = 1.0

    def _vel_weights(self, dt: float) -> np.ndarray:
        """The velocity fit's slope weights for this tick's length (:meth:`_velocity`): row n for n positions,
        (vel_ticks + 1, vel_ticks), rows below 3 zero; once per tick length."""
        t = self._vw_table
        if t is None or t[0] != dt:
            n_max = max(1, self.p.vel_ticks)
            W = np.zeros((n_max + 1, n_max))
            for n in range(3, n_max + 1):
                W[n, :n] = self._weights(n, dt)
            t = self._vw_table = (dt, W)
        return t[1]

    _VW: dict = {}

    @classmethod
    def _velocity(cls, hist: list, dt: float) -> np.ndarray:
        """The velocity at the newest of ``hist`` (positions dt apart): the slope of the least-squares
        quadratic through them (no lag when the root accelerates steadily, as in a jump's push)."""
        n = len(hist)
        if n < 3:
            return (np.subtract(hist[-1], hist[0]) / (dt * (n - 1))) if n > 1 else np.zeros(3)
        return cls._weights(n, dt) @ np.array(hist)

    @classmethod
    def _weights(cls, n: int, dt: float) -> np.ndarray:
        """The least-squares quadratic's slope weights (n,) at the newest of n positions dt apart."""
        w = cls._VW.get((n, dt))
        if w is None:                     # once per length and tick
            t = (np.arange(n) - (n - 1)) * dt
            w = cls._VW[(n, dt)] = np.linalg.pinv(np.stack([np.ones(n), t, t * t], -1))[1]
        return w

    def lock(self, R_world_seg: np.ndarray, p_prox: np.ndarray) -> tuple[np.ndarray, list] | None:
        """The foot lock (module docstring, 4): orientations (S, 3, 3) and proximal ends (S, 3) in the
        world (the root's offset added) of this tick. Returns (the orientations with each locked leg's
        thigh and shank turned, a new array; the body's shift (3,) m, nonzero where a straight leg could not
        reach its pin: the hips move towards it by up to ``lock_hip_m``, the other leg bends), or None when
        no foot needs it (no contact, off, or too far). Compiled: one call (kernels.foot_lock); else in
        Python floats (two legs of 3-vectors: numpy's per-call cost would be nearly all of it), the kernel's
        reference."""
        st, p = self.state, self.p
        if (self._legs is None or p.lock_max_m <= 0.0 or self.mode != "contacts"
                or not (st.contact.any() or st.lock_w[0] > 0.0 or st.lock_w[1] > 0.0)):
            return None
        if self.compiled:
            a = kernels.arg
            out, sh = np.empty(R_world_seg.shape), np.empty(3)
            if not kernels.foot_lock(a(R_world_seg), a(p_prox), self._legs_a, self._sole_a, a(st.pin),
                                     a(st.contact, np.bool_), st.lock_e, st.lock_w, float(st.dt), float(p.lock_max_m),
                                     float(p.lock_release_s), float(p.lock_hip_m), out, sh):
                return None
            self.locked += 1
            return out, sh.tolist()
        lw, lock_e = st.lock_w.tolist(), st.lock_e.tolist()
        try:
            return self._lock(R_world_seg, p_prox, lw, lock_e)
        finally:
            st.lock_w[:], st.lock_e[:] = lw, lock_e

    def _lock(self, R_world_seg: np.ndarray, p_prox: np.ndarray, lw: list, lock_e: list):
        """:meth:`lock`'s Python reference past its early exits, the lock's state in lists lw, lock_e."""
        st, p = self.state, self.p
        contact = st.contact.tolist()
        legs = []
        for j in (0, 1):
            th, sh, ft = self._legs[j]
            A = p_prox[ft].tolist()
            if contact[j]:
                Rf = R_world_seg[ft].tolist()
                so = self._sole_l[j]
                pin = st.pin[j].tolist()
                e = [pin[k] - (A[k] + Rf[k][0] * so[0] + Rf[k][1] * so[1] + Rf[k][2] * so[2]) for k in range(3)]
                n = _norm(e)
                if n > p.lock_max_m:
                    lw[j] = 0.0
                    continue
                lock_e[j], lw[j] = e, 1.0
            elif lw[j] > 0.0:       # lifted: the last correction fades out
                lw[j] = max(0.0, lw[j] - st.dt / max(p.lock_release_s, 1e-9))
                e = [x * lw[j] for x in lock_e[j]]
                n = _norm(e)
            else:
                continue
            if n >= 1e-4:
                legs.append((th, sh, p_prox[th].tolist(), p_prox[sh].tolist(), A, e))
        if not legs:
            return None
        shift = [0.0, 0.0, 0.0]
        turns = [_leg_ik(*leg[2:], shift) for leg in legs]
        short = [t[2] for t in turns if t[2] is not None]
        if len(short) == 1 and p.lock_hip_m > 0.0:     # one straight leg: the hips go towards its pin
            n = _norm(short[0])
            shift = [x * min(1.0, p.lock_hip_m / n) for x in short[0]] if n > 1e-9 else shift
            turns = [_leg_ik(*leg[2:], shift) for leg in legs]
        out = R_world_seg.copy()
        for (th, sh, *_), (r_th, r_sh, _) in zip(legs, turns):
            if r_th is not None:
                out[th] = r_th @ R_world_seg[th]
                out[sh] = r_sh @ R_world_seg[sh]
        self.locked += 1
        return out, shift


    def com(self, R_world_seg: np.ndarray, p_prox: np.ndarray) -> np.ndarray:
        """The centre of mass (3,) m of a pose."""
        if self.compiled:                       # kernels.com: centre_of_mass, its reference
            out = np.empty(3)
            a = kernels.arg
            kernels.com(a(R_world_seg), a(p_prox), self.mass, self.c_seg, out)
            return out
        return centre_of_mass(R_world_seg, p_prox, self.mass, self.c_seg)


@dataclass
class AccelAidParams:
    """Tunables of :class:`AccelAid` (units in the names)."""

    vel_tau_s: float = 0.10        # the root's velocity low-passed over this ...
    acc_tau_s: float = 0.15        # ... and its acceleration over this
    stance_s: float = 0.15         # a tick counts as carried when a foot has stood this long
    share_tau_s: float = 0.5       # memory of the share of carried ticks ...
    share_on: float = 0.8          # ... which must be above this for any of the aid, above on + ramp for all
    share_ramp: float = 0.15
    jump_m: float = 0.2            # a root that moves this far in a tick was moved (a new N-pose): start again


class AccelAid:
    """The body's horizontal acceleration (world, m/s^2) from the root's path through the room, for the
    tracker to take out of every accelerometer before the fusion (``body.accel_aid``, docs/body.md): the
    packs' 2.5 s accelerometer low-pass lets the whole body's slow acceleration (a turn) through as tilt,
    and the path the feet carry measures it. Its ``weight`` (0..1) follows the share of recent ticks carried
    by a foot that has stood ``stance_s``, and is 0 on a tick without one: sitting, crawling or feet that
    slide give no path to trust. Per tick in Python floats (one 3-vector)."""

    def __init__(self, params: AccelAidParams | None = None):
        self.p = params or AccelAidParams()
        self.share = 1.0                       # of recent ticks carried by a standing foot (the N-pose stands)
        self.weight = 0.0                      # how much of the acceleration is taken out, 0..1
        self.reset()

    def reset(self) -> None:
        """Forget the path (not the share of carried ticks)."""
        self.root: list | None = None          # the root's position last tick, m
        self.vel = [0.0, 0.0, 0.0]             # its low-passed velocity, m/s
        self.acc = [0.0, 0.0, 0.0]             # its low-passed horizontal acceleration, m/s^2 (z: 0)

    def update(self, lo: Locomotion, calibrated: bool, dt: float) -> None:
        """After the locomotion's update of a tick of ``dt`` s."""
        p, st = self.p, lo.state
        c0, c1 = st.contact.tolist()
        if not calibrated or lo.mode != "contacts" or (not (c0 or c1) and st.air_s > lo.p.flight_max_s):
            self.reset()                        # no path to trust (a glide), or none at all
            self.weight = 0.0
            return
        stance = max(st.down_s.tolist()) >= p.stance_s
        self.share += min(1.0, dt / p.share_tau_s) * (float(stance) - self.share)
        self.weight = min(1.0, max(0.0, (self.share - p.share_on) / p.share_ramp)) if stance else 0.0
        root = st.root.tolist()
        old = self.root
        if old is not None and max(abs(root[k] - old[k]) for k in range(3)) > p.jump_m:
            self.vel, self.acc, old = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], None
        if old is not None:
            av, aa = min(1.0, dt / p.vel_tau_s), min(1.0, dt / p.acc_tau_s)
            for k in (0, 1):
                v0 = self.vel[k]
                self.vel[k] = v0 + av * ((root[k] - old[k]) / dt - v0)
                self.acc[k] += aa * ((self.vel[k] - v0) / dt - self.acc[k])
        self.root = root

    def applied(self) -> list:
        """What to take out this tick: the acceleration times its weight (world, m/s^2)."""
        w = self.weight
        return [self.acc[0] * w, self.acc[1] * w, 0.0]
