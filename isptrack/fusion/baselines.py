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

    def matrix(self, dt_ahead=None):
        """R_world_sensor (B, 3, 3) of the last sample (no memory, so nothing to propagate)."""
        return self.R

    def quat(self, dt_ahead=None):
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

    def matrix(self, dt_ahead=None):
        """R_world_sensor (B, 3, 3), optionally propagated ``dt_ahead`` s with the last gyro sample."""
        if dt_ahead is None:
            return self.R
        return self.R @ rot.rotvec_to_matrix(self.last_gyr * np.asarray(dt_ahead, dtype=float)[..., None])

    def quat(self, dt_ahead=None):
        return rot.quat_from_matrix(self.matrix(dt_ahead))
