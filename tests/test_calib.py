import numpy as np
import pytest

from isptrack import calib
from isptrack import rotations as rot
from isptrack.sim.motion import make_motion
from isptrack.sim.sensors import DeviceParams, EmulatedIsp, SensorParams

I15 = np.repeat(np.eye(3)[None], 15, 0)


def record(motion, params, dur, seed=2, rate=100.0, **kw):
    e = EmulatedIsp(make_motion(motion, hold_s=0.5, **kw), "hand_r", DeviceParams(rate_hz=rate), params, seed=seed)
    _, t = e.pending(dur)
    acc, gyr, mag = e.measure(t)
    return e, t, acc, gyr, mag


def test_magnetometer_fit_recovers_hard_and_soft_iron_and_fixes_heading():
    p = SensorParams(mag_hard=6.0, mag_soft=0.05)
    e, t, acc, gyr, mag = record("tumble", p, 60)
    f = calib.fit_magnetometer(mag, field_ut=50.0)
    np.testing.assert_allclose(f.offset_ut, e.model.hard, atol=1.0)          # hard iron within 1 uT
    np.testing.assert_allclose(f.soft @ e.model.soft, np.eye(3), atol=0.01)  # soft iron undone
    assert f.residual_ut < 0.5 and f.coverage > 0.9
    # heading from accelerometer and magnetometer alone, before and after
    R, _, _ = e.truth(t)
    def heading_err(m):
        qe = rot.quat_mul(rot.quat_from_matrix(rot.triad(acc, m)), rot.quat_conj(rot.quat_from_matrix(R)))
        still = np.linalg.norm(gyr, axis=1) < 0.3
        return np.degrees(np.sqrt(np.mean((2 * np.arctan(np.abs(qe[:, 3] / qe[:, 0])))[still] ** 2)))
    before = heading_err(mag)
    after = heading_err((mag - f.offset_ut) @ f.soft.T)
    assert before > 5.0 and after < before / 3, (before, after)


def test_magnetometer_fit_refuses_without_rotation():
    e, t, acc, gyr, mag = record("wave", SensorParams(), 20)
    with pytest.raises(calib.FitError, match="not turned enough"):
        calib.fit_magnetometer(mag)


def test_accelerometer_six_pose_fit():
    p = SensorParams(acc_bias=0.15, acc_scale=0.02, acc_cross=0.0)
    e, t, acc, gyr, mag = record("faces", p, 20, dwell_s=2.0)
    poses = calib.still_windows(acc, gyr, 100.0)
    f = calib.fit_accelerometer(poses)
    np.testing.assert_allclose(f.offset_mps2, e.model.b_acc, atol=0.02)
    np.testing.assert_allclose(f.scale * np.diag(e.model.M_acc), 1.0, atol=0.003)
    assert f.poses >= 6 and f.residual_mps2 < 0.02
    with pytest.raises(calib.FitError, match="distinct still poses"):
        calib.fit_accelerometer(poses[:3])


def test_gyro_bias_at_rest_and_refusal_when_moving():
    p = SensorParams(gyr_bias=np.radians(1.0), gyr_bias_rw=0.0)
    e, t, acc, gyr, mag = record("npose", p, 15)
    f = calib.fit_gyro_bias(gyr, acc)
    # noise 0.5 deg/s per sample: the mean of 1,450 samples is good to 0.013 deg/s (1 sigma)
    np.testing.assert_allclose(f.bias_rps, e.model.b_gyr, atol=np.radians(0.05))
    e, t, acc, gyr, mag = record("wave", p, 5)
    with pytest.raises(calib.FitError, match="moved"):
        calib.fit_gyro_bias(gyr[-300:], acc[-300:])


def test_calibration_round_trip_and_application():
    c = calib.SensorCalibration("X1", acc_offset=np.array([0.1, 0, 0]), acc_scale=np.array([1.01, 1, 1]),
                                gyr_bias=np.array([0.01, 0, 0]), mag_offset=np.array([3.0, 0, 0]),
                                mag_soft=np.eye(3) * 0.98)
    c2 = calib.SensorCalibration.from_dict(c.to_dict())
    rows = np.array([[0.0, 0.01, 0, 0, 0.1, 0, 9.8, 3.0, 20, -45]])
    out = c2.apply_rows(rows)
    np.testing.assert_allclose(out[0, 1:4], 0, atol=1e-12)
    np.testing.assert_allclose(out[0, 4:7], [0, 0, 9.8])
    np.testing.assert_allclose(out[0, 7:10], [0, 19.6, -44.1])
