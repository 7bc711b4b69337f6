"""The 15-segment Hanavan body model: skeleton tree, joint axis-angle pairs, forward kinematics, limits,
and N-pose calibration of the sensors on the body (paper sections III.A and III.C, eqs. 3-4, 11-13).

Segment frames: in the N-pose every segment frame is the body frame, x to the subject's right, y
forward, z up. A segment's origin is its proximal joint (the joint towards the root of the tree; the
lower trunk's origin is the midpoint between the hip joints). ``R_world_seg`` arrays are (S, 3, 3).

Forward kinematics multiplies the local transfer matrices of eq. (11), A = [R_parent_child, offset; 0 1],
along the tree (eq. 12); it is done as the equivalent rotation-and-offset recursion, one numpy call per
tree level, batched over every segment of that level.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from isptrack import kernels
from isptrack import rotations as rot

SEGMENTS: tuple[str, ...] = (
    "lower_trunk", "upper_trunk", "head",
    "upper_arm_r", "lower_arm_r", "hand_r",
    "upper_arm_l", "lower_arm_l", "hand_l",
    "thigh_r", "shank_r", "foot_r",
    "thigh_l", "shank_l", "foot_l",
)
PARENT: dict[str, str | None] = {
    "lower_trunk": None, "upper_trunk": "lower_trunk", "head": "upper_trunk",
    "upper_arm_r": "upper_trunk", "lower_arm_r": "upper_arm_r", "hand_r": "lower_arm_r",
    "upper_arm_l": "upper_trunk", "lower_arm_l": "upper_arm_l", "hand_l": "lower_arm_l",
    "thigh_r": "lower_trunk", "shank_r": "thigh_r", "foot_r": "shank_r",
    "thigh_l": "lower_trunk", "shank_l": "thigh_l", "foot_l": "shank_l",
}
JOINT_OF: dict[str, str] = {  # child segment -> the joint at its proximal end
    "upper_trunk": "lumbar", "head": "neck",
    "upper_arm_r": "shoulder_r", "lower_arm_r": "elbow_r", "hand_r": "wrist_r",
    "upper_arm_l": "shoulder_l", "lower_arm_l": "elbow_l", "hand_l": "wrist_l",
    "thigh_r": "hip_r", "shank_r": "knee_r", "foot_r": "ankle_r",
    "thigh_l": "hip_l", "shank_l": "knee_l", "foot_l": "ankle_l",
}

# Anatomical limits: (max swing, min twist, max twist) in degrees, twist about the child's long (z) axis.
# Ranges of motion after the AAOS tables (Greene & Heckman, "The Clinical Measurement of Joint Motion",
# 1994), rounded outwards so that ordinary motion is never flagged.
JOINT_LIMITS_DEG: dict[str, tuple[float, float, float]] = {
    "lumbar": (60, -45, 45), "neck": (80, -85, 85),
    "shoulder_r": (180, -100, 100), "shoulder_l": (180, -100, 100),
    "elbow_r": (155, -95, 95), "elbow_l": (155, -95, 95),
    "wrist_r": (90, -30, 30), "wrist_l": (90, -30, 30),
    "hip_r": (130, -50, 50), "hip_l": (130, -50, 50),
    "knee_r": (150, -40, 40), "knee_l": (150, -40, 40),
    "ankle_r": (60, -35, 35), "ankle_l": (60, -35, 35),
}


def anthropometric_lengths(height_m: float) -> dict[str, float]:
    """Segment lengths (m) from body height: Drillis & Contini (1966) as tabulated by Winter,
    "Biomechanics and Motor Control of Human Movement", 4th ed. (2009), fig. 4.1."""
    H = float(height_m)
    return {
        "lower_trunk": 0.100 * H,   # hip centres (0.530 H) to lumbar joint (~0.630 H)
        "upper_trunk": 0.188 * H,   # lumbar joint to shoulder level (0.818 H)
        "head": 0.182 * H,          # shoulder level to vertex
        "upper_arm_r": 0.186 * H, "upper_arm_l": 0.186 * H,
        "lower_arm_r": 0.146 * H, "lower_arm_l": 0.146 * H,
        "hand_r": 0.108 * H, "hand_l": 0.108 * H,
        "thigh_r": 0.245 * H, "thigh_l": 0.245 * H,
        "shank_r": 0.246 * H, "shank_l": 0.246 * H,
        "foot_r": 0.152 * H, "foot_l": 0.152 * H,
    }


# The tape measurements a person takes (Xsens MVN's body dimensions), m; every one optional.
DIMENSIONS: dict[str, str] = {
    "foot_length": "heel to toe tip",
    "shoulder_height": "floor to the acromion, standing",
    "shoulder_width": "acromion to acromion",
    "elbow_span": "elbow to elbow, arms straight out to the sides (T-pose)",
    "wrist_span": "wrist to wrist in the T-pose",
    "arm_span": "fingertip to fingertip in the T-pose",
    "hip_height": "floor to the greater trochanter (the hip joint), standing",
    "hip_width": "pelvis width, iliac spine to iliac spine",
    "knee_height": "floor to the lateral knee joint line",
    "ankle_height": "floor to the lateral malleolus",
    "sole": "shoe sole thickness: every height above is barefoot, the sole lifts them all",
    "neck": "neck joint (C7) above the shoulder line",
}


@dataclass
class Geometry:
    """Per-segment geometry in N-pose segment frames, m.

    ``offset[name]``: the segment's origin (proximal joint) in its parent's frame; for the root, its
    origin in the world. ``distal[name]``: the segment's distal end in its own frame.
    """

    offset: dict[str, np.ndarray]
    distal: dict[str, np.ndarray]

    @classmethod
    def from_height(cls, height_m: float = 1.75, lengths: dict[str, float] | None = None,
                    shoulder_half_width_m: float | None = None, hip_half_width_m: float | None = None,
                    ) -> "Geometry":
        """The anthropometric model of a body ``height_m`` tall (docs/body.md); ``lengths`` override
        segments' lengths."""
        return cls.from_dimensions(height_m, lengths=lengths, shoulder_half_width_m=shoulder_half_width_m,
                                   hip_half_width_m=hip_half_width_m)

    @classmethod
    def from_dimensions(cls, height_m: float = 1.75, dimensions: dict[str, float] | None = None,
                        lengths: dict[str, float] | None = None,
                        offsets: dict[str, tuple[float, float, float]] | None = None,
                        shoulder_half_width_m: float | None = None, hip_half_width_m: float | None = None,
                        ) -> "Geometry":
        """The geometry of a body from its height and any of the tape measurements of :data:`DIMENSIONS`
        (m); what is not measured comes from the anthropometric ratios of body height. Then ``lengths``
        (per segment, m) and ``offsets`` (a segment's proximal joint in its parent's frame, [x, y, z] m)
        override what was derived. Raises ValueError for an unknown name or measurements that contradict
        each other (a knee above the hip)."""
        H = float(height_m)
        d = dict(dimensions or {})
        unknown = set(d) - set(DIMENSIONS)
        if unknown:
            raise ValueError(f"unknown body dimensions {sorted(unknown)} (known: {', '.join(DIMENSIONS)})")
        L = anthropometric_lengths(H)
        sole = d.get("sole", 0.0)
        ankle_h = d.get("ankle_height", 0.039 * H) + sole
        hip_h = d.get("hip_height", 0.530 * H) + sole
        knee_h = d.get("knee_height", ankle_h - sole + L["shank_r"]) + sole
        if "knee_height" in d or "hip_height" in d or "ankle_height" in d:
            if not ankle_h < knee_h < hip_h:
                raise ValueError(f"ankle ({ankle_h:.3f}), knee ({knee_h:.3f}) and hip ({hip_h:.3f}) heights "
                                 "must increase")
            if "knee_height" not in d:     # split the leg as the ratios do
                leg = hip_h - ankle_h
                knee_h = ankle_h + leg * L["shank_r"] / (L["shank_r"] + L["thigh_r"])
            for sd in "rl":
                L[f"thigh_{sd}"] = hip_h - knee_h
                L[f"shank_{sd}"] = knee_h - ankle_h
        neck = d.get("neck", 0.0)
        if "shoulder_height" in d:
            trunk = d["shoulder_height"] + sole - hip_h
            if trunk <= 0.05:
                raise ValueError("shoulder_height must be well above hip_height")
            f = L["lower_trunk"] / (L["lower_trunk"] + L["upper_trunk"])
            L["lower_trunk"], L["upper_trunk"] = f * trunk, (1 - f) * trunk
        elif "hip_height" in d:            # keep the shoulders where the ratios put them
            trunk = 0.818 * H + sole - hip_h
            f = L["lower_trunk"] / (L["lower_trunk"] + L["upper_trunk"])
            L["lower_trunk"], L["upper_trunk"] = f * trunk, (1 - f) * trunk
        shoulder_h = hip_h + L["lower_trunk"] + L["upper_trunk"]
        L["head"] = H + sole - shoulder_h - neck
        sw = d.get("shoulder_width", 0.259 * H) / 2
        for key, inner, seg in (("elbow_span", 2 * sw, "upper_arm"), ("wrist_span", None, "lower_arm"),
                                ("arm_span", None, "hand")):
            if key in d:
                if inner is None:
                    inner = {"lower_arm": d.get("elbow_span", 2 * (sw + L["upper_arm_r"])),
                             "hand": d.get("wrist_span", 2 * (sw + L["upper_arm_r"] + L["lower_arm_r"]))}[seg]
                half = (d[key] - inner) / 2
                if half <= 0.02:
                    raise ValueError(f"{key} ({d[key]:.3f} m) must exceed the span inside it ({inner:.3f} m)")
                L[f"{seg}_r"] = L[f"{seg}_l"] = half
        if "foot_length" in d:
            L["foot_r"] = L["foot_l"] = d["foot_length"]
        L.update(lengths or {})
        if shoulder_half_width_m is not None:
            sw = shoulder_half_width_m
        hw = d.get("hip_width", 0.191 * H) / 4 if hip_half_width_m is None else hip_half_width_m
        v = lambda x, y, z: np.array([x, y, z], dtype=float)  # noqa: E731
        off = {
            "lower_trunk": v(0, 0, hip_h if "hip_height" in d else 0.530 * H + sole),
            "upper_trunk": v(0, 0, L["lower_trunk"]),
            "head": v(0, 0, L["upper_trunk"] + neck),
            "upper_arm_r": v(sw, 0, L["upper_trunk"]), "upper_arm_l": v(-sw, 0, L["upper_trunk"]),
            "lower_arm_r": v(0, 0, -L["upper_arm_r"]), "lower_arm_l": v(0, 0, -L["upper_arm_l"]),
            "hand_r": v(0, 0, -L["lower_arm_r"]), "hand_l": v(0, 0, -L["lower_arm_l"]),
            "thigh_r": v(hw, 0, 0), "thigh_l": v(-hw, 0, 0),
            "shank_r": v(0, 0, -L["thigh_r"]), "shank_l": v(0, 0, -L["thigh_l"]),
            "foot_r": v(0, 0, -L["shank_r"]), "foot_l": v(0, 0, -L["shank_l"]),
        }
        dist = {
            "lower_trunk": v(0, 0, L["lower_trunk"]), "upper_trunk": v(0, 0, L["upper_trunk"]),
            "head": v(0, 0, L["head"]),
            "foot_r": v(0, 0.75 * L["foot_r"], -ankle_h), "foot_l": v(0, 0.75 * L["foot_l"], -ankle_h),
        }
        for s in ("upper_arm_r", "upper_arm_l", "lower_arm_r", "lower_arm_l", "hand_r", "hand_l",
                  "thigh_r", "thigh_l", "shank_r", "shank_l"):
            dist[s] = v(0, 0, -L[s])
        for s, o in (offsets or {}).items():
            if s not in off:
                raise ValueError(f"unknown segment {s!r} in offsets")
            off[s] = v(*o)
        return cls(off, dist)

    def npose_positions(self, distal: bool = False) -> dict[str, np.ndarray]:
        """Each segment's proximal joint (``distal``: its distal end) in the N-pose, world, m (facing north,
        the hips' midpoint above the origin)."""
        return _npose_positions(self, distal)

    def describe(self) -> list[dict]:
        """The model as rows: segment, parent, joint, proximal offset in the parent's frame, distal end,
        length, and the N-pose height of the proximal joint, m."""
        home = _npose_positions(self)
        return [{"segment": s, "parent": PARENT[s], "joint": JOINT_OF.get(s, "root"),
                 "offset_m": self.offset[s].round(4).tolist(), "distal_m": self.distal[s].round(4).tolist(),
                 "length_m": round(float(np.linalg.norm(self.distal[s])), 4),
                 "height_m": round(float(home[s][2]), 4)} for s in SEGMENTS]


