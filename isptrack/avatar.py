"""Our body as a Unity humanoid avatar (for the VMC protocol): bone names, the change of conventions, and
bone rotations local to their parent bone.

Conventions (pure, batched over segments):

- Ours: world east-north-up, right-handed; a segment's frame is x to the subject's right, y forward, z up,
  and every segment orientation is the identity in the N-pose facing north (docs/messages.md).
- Unity: left-handed, x right, y up, z forward; a humanoid's bones (a normalized avatar, as VMC receivers
  use) have identity rotations in the T-pose facing +z. Quaternions are sent as ``(x, y, z, w)``.
- The change of axes is the reflection ``M`` (Unity x, y, z = our x, z, y). A vector maps as ``M v``;
  a rotation as ``M R M``, whose quaternion is ``(w, x, y, z) -> (x, y, z, w) = (-x, -z, -y, w)``.
- Bone world rotation: ``W_b = R_s T_s^T`` with ``T_s`` the segment's orientation in the T-pose (the
  arms' segments turned 90 deg about y), so that the avatar is in its T-pose when our segments are; bone
  local rotation ``L_b = W_parent^T W_b`` with the parent taken in our segment tree (the avatar's
  intermediate bones, Chest, Neck and the shoulders, are sent as identity so that they carry nothing).
- Bone local positions are those of the T-pose (our geometry); the avatar's root stands on the floor
  under the pelvis: ``Root/Pos`` carries the pelvis displacement from its rest place, ``Hips`` its rest
  height.
"""

from __future__ import annotations

import numpy as np

from isptrack import rotations as rot
from isptrack.body import PARENT, BodyModel, pose_orientations

BONE_OF: dict[str, str] = {
    "lower_trunk": "Hips", "upper_trunk": "Spine", "head": "Head",
    "upper_arm_r": "RightUpperArm", "lower_arm_r": "RightLowerArm", "hand_r": "RightHand",
    "upper_arm_l": "LeftUpperArm", "lower_arm_l": "LeftLowerArm", "hand_l": "LeftHand",
    "thigh_r": "RightUpperLeg", "shank_r": "RightLowerLeg", "foot_r": "RightFoot",
    "thigh_l": "LeftUpperLeg", "shank_l": "LeftLowerLeg", "foot_l": "LeftFoot",
}
# Unity bones between ours that we do not measure: sent with identity rotations when their child is present
FILLER: dict[str, tuple[str, ...]] = {"Chest": ("upper_trunk",), "Neck": ("head",),
                                      "RightShoulder": ("upper_arm_r",), "LeftShoulder": ("upper_arm_l",)}

def vec_to_unity(v: np.ndarray) -> np.ndarray:
    """(..., 3) our world/segment axes -> Unity axes."""
    return v[..., [0, 2, 1]]


def quat_to_unity(q: np.ndarray) -> np.ndarray:
    """(..., 4) our [w, x, y, z] -> Unity (x, y, z, w) of the same rotation in Unity's axes."""
    return np.stack([-q[..., 1], -q[..., 3], -q[..., 2], q[..., 0]], axis=-1)


class Avatar:
    """Maps frames of ``body`` (its segments, in model order) to a Unity humanoid's bones."""

    def __init__(self, body: BodyModel):
        self.segments = list(body.segments)
        segs = self.segments
        self.bones = [BONE_OF[s] for s in segs]
        self.parent = np.array([segs.index(PARENT[s]) if PARENT[s] in segs else -1 for s in segs])
        self.root = int(np.flatnonzero(self.parent < 0)[0])
        T = pose_orientations(segs, "tpose")
        self.T_t = np.swapaxes(T, -1, -2)                      # T_s^T
        prox, _ = body.positions(T)
        self.rest_prox = prox
        local = prox - prox[np.where(self.parent < 0, self.root, self.parent)]
        local[self.root] = prox[self.root]                       # the root bone: its height above the floor
        self.bone_pos = vec_to_unity(local)                      # (S, 3), Unity, m
        self.fillers = [b for b, kids in FILLER.items() if all(k in segs for k in kids)]
        self._last_local: np.ndarray | None = None

    def local_rotations(self, R_world_seg: np.ndarray) -> np.ndarray:
        """(S, 3, 3) our orientations -> (S, 4) bone rotations local to the parent bone, Unity (x, y, z, w)."""
        W = R_world_seg @ self.T_t
        Wp = W[np.where(self.parent < 0, self.root, self.parent)]
        L = np.swapaxes(Wp, -1, -2) @ W
        L[self.root] = W[self.root]                              # the root bone: relative to the avatar root
        return quat_to_unity(rot.quat_from_matrix(L))

    def convert(self, q: np.ndarray, p_prox: np.ndarray, valid: np.ndarray | None = None):
        """One frame: ``q`` (S, 4) [w, x, y, z] segment to world, ``p_prox`` (S, 3) m, ``valid`` (S,).

        Returns (root_pos (3,), bone_rot (S, 4)): the avatar root's position (Unity, m; its rotation is
        the identity) and every bone's local rotation (Unity (x, y, z, w)). A segment that is not valid
        keeps the rotation it was last sent with."""
        L = self.local_rotations(rot.matrix_from_quat(np.asarray(q, dtype=float)))
        if valid is not None and self._last_local is not None:
            bad = ~np.asarray(valid, dtype=bool)
            L[bad] = self._last_local[bad]
        self._last_local = L
        root_pos = vec_to_unity(np.asarray(p_prox, dtype=float)[self.root] - self.rest_prox[self.root])
        return root_pos, L
