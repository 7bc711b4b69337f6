"""Compiled twin of isptrack.body.BodyModel.pose: quaternions, joint rotations, axis-angle pairs,
swing/twist, limits and forward kinematics in one call."""

from __future__ import annotations

import math

from isptrack.kernels import _jit
from isptrack.kernels.rotations import _quat


@_jit
def pose(R, jp, jc, order, parent, offset, distal, root, lim_swing, lim_lo, lim_hi,
         q, q_pc, axis, theta, swing, twist, limit, prox, dist):
    """BodyModel.pose without clamping or anchoring: from R (S, 3, 3), into q (S, 4), the joints' q_pc
    (J, 4), axis (J, 3), theta, swing, twist (J,), limit (J,) bool, and prox, dist (S, 3). ``order`` lists
    the segments parents first, the top one first (placed at ``root``)."""
    for i in range(R.shape[0]):
        _quat(R[i], q[i])
    for j in range(jp.shape[0]):
        a, b = q[jp[j]], q[jc[j]]
        aw, ax, ay, az = a[0], -a[1], -a[2], -a[3]            # conj(parent) * child
        w = aw * b[0] - ax * b[1] - ay * b[2] - az * b[3]
        x = aw * b[1] + ax * b[0] + ay * b[3] - az * b[2]
        y = aw * b[2] - ax * b[3] + ay * b[0] + az * b[1]
        z = aw * b[3] + ax * b[2] - ay * b[1] + az * b[0]
        q_pc[j, 0], q_pc[j, 1], q_pc[j, 2], q_pc[j, 3] = w, x, y, z
        sg = -1.0 if w < 0 else 1.0
        s = math.sqrt(x * x + y * y + z * z)
        theta[j] = 2.0 * math.atan2(s, sg * w)
        if s < 1e-15:
            axis[j, 0], axis[j, 1], axis[j, 2] = 0.0, 0.0, 1.0
        else:
            axis[j, 0], axis[j, 1], axis[j, 2] = sg * x / s, sg * y / s, sg * z / s
        tw = (2.0 * math.atan2(z, w) + math.pi) % (2 * math.pi) - math.pi
        sw = 2.0 * math.acos(min(max(math.sqrt(w * w + z * z), 0.0), 1.0))
        twist[j] = tw
        swing[j] = sw
        limit[j] = (sw > lim_swing[j]) or (tw < lim_lo[j]) or (tw > lim_hi[j])
    for n in range(order.shape[0]):
        i = order[n]
        p = parent[i]
        for c in range(3):
            if p < 0:
                prox[i, c] = root[c]
            else:
                prox[i, c] = prox[p, c] + R[p, c, 0] * offset[i, 0] + R[p, c, 1] * offset[i, 1] + \
                    R[p, c, 2] * offset[i, 2]
        for c in range(3):
            dist[i, c] = prox[i, c] + R[i, c, 0] * distal[i, 0] + R[i, c, 1] * distal[i, 1] + R[i, c, 2] * distal[i, 2]
