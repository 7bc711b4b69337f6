"""Per-segment orientation fusion, batched over segments.

Every filter has the same online interface, over arrays of shape (B, 3) for B segments:

- ``update(gyr, acc, mag, dt, mask=None)``: consume one sample per segment (rad/s, m/s^2, uT; dt in s
  since that segment's previous sample); segments where ``mask`` is False are left untouched;
- ``quat(dt_ahead=None)``: orientation R_world_sensor as [w, x, y, z] (B, 4), east-north-up world,
  optionally propagated ``dt_ahead`` seconds further with the last gyro sample without changing state;
- ``flags``: (B,) uint8 bit set of :data:`FLAG_ACC` / :data:`FLAG_MAG` (measurement down-weighted this
  sample) and :data:`FLAG_FADING` (fading memory active).

:func:`estimate` runs a filter over a whole recording.
"""

from __future__ import annotations

import numpy as np

from isptrack.fusion.baselines import AccMag, GyroIntegration
from isptrack.fusion.zhu2004 import (
    FLAG_ACC,
    FLAG_FADING,
    FLAG_MAG,
    BiasParams,
    Zhu2004,
    Zhu2004Bias,
    Zhu2004Params,
)

METHODS = ("zhu2004", "zhu2004_fading", "zhu2004_bias", "gyro", "accmag")
DEFAULT = "zhu2004_bias"

__all__ = ["METHODS", "make_filter", "estimate", "Zhu2004", "Zhu2004Params", "Zhu2004Bias", "BiasParams", "DEFAULT", "GyroIntegration", "AccMag",
           "FLAG_ACC", "FLAG_MAG", "FLAG_FADING"]


def make_filter(method: str, n: int, params: Zhu2004Params | None = None, rate_hz: float = 100.0):
    """A filter for ``n`` segments. ``method``: one of :data:`METHODS`."""
    if method == "zhu2004":
        return Zhu2004(n, params or Zhu2004Params.plain(), rate_hz)
    if method == "zhu2004_fading":
        return Zhu2004(n, params or Zhu2004Params(), rate_hz)
    if method == "zhu2004_bias":
        return Zhu2004Bias(n, params or BiasParams(), rate_hz)
    if method == "gyro":
        return GyroIntegration(n)
    if method == "accmag":
        return AccMag(n)
    raise ValueError(f"unknown fusion method {method!r} (known: {', '.join(METHODS)})")


def estimate(gyr, acc, mag, rate_hz: float, method: str = DEFAULT,
             params: Zhu2004Params | None = None, return_flags: bool = False):
    """Batch estimation over a recording: (N, 3) arrays (rad/s, m/s^2, uT) sampled at ``rate_hz`` ->
    (N, 4) quaternions sensor -> east-north-up, [w, x, y, z] (and (N,) flags when asked)."""
    gyr = np.asarray(gyr, dtype=float)
    acc = np.asarray(acc, dtype=float)
    mag = np.asarray(mag, dtype=float)
    n = len(gyr)
    f = make_filter(method, 1, params, rate_hz)
    out = np.empty((n, 4))
    flags = np.empty(n, dtype=np.uint8)
    dt = np.array([1.0 / rate_hz])
    for k in range(n):
        f.update(gyr[k:k + 1], acc[k:k + 1], mag[k:k + 1], dt)
        out[k] = f.quat()[0]
        flags[k] = f.flags[0]
    return (out, flags) if return_flags else out
