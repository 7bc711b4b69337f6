"""Per-segment orientation fusion, batched over segments.

Every filter has the same online interface, over arrays of shape (B, 3) for B segments:

- ``update(gyr, acc, mag, dt, mask=None)``: consume one sample per segment (rad/s, m/s^2, uT; dt in s
  since that segment's previous sample); segments where ``mask`` is False are left untouched;
- ``matrix(dt_ahead=None, pre=None, gyr=None)``: orientation R_world_sensor (B, 3, 3), east-north-up world, optionally
  propagated ``dt_ahead`` seconds further with the last gyro sample without changing state;
  ``quat(dt_ahead=None)`` the same as [w, x, y, z] (B, 4); ``last_gyr`` (B, 3) the last gyro sample;
- ``transition(gyr, dt, counts)`` (not ``accmag``): the gyro prediction over (B, K) samples alone, as a
  (B, 3, 3) transition that ``matrix(dt_ahead, pre=C, gyr=newest)`` applies, the state untouched (the
  tracker's multi-rate mode);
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
    RobustParams,
    Zhu2004,
    Zhu2004Bias,
    Zhu2004Params,
    Zhu2004Robust,
)

# the one table from method to its tunables (None: nothing to tune); the configuration's choices follow it
PARAMS = {"zhu2004_robust": RobustParams, "zhu2004_bias": BiasParams, "zhu2004": Zhu2004Params.plain,
          "zhu2004_fading": Zhu2004Params, "gyro": None, "accmag": None}
METHODS = tuple(PARAMS)
DEFAULT = "zhu2004_robust"

__all__ = ["METHODS", "PARAMS", "DEFAULT", "make_params", "make_filter", "estimate", "estimate_many", "Zhu2004",
           "Zhu2004Params", "Zhu2004Bias", "BiasParams", "GyroIntegration", "AccMag", "FLAG_ACC", "FLAG_MAG",
           "FLAG_FADING"]


def make_params(method: str, **overrides) -> Zhu2004Params | None:
    """The method's tunables (:data:`PARAMS`) with ``overrides`` (noise densities from the configuration);
    None for a method without any. ValueError for an unknown method."""
    if method not in PARAMS:
        raise ValueError(f"unknown fusion method {method!r} (known: {', '.join(METHODS)})")
    factory = PARAMS[method]
    return None if factory is None else factory(**overrides)


def make_filter(method: str, n: int, params: Zhu2004Params | None = None, rate_hz: float = 100.0,
                compiled: bool | None = None):
    """A filter for ``n`` segments. ``method``: one of :data:`METHODS`:

    - ``zhu2004``: the paper's linear Kalman filter as printed (fixed noises);
    - ``zhu2004_fading``: with the paper's proposed fading memory and adaptive measurement noise;
    - ``zhu2004_bias``: state [g; H; b] with the gyro bias, adaptive measurement noise;
    - ``zhu2004_robust`` (default): ``zhu2004_bias`` with gravity measured from the accelerometer
      low-passed in the gyro-stabilised frame, a heading-only magnetometer and rest-detected bias;
    - ``gyro``, ``accmag``: the paper's two comparison methods.

    ``compiled``: the compiled step or the numpy reference for this filter (default ``kernels.ENABLED``).
    """
    cls = {"zhu2004": Zhu2004, "zhu2004_fading": Zhu2004, "zhu2004_bias": Zhu2004Bias,
           "zhu2004_robust": Zhu2004Robust}.get(method)
    if cls is not None:
        return cls(n, params or make_params(method), rate_hz, compiled)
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
    if isinstance(f, Zhu2004):                 # the batch API: compiled, one call for the whole recording
        q, fl = f.run(gyr[:, None], acc[:, None], mag[:, None], np.full((n, 1), 1.0 / rate_hz))
        return (q[:, 0], fl[:, 0]) if return_flags else q[:, 0]
    out = np.empty((n, 4))
    flags = np.empty(n, dtype=np.uint8)
    dt = np.array([1.0 / rate_hz])
    for k in range(n):
        f.update(gyr[k:k + 1], acc[k:k + 1], mag[k:k + 1], dt)
        out[k] = f.quat()[0]
        flags[k] = f.flags[0]
    return (out, flags) if return_flags else out


def estimate_many(recordings, rate_hz: float, method: str = DEFAULT, params: Zhu2004Params | None = None):
    """:func:`estimate` over several recordings at once, one filter lane each (one numpy call per sample
    index for all of them): ``recordings`` is a list of (gyr, acc, mag) arrays of shapes (N_i, 3); returns
    the list of (N_i, 4) quaternions."""
    n = len(recordings)
    lens = np.array([len(r[0]) for r in recordings])
    N = int(lens.max())
    G = np.zeros((N, n, 3))
    A = np.zeros((N, n, 3))
    M = np.zeros((N, n, 3))
    for i, (g, a, m) in enumerate(recordings):
        G[:lens[i], i], A[:lens[i], i], M[:lens[i], i] = g, a, m
    f = make_filter(method, n, params, rate_hz)
    out = np.empty((N, n, 4))
    dt = np.full(n, 1.0 / rate_hz)
    full = lens == N
    for k in range(N):
        mask = None if full.all() else (k < lens)
        f.update(G[k], A[k], M[k], dt, mask)
        out[k] = f.quat()
    return [out[:lens[i], i] for i in range(n)]