@dataclass
class Pose:
    """What the body model makes of one instant. S segments, J joints (model order)."""

    R_world_seg: np.ndarray   # (S, 3, 3)
    quat: np.ndarray          # (S, 4) [w, x, y, z], segment to world
    p_prox: np.ndarray        # (S, 3) world position of each segment's proximal end, m
    p_dist: np.ndarray        # (S, 3) world position of each segment's distal end, m
    joint_angle: np.ndarray   # (J,) theta in [0, pi], rad
    joint_axis: np.ndarray    # (J, 3) unit axis in the parent frame
    joint_swing: np.ndarray   # (J,) rad
    joint_twist: np.ndarray   # (J,) rad
    joint_limit: np.ndarray   # (J,) bool: past an anatomical limit


class BodyModel:
    """A connected subset of the 15-segment tree with its geometry.

    ``segments`` may be any connected subset (the upper body, one arm); its root is ``root`` when given
    and present (``foot_l``/``foot_r`` pin that foot's sole instead of the pelvis), else the segment
    whose parent is missing.
    """

    def __init__(self, segments: list[str] | tuple[str, ...] = SEGMENTS, geometry: Geometry | None = None,
                 root: str = "lower_trunk", anchor: str = "fixed", clamp: bool = False,
                 compiled: bool | None = None):
        segs = [s for s in SEGMENTS if s in set(segments)]
        unknown = set(segments) - set(SEGMENTS)
        if unknown:
            raise ValueError(f"unknown segments: {sorted(unknown)}")
        tops = [s for s in segs if PARENT[s] not in segs]
        if len(tops) != 1:
            raise ValueError(f"segments {segs} are not one connected tree (tops: {tops})")
        self.segments = segs
        self.top = tops[0]
        self.index = {s: i for i, s in enumerate(segs)}
        self.geometry = geometry or Geometry.from_height()
        self.pin = root if root in ("foot_l", "foot_r") and root in segs else None
        self.anchor = anchor
        self.clamp = clamp
        # the compiled pose (isptrack.kernels) or the numpy reference, chosen once (it has no clamp)
        self.compiled = kernels.use(compiled) and not clamp
        self.parent_idx = np.array([self.index.get(PARENT[s], -1) for s in segs])
        self.joint_child = np.array([i for i, s in enumerate(segs) if s != self.top], dtype=int)
        self.joint_parent = self.parent_idx[self.joint_child]
        self.joints = [JOINT_OF[segs[i]] for i in self.joint_child]
        self.offset = np.array([self.geometry.offset[s] for s in segs])
        self.distal = np.array([self.geometry.distal[s] for s in segs])
        self.root_pos = self.geometry.offset[self.top].copy()
        if self.top != "lower_trunk":  # a partial body: its top segment at its N-pose height
            self.root_pos = _npose_positions(self.geometry)[self.top]
        lim = np.array([JOINT_LIMITS_DEG[j] for j in self.joints], dtype=float).reshape(-1, 3)
        self.limit_swing = np.radians(lim[:, 0])
        self.limit_twist = np.radians(lim[:, 1:])
        depth = np.zeros(len(segs), dtype=int)
        for i in range(len(segs)):
            p = self.parent_idx[i]
            depth[i] = 0 if p < 0 else depth[p] + 1
        self.levels = [np.flatnonzero(depth == d) for d in range(1, depth.max() + 1)]
        # forward kinematics in one product: prox = root + A v, v_j = R_parent(j) offset_j, with A[i, j] = 1
        # where j is i or one of its ancestors below the top
        self._chain = np.zeros((len(segs), len(segs)))
        for i in range(len(segs)):
            j = i
            while self.parent_idx[j] >= 0:
                self._chain[i, j] = 1.0
                j = self.parent_idx[j]
        self._par0 = np.maximum(self.parent_idx, 0)
        self._offset_col = np.where((self.parent_idx >= 0)[:, None], self.offset, 0.0)[:, :, None]
        self._distal_col = self.distal[:, :, None]
        # for the compiled pose: segments parents first, and the twist limits as contiguous arrays
        self._order = np.argsort(depth, kind="stable").astype(np.int64)
        self._lim_lo = np.ascontiguousarray(self.limit_twist[:, 0])
        self._lim_hi = np.ascontiguousarray(self.limit_twist[:, 1])
        jidx = {c: j for j, c in enumerate(self.joint_child)}
        self.level_joints = [np.array([jidx[i] for i in lev]) for lev in self.levels]
        self._anchor_state: tuple[int, np.ndarray] | None = None

    def joint_angles(self, R_world_seg: np.ndarray, q_world_seg: np.ndarray | None = None):
        """Joint rotations R_parent_child = R_wp^T R_wc as (quaternion (J,4), axis (J,3) in the parent
        frame, theta (J,)); ``q_world_seg`` (S, 4), the segments' quaternions, if already known."""
        q = rot.quat_from_matrix(R_world_seg) if q_world_seg is None else q_world_seg
        q_pc = rot.quat_mul(rot.quat_conj(q[self.joint_parent]), q[self.joint_child])
        axis, theta = rot.axis_angle_from_quat(q_pc)
        return q_pc, axis, theta

    def positions(self, R_world_seg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forward kinematics (eqs. 11-12): world positions (S, 3) of proximal and distal ends."""
        v = (R_world_seg[self._par0] @ self._offset_col)[:, :, 0]        # each segment's offset, in world
        prox = self.root_pos + self._chain @ v
        dist = prox + (R_world_seg @ self._distal_col)[:, :, 0]
        if self.pin is not None or self.anchor == "stance_foot":
            shift = self._anchor_shift(prox, dist)
            prox += shift
            dist += shift
        return prox, dist

    def _anchor_shift(self, prox: np.ndarray, dist: np.ndarray) -> np.ndarray:
        feet = [self.index[f] for f in ("foot_l", "foot_r") if f in self.index]
        if not feet:
            return np.zeros(3)
        if self.pin is not None and self.anchor != "stance_foot":
            i = self.index[self.pin]
            home = _npose_positions(self.geometry, distal=True)[self.pin]
            return home - dist[i]
        # stance foot: the one whose ankle is lower (1 cm hysteresis); it stays where it is on the floor
        if self._anchor_state is None:
            low = feet[int(np.argmin(prox[feet, 2]))]
            self._anchor_state = (low, prox[low].copy())
        held, where = self._anchor_state
        shift = where - prox[held]
        other = feet[0] if feet[-1] == held else feet[-1]
        if other != held and prox[other, 2] < prox[held, 2] - 0.01:
            self._anchor_state = (other, prox[other] + shift)
        shift[2] = 0.0
        return shift

    def clamp_to_limits(self, R_world_seg: np.ndarray) -> np.ndarray:
        """Orientations with every joint brought back inside its limits (swing scaled down to the limit,
        twist clipped), tree level by tree level, so a clamped parent carries its children along."""
        R = R_world_seg.copy()
        for lev, js in zip(self.levels, self.level_joints):
            par = self.parent_idx[lev]
            # the measured joint rotation, applied (clamped) to the possibly clamped parent
            q = rot.quat_from_matrix(np.swapaxes(R_world_seg[par], -1, -2) @ R_world_seg[lev])
            w, z = q[:, 0], q[:, 3]
            n = np.sqrt(w * w + z * z)
            ok = n > 1e-9
            q_tw = np.where(ok[:, None], np.stack([w, 0 * w, 0 * w, z], -1) / np.where(ok, n, 1)[:, None],
                            np.array([1.0, 0, 0, 0]))
            q_sw = rot.quat_mul(q, rot.quat_conj(q_tw))                 # q = q_swing * q_twist
            twist = np.clip((2 * np.arctan2(q_tw[:, 3], q_tw[:, 0]) + np.pi) % (2 * np.pi) - np.pi,
                            self.limit_twist[js, 0], self.limit_twist[js, 1])
            sw_axis, sw = rot.axis_angle_from_quat(q_sw)
            sw = np.minimum(sw, self.limit_swing[js])
            qc = rot.quat_mul(rot.quat_from_axis_angle(sw_axis, sw),
                              rot.quat_from_axis_angle(np.array([0.0, 0.0, 1.0]), twist))
            R[lev] = R[par] @ rot.matrix_from_quat(qc)
        return R

    def pose(self, R_world_seg: np.ndarray) -> Pose:
        """Joint angles, limits and positions of every segment from their orientations (S, 3, 3).
        ``limit`` flags the joints past their limits as measured; with ``clamp`` the pose is clamped."""
        if self.compiled:
            return self._pose_compiled(R_world_seg)
        q = rot.quat_from_matrix(R_world_seg)
        q_pc, axis, theta = self.joint_angles(R_world_seg, q)
        swing, twist = rot.swing_twist_z(q_pc)
        limit = (swing > self.limit_swing) | (twist < self.limit_twist[:, 0]) | (twist > self.limit_twist[:, 1])
        if self.clamp and limit.any():
            R_world_seg = self.clamp_to_limits(R_world_seg)
            q = rot.quat_from_matrix(R_world_seg)
            q_pc, axis, theta = self.joint_angles(R_world_seg, q)
        prox, dist = self.positions(R_world_seg)
        return Pose(R_world_seg, q, prox, dist, theta, axis, swing, twist, limit)


    def _pose_compiled(self, R_world_seg: np.ndarray) -> Pose:
        """:meth:`pose` in one compiled call (isptrack.kernels; the numpy code above is its reference)."""
        S, J = len(self.segments), len(self.joints)
        R = kernels.arg(R_world_seg)
        q, q_pc, axis = np.empty((S, 4)), np.empty((J, 4)), np.empty((J, 3))
        theta, swing, twist = np.empty(J), np.empty(J), np.empty(J)
        limit = np.empty(J, dtype=np.bool_)
        prox, dist = np.empty((S, 3)), np.empty((S, 3))
        kernels.pose(R, self.joint_parent, self.joint_child, self._order, self.parent_idx, self.offset,
                     self.distal, self.root_pos, self.limit_swing, self._lim_lo, self._lim_hi,
                     q, q_pc, axis, theta, swing, twist, limit, prox, dist)
        if self.pin is not None or self.anchor == "stance_foot":
            shift = self._anchor_shift(prox, dist)
            prox += shift
            dist += shift
        return Pose(R, q, prox, dist, theta, axis, swing, twist, limit)


def _npose_positions(geom: Geometry, distal: bool = False) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for s in SEGMENTS:
        p = PARENT[s]
        out[s] = geom.offset[s].copy() if p is None else out[p] + geom.offset[s]
    if distal:
        return {s: out[s] + geom.distal[s] for s in SEGMENTS}
    return out


# --- calibration of the sensors on the body ---------------------------------------------------------

class CalibrationError(ValueError):
    """An N-pose calibration that cannot be trusted; the message says why."""


@dataclass
class MountCalibration:
    """Per-segment mounting rotations R_sensor_segment and the subject's heading at calibration.

    ``R_sensor_seg`` and ``heading_rad`` are what is applied. A functional calibration (from motion,
    isptrack.functional) refines the N-pose's: ``npose_R_sensor_seg`` and ``npose_heading_rad`` keep the
    N-pose's own, ``functional`` the refinement's result (JSON-able) and ``confidence`` (S,) how far each
    segment's turn about its long axis is confirmed by motion (0: N-pose only, 1: fully)."""

    segments: list[str]
    R_sensor_seg: np.ndarray       # (S, 3, 3)
    heading_rad: float
    residual_deg: dict[str, float] = field(default_factory=dict)
    npose_R_sensor_seg: np.ndarray | None = None
    npose_heading_rad: float | None = None
    functional: dict | None = None
    confidence: np.ndarray | None = None

    def __post_init__(self):
        if self.npose_R_sensor_seg is None:
            self.npose_R_sensor_seg = self.R_sensor_seg.copy()
            self.npose_heading_rad = self.heading_rad
        if self.confidence is None:
            self.confidence = np.zeros(len(self.segments))

    def apply(self, R_world_sensor: np.ndarray) -> np.ndarray:
        """Segment orientations from sensor orientations: R_world_seg = R_world_sensor R_sensor_seg."""
        return R_world_sensor @ self.R_sensor_seg

    def refined(self, d: np.ndarray, heading_error: float, confidence: np.ndarray,
                functional: dict | None = None) -> "MountCalibration":
        """This N-pose calibration with each segment's turn ``d`` (S,) rad about its long axis undone and the
        heading corrected by ``heading_error`` (rad): the result of a functional calibration."""
        Rz = rot.rot_z(-np.asarray(d, dtype=float))
        return MountCalibration(list(self.segments), self.npose_R_sensor_seg @ Rz,
                                float(self.npose_heading_rad - heading_error), dict(self.residual_deg),
                                self.npose_R_sensor_seg, self.npose_heading_rad, functional,
                                np.asarray(confidence, dtype=float).copy())

    def to_dict(self) -> dict:
        d = {"segments": self.segments, "R_sensor_seg": self.R_sensor_seg.round(12).tolist(),
             "heading_rad": self.heading_rad, "residual_deg": self.residual_deg}
        if self.functional is not None:
            d.update(npose_R_sensor_seg=self.npose_R_sensor_seg.round(12).tolist(),
                     npose_heading_rad=self.npose_heading_rad, functional=self.functional,
                     confidence=np.round(self.confidence, 6).tolist())
        return d

    @classmethod
    def from_dict(cls, d) -> "MountCalibration":
        """From its file's JSON, checked whole first (isptrack.calfiles: CalibrationFileError naming the
        field, a ValueError)."""
        from isptrack.calfiles import MountCalibrationFile, check
        f = check(MountCalibrationFile, d)
        base, conf = f.npose_R_sensor_seg, f.confidence
        return cls(list(f.segments), np.asarray(f.R_sensor_seg, dtype=float), float(f.heading_rad),
                   dict(f.residual_deg), None if base is None else np.asarray(base, dtype=float),
                   f.npose_heading_rad, f.functional, None if conf is None else np.asarray(conf, dtype=float))

    @classmethod
    def identity(cls, segments: list[str]) -> "MountCalibration":
        return cls(list(segments), np.repeat(np.eye(3)[None], len(segments), axis=0), 0.0)


def heading_of(R_world_seg: np.ndarray) -> np.ndarray:
    """Heading (rad, counter-clockwise from north about up): the twist about the world's vertical of
    R = R_z(heading) R_tilt, exact whatever the tilt (a rotation about a horizontal axis)."""
    q = rot.quat_from_matrix(R_world_seg)
    return 2.0 * np.arctan2(q[..., 3], q[..., 0])


def pose_orientations(segments: list[str], pose: str = "npose") -> np.ndarray:
    """Segment orientations (S, 3, 3) of a calibration pose facing north: ``npose`` (all identity) or
    ``tpose`` (arms straight out to the sides, palms down: the arms' segments turned 90 deg about y)."""
    R = np.repeat(np.eye(3)[None], len(segments), axis=0)
    if pose == "tpose":
        for i, s in enumerate(segments):
            if s in ("upper_arm_r", "lower_arm_r", "hand_r"):
                R[i] = rot.rot_axis_angle(np.array([0.0, 1.0, 0.0]), -np.pi / 2)
            elif s in ("upper_arm_l", "lower_arm_l", "hand_l"):
                R[i] = rot.rot_axis_angle(np.array([0.0, 1.0, 0.0]), np.pi / 2)
    elif pose != "npose":
        raise ValueError(f"unknown calibration pose {pose!r} (npose, tpose)")
    return R


def calibrate_npose(segments: list[str], R_world_sensor: np.ndarray, gyr: np.ndarray,
                    reference: str = "lower_trunk", heading_rad: float | None = None,
                    R_sensor_seg_nominal: np.ndarray | None = None,
                    max_rate_rps: float = 0.15, max_spread_deg: float = 3.0, pose: str = "npose") -> MountCalibration:
    """N-pose (or T-pose, ``pose="tpose"``) calibration from a still window.

    ``R_world_sensor`` (N, S, 3, 3) and ``gyr`` (N, S, 3), rad/s, cover a few seconds in which the
    subject stands still in the pose. In the N-pose every segment's orientation is R_z(heading), so
    R_sensor_seg = R_world_sensor^T R_z(heading) (times the pose's segment orientations for a T-pose).
    The subject's heading is ``heading_rad`` when given, else that of the ``reference`` segment's sensor
    through its nominal mounting (its mounting is assumed right about the vertical: put that pack on
    square). Raises :class:`CalibrationError` when a segment moved (gyro or orientation spread) or the
    reference is missing.
    """
    R = np.asarray(R_world_sensor, dtype=float)
    if R.ndim != 4 or R.shape[1] != len(segments) or R.shape[0] < 2:
        raise CalibrationError("need at least two samples of every segment")
    if not np.all(np.isfinite(R)):
        raise CalibrationError("a sensor has no orientation yet (missing or not started)")
    rate = np.linalg.norm(np.asarray(gyr, dtype=float), axis=-1).max(axis=0)
    moving = [s for s, r in zip(segments, rate) if r > max_rate_rps]
    if moving:
        raise CalibrationError(f"subject moved during calibration: {', '.join(moving)} turned faster "
                               f"than {np.degrees(max_rate_rps):.0f} deg/s")
    q = rot.quat_from_matrix(R)
    qm = q.mean(axis=0)
    # sign-align to the mean before averaging
    q = np.where((q * q[:1]).sum(-1, keepdims=True) < 0, -q, q)
    qm = q.mean(axis=0)
    qm /= np.linalg.norm(qm, axis=-1, keepdims=True)
    spread = np.degrees(2 * np.arccos(np.clip(np.abs((q * qm).sum(-1)), 0, 1))).max(axis=0)
    drift = [s for s, d in zip(segments, spread) if d > max_spread_deg]
    if drift:
        raise CalibrationError(f"subject moved during calibration: {', '.join(drift)} turned more than "
                               f"{max_spread_deg:g} deg")
    Rm = rot.matrix_from_quat(qm)
    nominal = (np.repeat(np.eye(3)[None], len(segments), axis=0) if R_sensor_seg_nominal is None
               else np.asarray(R_sensor_seg_nominal, dtype=float))
    if heading_rad is None:
        if reference not in segments:
            raise CalibrationError(f"reference segment {reference!r} has no ISP: give heading explicitly")
        i = segments.index(reference)
        heading_rad = float(heading_of(Rm[i] @ nominal[i]))
    Rz = rot.rot_z(heading_rad)
    R_sensor_seg = np.swapaxes(Rm, -1, -2) @ Rz @ pose_orientations(list(segments), pose)
    resid = {s: float(d) for s, d in zip(segments, spread)}
    return MountCalibration(list(segments), R_sensor_seg, float(heading_rad), resid)
