"""Per-ISP sensor calibration (pure): magnetometer hard and soft iron, accelerometer offset and scale,
gyro bias. Each fit reports its quality and refuses, with the reason, when the data cannot determine it.

A :class:`SensorCalibration` is applied where counts have become SI units:
acc' = S_a (acc - o_a), gyr' = gyr - b_g, mag' = A_m (mag - o_m). It is kept per ISP serial number.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from isptrack.rows import ACC, GYR, MAG

G = 9.80665


class FitError(ValueError):
    """The data cannot determine the calibration; the message says why and what to do."""


# 26 direction bins: the face, edge and corner directions of a cube
_BINS = np.array([[x, y, z] for x in (-1, 0, 1) for y in (-1, 0, 1) for z in (-1, 0, 1) if (x, y, z) != (0, 0, 0)],
                 dtype=float)
_BINS /= np.linalg.norm(_BINS, axis=1, keepdims=True)


MAG_FLOOR_UT = 5.0     # a field sample this close to the samples' mean points nowhere: noise, not turning


def coverage(v: np.ndarray, floor: float = 0.0) -> tuple[float, np.ndarray]:
    """Fraction of the 26 direction bins that the vectors v (N, 3) point into, and the missing bins (K, 3).
    Vectors shorter than ``floor`` point nowhere and count for no bin: mean-removed samples of a pack
    held still are noise of some 0.3 uT, whose directions fill every bin (:data:`MAG_FLOOR_UT`)."""
    n = np.linalg.norm(v, axis=1, keepdims=True)
    u = (v / np.maximum(n, 1e-12))[n[:, 0] >= max(floor, 1e-12)]
    hit = np.zeros(len(_BINS), dtype=bool)
    if len(u):
        hit[np.unique(np.argmax(u @ _BINS.T, axis=1))] = True
    return float(hit.mean()), _BINS[~hit]


def field_coverage(mag: np.ndarray) -> tuple[float, np.ndarray]:
    """:func:`coverage` of magnetometer samples (N, 3) uT: the field's directions about their mean, with
    the noise floor :data:`MAG_FLOOR_UT`."""
    m = np.asarray(mag, dtype=float)
    return coverage(m - m.mean(axis=0), MAG_FLOOR_UT)


def hint_for(missing: np.ndarray) -> str:
    """What to do to fill the missing direction bins, in words."""
    if len(missing) == 0:
        return "done: hold still"
    m = missing.mean(axis=0)
    axis = "xyz"[int(np.argmax(np.abs(m)))]
    sign = "+" if m[int(np.argmax(np.abs(m)))] >= 0 else "-"
    return f"rotate the pack so that its {sign}{axis} axis points along the field (north and down) as well"


@dataclass
class GyroFit:
    bias_rps: np.ndarray          # (3,)
    noise_rps: float              # std of the still record per axis
    samples: int


def fit_gyro_bias(gyr: np.ndarray, acc: np.ndarray, max_motion_rps: float = 0.02,
                  max_acc_std: float = 0.05, min_samples: int = 100) -> GyroFit:
    """Gyro bias from a still record: its mean. Refuses when the pack moved (gyro or accelerometer varied)."""
    gyr = np.asarray(gyr, dtype=float)
    acc = np.asarray(acc, dtype=float)
    if len(gyr) < min_samples:
        raise FitError(f"only {len(gyr)} samples: hold the pack still for longer")
    m = gyr.mean(axis=0)
    # means over chunks of 25 samples: white noise averages down, a turn or a knock does not
    n = len(gyr) // 25 * 25
    chunks = gyr[:n].reshape(-1, 25, 3).mean(axis=1)
    wob = np.sqrt(((chunks - m) ** 2).sum(1)).max()
    a_std = acc[:n].reshape(-1, 25, 3).mean(axis=1).std(axis=0).max()
    if a_std > max_acc_std or wob > max_motion_rps:
        raise FitError(f"the pack moved during the gyro calibration (rate spread {np.degrees(wob):.1f} deg/s, "
                       f"accelerometer std {a_std:.2f} m/s^2): put it down and keep it still")
    return GyroFit(m, float(gyr.std(axis=0).mean()), len(gyr))


@dataclass
class MagFit:
    offset_ut: np.ndarray         # (3,) hard iron
    soft: np.ndarray              # (3, 3) soft-iron correction A: |A (m - offset)| = field
    field_ut: float
    residual_ut: float            # RMS of |A (m - offset)| - field over the record
    coverage: float


def fit_magnetometer(mag: np.ndarray, field_ut: float | None = None, min_coverage: float = 0.6,
                     min_samples: int = 200) -> MagFit:
    """Ellipsoid fit: hard-iron offset and symmetric soft-iron matrix such that the corrected field has
    constant norm ``field_ut`` (the local field strength; by default the fit's own mean radius).

    Least squares on the quadric m^T M m + 2 n^T m + d = 0 (M symmetric positive definite), then
    offset = -M^-1 n and A = sqrt(M / r^2) scaled to the field. Refuses with too little rotation
    (coverage of direction bins below ``min_coverage``) or too few samples.
    """
    m = np.asarray(mag, dtype=float)
    if len(m) < min_samples:
        raise FitError(f"only {len(m)} samples: keep rotating the pack")
    cov, missing = field_coverage(m)
    if cov < min_coverage:
        raise FitError(f"the pack was not turned enough ({100 * cov:.0f} % of directions, need "
                       f"{100 * min_coverage:.0f} %): {hint_for(missing)}")
    x, y, z = m.T
    D = np.stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z], axis=1)
    coef, *_ = np.linalg.lstsq(D, np.ones(len(m)), rcond=None)
    a, b, c, f, g, h, p, q, r = coef
    M = np.array([[a, f, g], [f, b, h], [g, h, c]])
    nvec = np.array([p, q, r])
    w, V = np.linalg.eigh(M)
    if np.any(w <= 0):
        raise FitError("the samples do not lie on an ellipsoid (is a magnet moving with the pack?)")
    offset = -np.linalg.solve(M, nvec)
    k = 1.0 + offset @ M @ offset                 # (m - o)^T M (m - o) = k
    A = V @ np.diag(np.sqrt(w / k)) @ V.T         # |A (m - o)| = 1
    corr = (m - offset) @ A.T
    radius = np.linalg.norm(corr, axis=1)
    F = float(field_ut) if field_ut else float(np.mean(np.linalg.norm(m - offset, axis=1)))
    A = A * F
    resid = float(np.sqrt(np.mean((radius * F - F) ** 2)))
    return MagFit(offset, A, F, resid, cov)


@dataclass
class AccFit:
    offset_mps2: np.ndarray       # (3,)
    scale: np.ndarray             # (3,) per-axis factors: acc' = scale * (acc - offset)
    residual_mps2: float          # RMS of |acc'| - g over the poses
    poses: int


def still_windows(acc: np.ndarray, gyr: np.ndarray, rate_hz: float, window_s: float = 1.0,
                  max_rate_rps: float = 0.05, max_acc_std: float = 0.05) -> list[np.ndarray]:
    """Means of the non-overlapping windows of ``window_s`` in which the pack was still."""
    n = int(window_s * rate_hz)
    out = []
    for k in range(0, len(acc) - n + 1, n):
        a, g = acc[k:k + n], gyr[k:k + n]
        if np.linalg.norm(g, axis=1).max() < max_rate_rps + np.linalg.norm(g.mean(0)) and \
                a.std(axis=0).max() < max_acc_std:
            out.append(a.mean(axis=0))
    return out


def distinct_poses(means: list[np.ndarray], min_angle_deg: float = 30.0) -> list[np.ndarray]:
    """The still-window means whose directions are at least ``min_angle_deg`` apart."""
    keep: list[np.ndarray] = []
    for v in means:
        u = v / np.linalg.norm(v)
        if all(np.degrees(np.arccos(np.clip(u @ (k / np.linalg.norm(k)), -1, 1))) >= min_angle_deg for k in keep):
            keep.append(v)
    return keep


def fit_accelerometer(pose_means: list[np.ndarray], g: float = G, min_poses: int = 6) -> AccFit:
    """Offset and per-axis scale from still poses in several orientations: sum_i ((a_i - o_i) s_i)^2 = g^2
    for every pose, linear in (s_i^2, s_i^2 o_i, const). Needs poses with each axis up and down."""
    P = np.asarray(distinct_poses(list(pose_means)), dtype=float)
    if len(P) < min_poses:
        raise FitError(f"only {len(P)} distinct still poses, need {min_poses}: rest the pack on each of its six "
                       "faces for a second")
    if (P.max(axis=0) < 0.5 * g).any() or (P.min(axis=0) > -0.5 * g).any():
        raise FitError("every axis must point up once and down once: rest the pack on each of its six faces")
    x, y, z = P.T
    D = np.stack([x * x, y * y, z * z, -2 * x, -2 * y, -2 * z, np.ones(len(P))], axis=1)
    # solve D [A B C  A ox  B oy  C oz  K] = g^2 in least squares with K = A ox^2 + B oy^2 + C oz^2 free
    coef, *_ = np.linalg.lstsq(D, np.full(len(P), g * g), rcond=None)
    A, B, C, Ao, Bo, Co, K = coef
    s2 = np.array([A, B, C])
    if np.any(s2 <= 0):
        raise FitError("the poses are inconsistent (the pack moved, or was not resting on its faces)")
    o = np.array([Ao, Bo, Co]) / s2
    c0 = K - (s2 * o * o).sum()                  # the fit's constant: g^2 (1 - c0/g^2) scaling
    s = np.sqrt(s2 / (1.0 - c0 / (g * g)))
    corrected = (P - o) * s
    resid = float(np.sqrt(np.mean((np.linalg.norm(corrected, axis=1) - g) ** 2)))
    return AccFit(o, s, resid, len(P))


def _apply(out, rows, gyr_bias, acc_offset, acc_scale, mag_offset, mag_soft) -> None:
    """The calibration of rows (..., n, WIDTH) into out (the same shape), with parameters (3,) and (3, 3),
    or stacked (S, 1, 3) and (S, 3, 3) for rows (S, n, WIDTH)."""
    out[..., GYR] = rows[..., GYR] - gyr_bias
    out[..., ACC] = (rows[..., ACC] - acc_offset) * acc_scale
    d = rows[..., MAG] - mag_offset
    s = mag_soft[..., None, :, :] if mag_soft.ndim == 3 else mag_soft       # soft @ d, row by row
    out[..., MAG] = d[..., 0:1] * s[..., 0] + d[..., 1:2] * s[..., 1] + d[..., 2:3] * s[..., 2]


def calibration_arrays(cals: list) -> tuple[np.ndarray, ...]:
    """The parameters of SensorCalibrations ``cals`` (S,) stacked for :func:`apply_rows_many`."""
    return (np.stack([c.gyr_bias for c in cals])[:, None], np.stack([c.acc_offset for c in cals])[:, None],
            np.stack([c.acc_scale for c in cals])[:, None], np.stack([c.mag_offset for c in cals])[:, None],
            np.stack([c.mag_soft for c in cals]))


def apply_rows_many(rows: np.ndarray, params: tuple[np.ndarray, ...]) -> None:
    """Calibrate rows (S, n, WIDTH) of S segments in place, segment i by the i-th of :func:`calibration_arrays`:
    bit for bit what each one's ``apply_rows`` gives (in place: each field is read before it is written)."""
    _apply(rows, rows, *params)


@dataclass
class SensorCalibration:
    """Everything known about one ISP's sensors, kept per serial number. Identity until fitted."""

    serial: str
    acc_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    acc_scale: np.ndarray = field(default_factory=lambda: np.ones(3))
    gyr_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mag_offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    mag_soft: np.ndarray = field(default_factory=lambda: np.eye(3))
    quality: dict = field(default_factory=dict)     # per procedure: date and figures

    def apply_rows(self, rows: np.ndarray) -> np.ndarray:
        """Calibrate rows (n, WIDTH) of isptrack.rows (a new array). Element by element, in an order fixed
        whatever n (not a matrix product, whose rounding may depend on the batch): :func:`apply_rows_many`
        gives the same bits for many segments at once."""
        out = rows.copy()
        _apply(out, rows, self.gyr_bias, self.acc_offset, self.acc_scale, self.mag_offset, self.mag_soft)
        return out

    def set_gyro(self, f: GyroFit, date: str = ""):
        self.gyr_bias = f.bias_rps
        self.quality["gyro"] = {"date": date, "bias_dps": np.degrees(f.bias_rps).round(4).tolist(),
                                "noise_dps": round(float(np.degrees(f.noise_rps)), 4), "samples": f.samples}

    def set_magnetometer(self, f: MagFit, date: str = ""):
        self.mag_offset, self.mag_soft = f.offset_ut, f.soft      # |soft (m - offset)| = field_ut
        self.quality["magnetometer"] = {"date": date, "hard_iron_ut": f.offset_ut.round(3).tolist(),
                                        "field_ut": round(f.field_ut, 3), "residual_ut": round(f.residual_ut, 3),
                                        "coverage": round(f.coverage, 3)}

    def set_accelerometer(self, f: AccFit, date: str = ""):
        self.acc_offset, self.acc_scale = f.offset_mps2, f.scale
        self.quality["accelerometer"] = {"date": date, "offset_mps2": f.offset_mps2.round(4).tolist(),
                                         "scale": f.scale.round(5).tolist(), "residual_mps2": round(f.residual_mps2, 4),
                                         "poses": f.poses}

    def to_dict(self) -> dict:
        return {"serial": self.serial, "acc_offset": self.acc_offset.tolist(), "acc_scale": self.acc_scale.tolist(),
                "gyr_bias": self.gyr_bias.tolist(), "mag_offset": self.mag_offset.tolist(),
                "mag_soft": self.mag_soft.tolist(), "quality": self.quality}

    @classmethod
    def from_dict(cls, d) -> "SensorCalibration":
        """From its file's JSON, checked whole first (isptrack.calfiles: CalibrationFileError naming the
        field, a ValueError)."""
        from isptrack.calfiles import SensorCalibrationFile, check
        f = check(SensorCalibrationFile, d)
        a = lambda v: np.asarray(v, dtype=float)  # noqa: E731
        return cls(f.serial, a(f.acc_offset), a(f.acc_scale), a(f.gyr_bias), a(f.mag_offset), a(f.mag_soft),
                   dict(f.quality))
