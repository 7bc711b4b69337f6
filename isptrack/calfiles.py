"""The shapes of the calibration files the daemon keeps (its state directory): the body's mount
calibration (``calibration.json``, :class:`isptrack.body.MountCalibration`) and each ISP's sensor
calibration (``sensors/<serial>.json``, :class:`isptrack.calib.SensorCalibration`).

A file is checked whole before any of it is used: JSON that is not an object, a missing field, an array
of the wrong shape, a value that is not finite, a rotation that is not one, a soft-iron matrix that
cannot be inverted: each is a :class:`CalibrationFileError` (a ValueError) naming the field, which the
daemon logs with the file's name and then ignores the file (docs/calibration.md).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, ValidationError, field_validator, model_validator


class CalibrationFileError(ValueError):
    """A calibration file that does not hold what it should; the message names the field."""


def _array(v: Any, shape: tuple[int, ...], what: str) -> list:
    a = np.asarray(v, dtype=float) if not isinstance(v, (str, bytes, dict)) else None
    if a is None or a.shape != shape:
        raise ValueError(f"must be {what} (an array of shape {shape})")
    if not np.isfinite(a).all():
        raise ValueError("must hold finite numbers")
    return a.tolist()


def _rotations(v: Any) -> list:
    a = np.asarray(v, dtype=float) if isinstance(v, list) else None
    if a is None or a.ndim != 3 or a.shape[1:] != (3, 3) or not np.isfinite(a).all():
        raise ValueError("must be a list of 3x3 rotation matrices")
    if not np.allclose(a @ np.swapaxes(a, 1, 2), np.eye(3), atol=1e-6) or not np.allclose(np.linalg.det(a), 1.0,
                                                                                          atol=1e-6):
        raise ValueError("must be rotation matrices (orthonormal, determinant 1)")
    return a.tolist()


class _File(BaseModel):
    model_config = ConfigDict(extra="ignore")


class MountCalibrationFile(_File):
    segments: list[str]
    R_sensor_seg: list
    heading_rad: float
    residual_deg: dict[str, float] = {}
    npose_R_sensor_seg: list | None = None
    npose_heading_rad: float | None = None
    functional: dict | None = None
    confidence: list[float] | None = None

    @field_validator("segments")
    @classmethod
    def _segments(cls, v):
        if not v or len(set(v)) != len(v):
            raise ValueError("must name each segment once")
        return v

    @field_validator("R_sensor_seg", "npose_R_sensor_seg")
    @classmethod
    def _rot(cls, v):
        return None if v is None else _rotations(v)

    @field_validator("heading_rad", "npose_heading_rad")
    @classmethod
    def _finite(cls, v):
        if v is not None and not np.isfinite(v):
            raise ValueError("must be finite")
        return v

    @model_validator(mode="after")
    def _shapes(self):
        S = len(self.segments)
        for name in ("R_sensor_seg", "npose_R_sensor_seg", "confidence"):
            v = getattr(self, name)
            if v is not None and len(v) != S:
                raise ValueError(f"{name} has {len(v)} entries for {S} segments")
        if (self.npose_R_sensor_seg is None) != (self.npose_heading_rad is None):
            raise ValueError("npose_R_sensor_seg and npose_heading_rad come together")
        if self.confidence is not None and not all(0.0 <= c <= 1.0 for c in self.confidence):
            raise ValueError("confidence must be within 0..1")
        return self


class SensorCalibrationFile(_File):
    serial: str
    acc_offset: list = [0.0, 0.0, 0.0]
    acc_scale: list = [1.0, 1.0, 1.0]
    gyr_bias: list = [0.0, 0.0, 0.0]
    mag_offset: list = [0.0, 0.0, 0.0]
    mag_soft: list = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    quality: dict = {}

    @field_validator("acc_offset", "acc_scale", "gyr_bias", "mag_offset")
    @classmethod
    def _vec(cls, v):
        return _array(v, (3,), "three numbers")

    @field_validator("mag_soft")
    @classmethod
    def _soft(cls, v):
        a = _array(v, (3, 3), "a 3x3 matrix")
        if abs(np.linalg.det(np.asarray(a))) < 1e-6:
            raise ValueError("must be invertible")
        return a

    @field_validator("acc_scale")
    @classmethod
    def _scale(cls, v):
        if not all(0.5 < s < 2.0 for s in v):
            raise ValueError("scale factors must be within 0.5..2")
        return v


def check(model: type[_File], data: Any) -> _File:
    """``data`` (parsed JSON) as ``model``, or :class:`CalibrationFileError` naming what is wrong."""
    if not isinstance(data, dict):
        raise CalibrationFileError(f"expected a JSON object, found {type(data).__name__}")
    try:
        return model.model_validate(data)
    except ValidationError as e:
        errs = "; ".join(f"{'.'.join(str(x) for x in err['loc']) or '<file>'}: {err['msg']}" for err in e.errors())
        raise CalibrationFileError(errs) from None
