"""The sample row every layer passes on: one float64 row per sample, ``[t, gyr xyz, acc xyz, mag xyz]``.

``t`` is the host time (monotonic ns) once a sample is aligned (ports, the I/O process's frames, the
tracker's queue, calibration captures; the simulator's ``last_rows`` carry true time in ns); gyro in
rad/s, accelerometer in m/s^2, magnetometer in uT, all in the sensor's axes. Arrays of rows are (n, WIDTH)
for one segment or (S, K, WIDTH) padded for S segments. Index a row's parts with these names, never raw
numbers: ``rows[..., GYR]``.
"""

from __future__ import annotations

import numpy as np

T = 0                      # host time, ns
GYR = slice(1, 4)          # rad/s
ACC = slice(4, 7)          # m/s^2
MAG = slice(7, 10)         # uT
WIDTH = 10
GYR0, ACC0, MAG0 = 1, 4, 7  # first columns, for the compiled kernels' loops


def make(t: np.ndarray, gyr: np.ndarray, acc: np.ndarray, mag: np.ndarray) -> np.ndarray:
    """Rows (n, WIDTH) from times (n,) and the three sensors' samples (n, 3)."""
    out = np.empty((len(t), WIDTH))
    out[:, T] = t
    out[:, GYR] = gyr
    out[:, ACC] = acc
    out[:, MAG] = mag
    return out


def empty(*shape: int) -> np.ndarray:
    """Zeroed rows of shape (*shape, WIDTH)."""
    return np.zeros(shape + (WIDTH,))
