"""The paper's two comparison methods: gyro integration alone, and the direct gravity-and-magnetic
(TRIAD) solution from accelerometer and magnetometer alone."""

from __future__ import annotations

import numpy as np

from isptrack import rotations as rot


class AccMag:
    """Orientation straight from each sample's accelerometer and magnetometer (no memory)."""

    def __init__(self, n: int):
        self.n = n
        self.R = np.repeat(np.eye(3)[None], n, axis=0)
        self.flags = np.zeros(n, dtype=np.uint8)
        self.initialised = np.zeros(n, dtype=bool)
        self.last_gyr = np.zeros((n, 3))

    def update(self, gyr, acc, mag, dt, mask=None):
        R = rot.triad(acc, mag)
        m = np.ones(self.n, dtype=bool) if mask is None else mask
        self.R[m] = R[m]
        self.last_gyr[m] = np.asarray(gyr, dtype=float)[m]
        self.initialised |= m

    def matrix(self, dt_ahead=None, pre=None, gyr=None):
        """R_world_sensor (B, 3, 3) of the last sample (no memory, so nothing to propagate)."""
        return self.R

    def quat(self, dt_ahead=None, pre=None, gyr=None):
        return rot.quat_from_matrix(self.R)


class GyroIntegration:
    """Integrates the gyro from a first TRIAD fix: R(t + dt) = R(t) exp([w]x dt). Drifts with gyro bias."""

    def __init__(self, n: int):
        self.n = n
        self.R = np.repeat(np.eye(3)[None], n, axis=0)
        self.initialised = np.zeros(n, dtype=bool)
        self.flags = np.zeros(n, dtype=np.uint8)
        self.last_gyr = np.zeros((n, 3))

    def update(self, gyr, acc, mag, dt, mask=None):
        m = np.ones(self.n, dtype=bool) if mask is None else mask
        gyr = np.asarray(gyr, dtype=float)
        dt = np.broadcast_to(np.asarray(dt, dtype=float), (self.n,))
        new = m & ~self.initialised
        if new.any():
            self.R[new] = rot.triad(acc, mag)[new]
            self.initialised |= new
            self.last_gyr[new] = gyr[new]
        old = m & ~new
        # each sample is the mean rate over the interval it ends (Zhu2004Params.gyr_prev_weight = 0)
        Rn = self.R @ rot.rotvec_to_matrix(gyr * dt[:, None])
        self.R = np.where(old[:, None, None], Rn, self.R)
        self.last_gyr = np.where(m[:, None], gyr, self.last_gyr)

    def transition(self, gyr, dt, counts, last_gyr=None):
        """The transition (B, 3, 3) of sensor-frame vectors over up to K samples per segment (as
        :meth:`isptrack.fusion.Zhu2004.transition`), the state untouched."""
        on = np.arange(gyr.shape[1])[None, :] < np.asarray(counts)[:, None]
        return rot.chain(rot.rotvec_to_matrix(np.asarray(gyr, dtype=float) * (-np.where(on, dt, 0.0))[:, :, None]))

    def matrix(self, dt_ahead=None, pre=None, gyr=None):
        """R_world_sensor (B, 3, 3), optionally propagated ``dt_ahead`` s with the last gyro sample (or
        ``gyr``), after the transition ``pre`` of samples not consumed yet."""
        if dt_ahead is None and pre is None:
            return self.R
        w = self.last_gyr if gyr is None else gyr
        Phi = rot.rotvec_to_matrix(-w * np.asarray(0.0 if dt_ahead is None else dt_ahead, dtype=float)[..., None])
        if pre is not None:
            Phi = Phi @ pre
        return self.R @ np.swapaxes(Phi, 1, 2)       # sensor-frame vectors turn by Phi, so R by Phi^T

    def quat(self, dt_ahead=None, pre=None, gyr=None):
        return rot.quat_from_matrix(self.matrix(dt_ahead, pre, gyr))
