"""Compiled twin of isptrack.functional.AxisStats.add: one instant of the joints' online statistics (the
forgetting second moment of each joint's other long axis, and the mean of z x it), in the same arithmetic."""

from __future__ import annotations

import numpy as np

from isptrack.kernels import _jit


@_jit
def axis_add(R_ws, R_sensor_seg, parent, child, valid, dt, lam, S, m, wj):
    """``AxisStats.add(R_ws @ R_sensor_seg, dt, valid)``: each pack's orientation R_ws (B, 3, 3) turned into
    its segment's by R_sensor_seg (B, 3, 3); per joint k (parent[k], child[k]) with both segments valid
    (B,) bool, the moments added with weight dt after forgetting by lam: S (2, n, 3, 3), m (2, n, 3), wj (n,),
    in place."""
    Rp = np.empty((3, 3))
    Rc = np.empty((3, 3))
    uv = np.empty((2, 3))
    for k in range(parent.shape[0]):
        p, c = parent[k], child[k]
        for r in range(3):
            for q in range(3):
                Rp[r, q] = (R_ws[p, r, 0] * R_sensor_seg[p, 0, q] + R_ws[p, r, 1] * R_sensor_seg[p, 1, q]
                            + R_ws[p, r, 2] * R_sensor_seg[p, 2, q])
                Rc[r, q] = (R_ws[c, r, 0] * R_sensor_seg[c, 0, q] + R_ws[c, r, 1] * R_sensor_seg[c, 1, q]
                            + R_ws[c, r, 2] * R_sensor_seg[c, 2, q])
        for r in range(3):                 # Rpc = Rp^T Rc: u its column 2, v its row 2
            uv[0, r] = Rp[0, r] * Rc[0, 2] + Rp[1, r] * Rc[1, 2] + Rp[2, r] * Rc[2, 2]
            uv[1, r] = Rp[0, 2] * Rc[0, r] + Rp[1, 2] * Rc[1, r] + Rp[2, 2] * Rc[2, r]
        w = dt if valid[p] and valid[c] else 0.0
        for s in range(2):
            for r in range(3):
                for q in range(3):
                    S[s, k, r, q] = S[s, k, r, q] * lam + uv[s, r] * uv[s, q] * w
            m[s, k, 0] = m[s, k, 0] * lam + (0.0 * uv[s, 2] - uv[s, 1]) * w
            m[s, k, 1] = m[s, k, 1] * lam + (uv[s, 0] - 0.0 * uv[s, 2]) * w
            m[s, k, 2] = m[s, k, 2] * lam + (0.0 * uv[s, 1] - 0.0 * uv[s, 0]) * w
        wj[k] = wj[k] * lam + w
