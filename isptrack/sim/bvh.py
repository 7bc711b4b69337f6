"""Motion from a motion-capture clip (BVH): real human motion driving the simulated ISPs.

:func:`read_bvh` parses a BVH file (any channel order, per-joint translation channels included) into
each joint's world rotation and position per frame, in this project's world (x east, y north, z up; a
BVH world is Y up). :class:`BvhMotion` maps the clip's bones onto the 15 segments of
:data:`isptrack.body.SEGMENTS` and is a :class:`isptrack.sim.motion.Motion` like any other: a still
N-pose for ``hold_s`` seconds, then a smooth blend into the clip (joint rotations interpolated from the
identity, not world orientations), then the clip, C2 in time (uniform cubic B-splines through the
frames' joint quaternions and the root's path), so that the simulated accelerometers see no impulses.

Anatomical frames (x right, y forward, z up in the N-pose) are read off the clip, not off its rest pose
(a rest pose can be a T-pose or degenerate): each limb's long axis is its bone's offset to the next joint
(rigid in the bone), the knees' and elbows' x axes are the hinge axes found from the clip's own motion
(the principal axis of the joint's relative rate), the trunk's, the pelvis's and the head's from the hip
and shoulder lines and the vertical at the first frame, each foot's flat on the floor at its stillest
frame. Segment positions come from the body model (``geometry``) and the clip's joint rotations; the
root's path is the clip's, scaled by the ratio of the legs' lengths and turned to face ``heading_deg``
at the start.

Skeleton families are recognised by their joint names (:data:`FAMILIES`: CMU, Bandai Namco, Mixamo and
this project's own ``isptrack export --format bvh``); another naming is given as ``names``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from isptrack import rotations as rot
from isptrack.body import PARENT, SEGMENTS, Geometry
from isptrack.sim.gait import bspline
from isptrack.sim.motion import Motion, ramp

S = len(SEGMENTS)
_IDX = {s: i for i, s in enumerate(SEGMENTS)}
# BVH (X right, Y up, Z backward) -> ours (x right, y forward, z up): v_ours = _C v_bvh
_C = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


@dataclass
class Clip:
    """A parsed BVH clip: joint names (J,), parent index (J,; -1 the root), world rotations of each
    joint's frame R (N, J, 3, 3) and positions p (N, J, 3) in our axes and the file's units, each
    joint's end offset (J, 3: its first child's offset or End Site, in its own frame; zeros if none), the
    frame time (s)."""

    names: list[str]
    parent: np.ndarray
    R: np.ndarray
    p: np.ndarray
    end: np.ndarray
    dt: float

    def index(self, name: str) -> int:
        return self.names.index(name)


def _axis_matrix(axis: str, deg: np.ndarray) -> np.ndarray:
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    o, z = np.ones_like(a), np.zeros_like(a)
    if axis == "X":
        m = [[o, z, z], [z, c, -s], [z, s, c]]
    elif axis == "Y":
        m = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        m = [[c, -s, z], [s, c, z], [z, z, o]]
    return np.moveaxis(np.array(m), (0, 1), (-2, -1))


def read_bvh(path: str) -> Clip:
    """Parse a BVH file (ValueError with the line on malformed input)."""
    with open(path) as fh:
        tokens = fh.read().split()
    pos = 0

    def take() -> str:
        nonlocal pos
        if pos >= len(tokens):
            raise ValueError(f"{path}: unexpected end of file")
        pos += 1
        return tokens[pos - 1]

    names, parent, offset, channels, end = [], [], [], [], []
    stack: list[int] = []
    if take() != "HIERARCHY":
        raise ValueError(f"{path}: not a BVH file (no HIERARCHY)")
    while True:
        tok = take()
        if tok in ("ROOT", "JOINT"):
            names.append(take())
            parent.append(stack[-1] if stack else -1)
            end.append(None)
            offset.append(np.zeros(3))
            channels.append([])
            stack.append(len(names) - 1)
            if take() != "{":
                raise ValueError(f"{path}: '{{' expected after {names[-1]}")
        elif tok == "OFFSET":
            off = np.array([float(take()) for _ in range(3)])
            j = stack[-1]
            offset[j] = off
            pj = parent[j]
            if pj >= 0 and end[pj] is None:
                end[pj] = off
        elif tok == "CHANNELS":
            channels[stack[-1]] = [take() for _ in range(int(take()))]
        elif tok == "End":
            take()                                   # "Site"
            if take() != "{" or take() != "OFFSET":
                raise ValueError(f"{path}: malformed End Site")
            off = np.array([float(take()) for _ in range(3)])
            if end[stack[-1]] is None:
                end[stack[-1]] = off
            if take() != "}":
                raise ValueError(f"{path}: '}}' expected after End Site")
        elif tok == "}":
            stack.pop()
        elif tok == "MOTION":
            break
        else:
            raise ValueError(f"{path}: unexpected {tok!r} in the hierarchy")
    if take() != "Frames:":
        raise ValueError(f"{path}: 'Frames:' expected")
    n = int(take())
    if take() != "Frame" or take() != "Time:":
        raise ValueError(f"{path}: 'Frame Time:' expected")
    dt = float(take())
    width = sum(len(c) for c in channels)
    vals = np.array(tokens[pos:pos + n * width], dtype=float)
    if len(vals) != n * width or n < 2 or dt <= 0:
        raise ValueError(f"{path}: {n} frames of {width} channels expected, {len(vals)} values found")
    data = vals.reshape(n, width)
    J = len(names)
    Rw = np.empty((n, J, 3, 3))
    pw = np.empty((n, J, 3))
    col = 0
    for j in range(J):
        Rl = np.broadcast_to(np.eye(3), (n, 3, 3))
        tr = np.broadcast_to(offset[j], (n, 3)).copy()
        for c in channels[j]:
            v = data[:, col]
            col += 1
            kind, axis = c[1:], c[0].upper()
            if kind == "position":
                tr[:, "XYZ".index(axis)] = v
            elif kind == "rotation":
                Rl = Rl @ _axis_matrix(axis, v)
            else:
                raise ValueError(f"{path}: unknown channel {c!r} of {names[j]}")
        pj = parent[j]
        if pj < 0:
            Rw[:, j] = Rl
            pw[:, j] = tr
        else:
            Rw[:, j] = Rw[:, pj] @ Rl
            pw[:, j] = pw[:, pj] + np.einsum("nij,nj->ni", Rw[:, pj], tr)
    ends = np.array([np.zeros(3) if e is None else e for e in end])
    # into our axes: world rotations R_ours_bone = C R_bvh_bone (the bone's own axes are kept)
    return Clip(names, np.array(parent), _C @ Rw, pw @ _C.T, ends, dt)


@dataclass(frozen=True)
class Names:
    """Which joints of a skeleton carry the segments: per segment (bone joint, distal joint or None: the
    long axis is the bone's end offset, or the vertical for the trunk's and the head's); the hip and
    shoulder joints that give the left-right lines."""

    bones: dict[str, tuple[str, str | None]]
    hips: tuple[str, str]          # (left, right)
    shoulders: tuple[str, str]
    unit_m: float = 0.01           # the file's unit, m


def _limbs(arm, fore, hand, thigh, shank, foot, toe, L, R):
    out = {}
    for side, k in (("r", R), ("l", L)):
        out[f"upper_arm_{side}"] = (arm.format(k), fore.format(k))
        out[f"lower_arm_{side}"] = (fore.format(k), hand.format(k))
        out[f"hand_{side}"] = (hand.format(k), None)
        out[f"thigh_{side}"] = (thigh.format(k), shank.format(k))
        out[f"shank_{side}"] = (shank.format(k), foot.format(k))
        out[f"foot_{side}"] = (foot.format(k), toe.format(k))
    return out


FAMILIES: dict[str, Names] = {
    "cmu": Names({"lower_trunk": ("Hips", None), "upper_trunk": ("Chest2", None), "head": ("Head", None),
                  **_limbs("{}Shoulder", "{}Elbow", "{}Wrist", "{}Hip", "{}Knee", "{}Ankle", "{}Toe",
                           "Left", "Right")},
                 ("LeftHip", "RightHip"), ("LeftShoulder", "RightShoulder"), 0.0254 / 0.45),
    "bandai": Names({"lower_trunk": ("Hips", None), "upper_trunk": ("Chest", None), "head": ("Head", None),
                     **_limbs("UpperArm_{}", "LowerArm_{}", "Hand_{}", "UpperLeg_{}", "LowerLeg_{}", "Foot_{}",
                              "Toes_{}", "L", "R")},
                    ("UpperLeg_L", "UpperLeg_R"), ("UpperArm_L", "UpperArm_R")),
    "mixamo": Names({"lower_trunk": ("Hips", None), "upper_trunk": ("Spine2", None), "head": ("Head", None),
                     **_limbs("{}Arm", "{}ForeArm", "{}Hand", "{}UpLeg", "{}Leg", "{}Foot", "{}ToeBase",
                              "Left", "Right")},
                    ("LeftUpLeg", "RightUpLeg"), ("LeftArm", "RightArm")),
    "isptrack": Names({s: (s, None) for s in SEGMENTS}, ("thigh_l", "thigh_r"), ("upper_arm_l", "upper_arm_r")),
}


def family_of(names: list[str]) -> str:
    """The skeleton family whose joints a clip has (ValueError naming what is missing otherwise)."""
    stripped = {n.split(":")[-1] for n in names}
    best, missing = None, None
    for fam, nm in FAMILIES.items():
        need = {b for b, _ in nm.bones.values()} | set(nm.hips) | set(nm.shoulders)
        miss = need - stripped
        if not miss:
            return fam
        if missing is None or len(miss) < len(missing):
            best, missing = fam, miss
    raise ValueError(f"unknown skeleton: closest is {best!r}, which lacks {', '.join(sorted(missing))}")


def _unit(v):
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _frame(x_hint: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Columns (x, y, z): z as given (unit), x the hint made orthogonal to it, y = z x x."""
    z = _unit(z)
    x = _unit(x_hint - (x_hint @ z) * z)
    return np.stack([x, np.cross(z, x), z], -1)


def hinge_axis(R_p: np.ndarray, R_c: np.ndarray, z_c: np.ndarray) -> tuple[np.ndarray, float]:
    """A joint's flexion axis (3,) in the parent's bone frame: the normal of the plane its child's long axis
    ``z_c`` (child bone frame) sweeps as seen from the parent (the eigenvector of the smallest eigenvalue
    of its second moment; sign arbitrary), as isptrack.functional finds it, so that a joint that also
    twists (an elbow that pronates) still has its flexion axis; and the flexion's range about it, rad."""
    u = (np.swapaxes(R_p, -1, -2) @ R_c) @ z_c
    vals, vecs = np.linalg.eigh(u.T @ u / len(u))
    n = vecs[:, 0]
    e1 = _unit(u.mean(0) - (u.mean(0) @ n) * n)
    ang = np.arctan2(u @ np.cross(n, e1), u @ e1)
    return n, float(ang.max() - ang.min())


def clip_geometry(clip: Clip, nm: Names) -> Geometry:
    """The body model of the clip's own skeleton (m): its thighs', shanks', upper and lower arms' lengths,
    hip and shoulder widths; the rest from the anthropometric ratios of the height its legs imply."""
    u = nm.unit_m
    ix = {s: clip.index(b) for s, (b, _) in nm.bones.items()}
    L = {s: float(np.linalg.norm(clip.end[ix[s]])) * u for s in
         ("thigh_r", "thigh_l", "shank_r", "shank_l", "upper_arm_r", "upper_arm_l", "lower_arm_r", "lower_arm_l")}
    height = 0.5 * (L["thigh_r"] + L["shank_r"] + L["thigh_l"] + L["shank_l"]) / 0.491
    p0 = clip.p[0]
    hw = 0.5 * float(np.linalg.norm(p0[clip.index(nm.hips[1])] - p0[clip.index(nm.hips[0])])) * u
    sw = 0.5 * float(np.linalg.norm(p0[clip.index(nm.shoulders[1])] - p0[clip.index(nm.shoulders[0])])) * u
    return Geometry.from_dimensions(height, lengths=L, shoulder_half_width_m=sw, hip_half_width_m=hw)


class BvhMotion(Motion):
    """A BVH clip on the body model (module docstring). ``path``: the file; ``names``: a skeleton family
    of :data:`FAMILIES` or a :class:`Names` (default: recognised from the joints); ``speed``: the clip's
    playback rate (1: as recorded); ``blend_s``: the blend from the N-pose into the clip; ``geometry``:
    the body it is played on (default: the clip's own, :func:`clip_geometry`; another body is retargeted:
    the root's path scaled by the legs' lengths, the standing feet kept still)."""

    name = "bvh"

    def __init__(self, *a, path: str, names: str | Names | None = None, blend_s: float = 1.5,
                 speed: float = 1.0, **k):
        clip = read_bvh(path)
        clip.names = [n.split(":")[-1] for n in clip.names]
        self.family = "custom" if isinstance(names, Names) else (names or family_of(clip.names))
        nm = names if isinstance(names, Names) else FAMILIES[self.family]
        own = k.get("geometry") is None
        if own:                     # the clip's own body: its feet stay where the clip put them
            k["geometry"] = clip_geometry(clip, nm)
        super().__init__(*a, **k)
        self.own_geometry = own
        self.path = str(path)
        self.blend_s = blend_s
        self.clip_dt = clip.dt / speed
        self.clip_s = (len(clip.R) - 1) * self.clip_dt
        self.end_s = self.hold_s + self.clip_s
        ix = {s: clip.index(b) for s, (b, _) in nm.bones.items()}
        Rb = clip.R[:, [ix[s] for s in SEGMENTS]]                  # (N, S, 3, 3) bone frames, our world
        up = np.array([0.0, 0.0, 1.0])
        p = clip.p
        # the pelvis and the trunk from the hip and shoulder lines at the first frame, upright
        A = {}
        hip_r = p[0, clip.index(nm.hips[1])] - p[0, clip.index(nm.hips[0])]
        sho_r = p[0, clip.index(nm.shoulders[1])] - p[0, clip.index(nm.shoulders[0])]
        A["lower_trunk"] = _frame(hip_r, up)
        A["upper_trunk"] = _frame(sho_r, up)
        A["head"] = A["upper_trunk"]
        right = {"lower_trunk": A["lower_trunk"][:, 0], "upper_trunk": A["upper_trunk"][:, 0]}
        C = {s: Rb[0, _IDX[s]].T @ A[s] for s in A}               # bone -> segment, rigid
        self.hinge_range = {}
        for side in ("r", "l"):
            for prox, dist, ref in ((f"thigh_{side}", f"shank_{side}", "lower_trunk"),
                                    (f"upper_arm_{side}", f"lower_arm_{side}", "upper_trunk")):
                ip, ic = _IDX[prox], _IDX[dist]
                a_p, span = hinge_axis(Rb[:, ip], Rb[:, ic], -_unit(clip.end[ix[dist]]))
                self.hinge_range[dist] = span
                # the hinge as both segments' x axis at the first frame, pointing right; too little
                # flexion to tell: the body's right
                a_w = Rb[0, ip] @ a_p
                x_w = (a_w if a_w @ right[ref] > 0 else -a_w) if span > np.radians(20.0) else right[ref]
                for s, i in ((prox, ip), (dist, ic)):
                    C[s] = _frame(Rb[0, i].T @ x_w, -_unit(clip.end[ix[s]]))   # z: up the limb, bone frame
                # the hand as the lower arm, the foot flat at its stillest, lowest frame
                if prox.startswith("upper_arm"):
                    hs, ls = f"hand_{side}", dist
                    C[hs] = Rb[0, _IDX[hs]].T @ (Rb[0, _IDX[ls]] @ C[ls])
            f = f"foot_{side}"
            i_f = _IDX[f]
            pf = p[:, ix[f]]
            speed_f = np.r_[np.linalg.norm(np.diff(pf, axis=0), axis=1), np.inf]
            low = pf[:, 2] <= np.percentile(pf[:, 2], 20)
            k_s = int(np.argmin(np.where(low, speed_f, np.inf)))
            toe = Rb[k_s, i_f] @ clip.end[ix[f]]                  # ankle -> toe, world
            fwd = toe - (toe @ up) * up
            Af = np.stack([_unit(np.cross(fwd, up)), _unit(fwd), up], -1)
            C[f] = Rb[k_s, i_f].T @ Af
        Cm = np.array([C[s] for s in SEGMENTS])
        Rs = Rb @ Cm                                              # (N, S, 3, 3) segment frames, world
        # joint rotations (parent -> child) and the root's orientation, as quaternions for the splines
        loc = np.empty_like(Rs)
        yaw0 = np.arctan2(-Rs[0, 0, 0, 1], Rs[0, 0, 1, 1])         # the pelvis's heading at the start
        Rz0 = rot.rot_z(-yaw0)
        loc[:, 0] = Rz0 @ Rs[:, 0]
        for s in SEGMENTS[1:]:
            loc[:, _IDX[s]] = np.swapaxes(Rs[:, _IDX[PARENT[s]]], -1, -2) @ Rs[:, _IDX[s]]
        q = rot.quat_from_matrix(loc)                             # (N, S, 4)
        sgn = np.sign(np.einsum("nsk,nsk->ns", q[1:], q[:-1]))
        sgn[sgn == 0] = 1.0
        q[1:] *= np.cumprod(sgn, axis=0)[..., None]               # continuous signs
        q *= np.where(q[:1, :, :1] < 0, -1.0, 1.0)                # each track starts with w >= 0
        self._q = q
        # the root's path: the legs' length ratio, the start turned to face north (then ``heading``)
        leg_clip = np.linalg.norm(clip.end[ix["thigh_r"]]) + np.linalg.norm(clip.end[ix["shank_r"]])
        g = self.geometry
        leg_model = float(-g.offset["shank_r"][2] - g.offset["foot_r"][2])
        self.scale = leg_model / max(leg_clip, 1e-9)
        root = p[:, ix["lower_trunk"]] * self.scale
        d = (root - root[0]) @ Rz0.T
        d[:, 2] = root[:, 2]
        self._d = d
        self._d[:, 2] -= self._floor_offset()
        self._plant_feet()

    # --- the clip in time
    def _clip_t(self, t: np.ndarray) -> np.ndarray:
        return np.clip(np.asarray(t, dtype=float) - self.hold_s, 0.0, None)

    def _weights(self, t: np.ndarray) -> np.ndarray:
        return ramp(np.asarray(t, dtype=float), self.hold_s, self.blend_s)

    def _quats(self, t: np.ndarray) -> np.ndarray:
        q = bspline(self._clip_t(t), 0.0, self.clip_dt, self._q.reshape(len(self._q), -1))
        q = q.reshape(len(t), S, 4)
        return q / np.linalg.norm(q, axis=-1, keepdims=True)

    def frames(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t, dtype=float)
        n = len(t)
        w = self._weights(t)[:, None]
        axis, th = rot.axis_angle_from_quat(self._quats(t).reshape(-1, 4))
        rv = (axis * th[:, None]).reshape(n, S, 3) * w[:, :, None]   # from the identity to the clip's
        Rl = rot.rotvec_to_matrix(rv.reshape(-1, 3)).reshape(n, S, 3, 3)
        Rz = rot.rot_z(self.heading)
        d = bspline(self._clip_t(t), 0.0, self.clip_dt, self._d)
        R = np.empty((n, S, 3, 3))
        P = np.empty((n, S, 3))
        R[:, 0] = Rz @ Rl[:, 0]
        P[:, 0] = Rz @ self.geometry.offset["lower_trunk"] + (d * w) @ Rz.T
        for c in SEGMENTS[1:]:
            i, pi = _IDX[c], _IDX[PARENT[c]]
            R[:, i] = R[:, pi] @ Rl[:, i]
            P[:, i] = P[:, pi] + R[:, pi] @ self.geometry.offset[c]
        return R, P

    def _model_frames(self, d: np.ndarray):
        """The body model at the clip's frames (no hold, no blend, facing north) with root path ``d``."""
        saved = self.hold_s, self.blend_s, self.heading, self._d
        self.hold_s, self.blend_s, self.heading, self._d = 0.0, 1e-6, 0.0, d
        try:
            return self.frames(np.arange(len(self._q)) * self.clip_dt + 1e-6)
        finally:
            self.hold_s, self.blend_s, self.heading, self._d = saved

    sigma_s = 0.08          # the smoothing of the planted path, s

    def _plant_feet(self, band_m: float = 0.03) -> None:
        """The root's horizontal path made the one that keeps the feet on the floor still: a clip's feet
        skate (tens of cm/s in stance on the Bandai clips, on their own skeleton too; more once its joint
        angles drive another body's segment lengths), and a tracker whose feet carry the body would be
        scored against a path no feet made. Where a foot's
        ankle is within ``band_m`` of its standing height in two frames running, the root moves by minus
        that foot's step relative to it (two such feet weighted by how low they are); in flight (no foot
        down) by the clip's own root velocity, scaled."""
        d0 = self._d.copy()
        flat = d0.copy()
        flat[:, :2] = 0.0
        _, P = self._model_frames(flat)
        feet = [_IDX["foot_r"], _IDX["foot_l"]]
        rel = P[:, feet, :2] - P[:, :1, :2]                         # (n, 2, 2) the feet from the root
        stand = float(self.geometry.npose_positions()["foot_r"][2])    # the N-pose's ankle height
        w = np.clip(1.0 - (P[:, feet, 2] - stand) / band_m, 0.0, 1.0)   # (n, 2) 1 on the floor
        wk = w[1:] * w[:-1]
        step = -(wk[:, :, None] * np.diff(rel, axis=0)).sum(1) / np.maximum(wk.sum(1), 1e-12)[:, None]
        step = np.where((wk.sum(1) > 1e-6)[:, None], step, np.diff(d0[:, :2], axis=0))
        path = np.concatenate([np.zeros((1, 2)), np.cumsum(step, axis=0)])
        # smoothed (a Gaussian of sigma_s, zero phase): where the carrying foot changes, the steps above turn
        # the root's velocity at once, which every accelerometer would read as a knock
        sig = max(1.0, self.sigma_s / self.clip_dt)
        k = np.arange(-int(3 * sig), int(3 * sig) + 1)
        g_ = np.exp(-0.5 * (k / sig) ** 2)
        g_ /= g_.sum()
        pad = np.concatenate([np.repeat(path[:1], len(k) // 2, 0), path, np.repeat(path[-1:], len(k) // 2, 0)])
        self._d[:, :2] = np.stack([np.convolve(pad[:, c], g_, mode="valid") for c in (0, 1)], -1)

    def _floor_offset(self) -> float:
        """How far above the N-pose's hip height the clip's root runs while a foot is on the floor: the
        lowest ankle of the clip's frames (its 5th percentile), on the body model, put at the N-pose's."""
        dvert = self._d[:, 2].copy()
        flat = self._d.copy()
        flat[:, 2] = 0.0
        _, P = self._model_frames(flat)
        ank = P[:, [_IDX["foot_r"], _IDX["foot_l"]], 2]          # ankle heights without the clip's vertical
        lowest = np.percentile(ank.min(1) + dvert, 5)
        return float(lowest - self.geometry.npose_positions()["foot_r"][2])   # the N-pose's ankle height


__all__ = ["Clip", "read_bvh", "Names", "FAMILIES", "family_of", "hinge_axis", "BvhMotion"]
