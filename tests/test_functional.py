"""Calibration from motion, body dimensions and recovery after a lost track, tested the way packs are
worn: every pack at any angle (run_body's default; the lower trunk's too), the subject facing anywhere,
the whole pipeline from simulated sensor samples through the tracker."""

import numpy as np
import pytest

from isptrack import rotations as rot
from isptrack.body import SEGMENTS, Geometry, MountCalibration
from isptrack.config import ConfigError, loads
from isptrack.functional import AxisStats, FunctionalParams
from isptrack.sim.motion import make_motion
from isptrack.sim.sensors import SensorParams
from isptrack.sim.session import run_body
from isptrack.tracker import FLAG_MOUNT_UNCERTAIN, FLAG_RECOVERING

SEGS = list(SEGMENTS)


def _frames(d_deg, flex, twist=None):
    """Segment orientations of thigh_r and shank_r, the foot with the shank (the rest identity) for a knee
    flexing by ``flex`` (N,), with both estimated frames turned by d about their long axes; ``twist`` a
    second DoF in the child."""
    n = len(flex)
    R = np.repeat(np.eye(3)[None, None], n, 0).repeat(len(SEGS), 1)
    Rz = rot.rot_z(np.radians(d_deg))
    knee = rot.rot_axis_angle(np.array([1.0, 0, 0]), -flex)
    if twist is not None:
        knee = knee @ rot.rot_z(twist)
    R[:, SEGS.index("thigh_r")] = Rz
    R[:, SEGS.index("shank_r")] = R[:, SEGS.index("foot_r")] = knee @ Rz
    return R


def test_a_flexing_hinge_gives_the_turn_of_both_frames_and_a_still_one_is_refused():
    st = AxisStats(SEGS)
    flex = 0.6 + 0.5 * np.sin(np.linspace(0, 20, 500))
    st.add_batch(_frames(12.0, flex), 0.01)
    fits = {(f.joint, f.segment): f for f in st.fits()}
    for seg in ("thigh_r", "shank_r"):
        f = fits[("knee_r", seg)]
        assert f.usable and abs(np.degrees(f.d) - 12.0) < 1e-6, f
    res = st.solve()
    assert abs(np.degrees(res.heading_error) - 12.0) < 1e-6
    assert np.allclose(np.degrees(res.d), 12.0) and res.confidence.min() > 0.9
    # no flexion: refused, saying what to do
    st = AxisStats(SEGS)
    st.add_batch(_frames(12.0, np.full(300, 0.3)), 0.01)
    res = st.solve()
    assert not res.ok and any("knee_r did not flex enough (walk a few steps or squat)" == m for m in res.missing)


def test_the_parent_side_holds_when_the_child_also_twists():
    # an elbow-like 2-DoF joint: flexion about the parent's x, a twist about the child's long axis
    st = AxisStats(SEGS)
    t = np.linspace(0, 20, 800)
    st.add_batch(_frames(-20.0, 0.6 + 0.5 * np.sin(t), twist=0.4 * np.sin(0.37 * t)), 0.01)
    fits = {(f.joint, f.segment): f for f in st.fits()}
    assert abs(np.degrees(fits[("knee_r", "thigh_r")].d) + 20.0) < 1e-6
    assert not fits[("knee_r", "shank_r")].usable       # its plane is smeared by the twist


def _run(motion, dur=12.0, seed=11, heading=None, **kw):
    h = np.random.default_rng(seed).uniform(-180, 180) if heading is None else heading
    mot = make_motion(motion, hold_s=2.0, heading_deg=h, seed=seed, **kw.pop("motion_kw", {}))
    return run_body(mot, dur, seed=seed, **kw)


def test_askew_packs_random_facing_ideal_sensors_ordinary_movement():
    on = _run("daily")
    s = on.summary(6.0)
    assert s["joint_rms_deg"] <= 0.5 and s["heading_rms_deg"] <= 1.0, s
    off = _run("daily", functional="off")
    assert off.summary(6.0)["joint_rms_deg"] > 3.0          # the N-pose alone: the lower trunk's yaw everywhere
    # the confidence went up and the flag went away once the joints had moved
    tr = on.tracker
    assert tr.calibration.confidence.min() > 0.5 and tr.calibration.functional is not None
    assert (on.flags[0] & FLAG_MOUNT_UNCERTAIN).any() and not (on.flags[-1] & FLAG_MOUNT_UNCERTAIN).any()


def test_a_body_with_its_own_dimensions():
    dims = dict(hip_height=0.84, knee_height=0.45, ankle_height=0.07, shoulder_height=1.33, shoulder_width=0.36,
                elbow_span=0.94, wrist_span=1.38, arm_span=1.62, hip_width=0.30, foot_length=0.24, neck=0.04)
    geom = Geometry.from_dimensions(1.62, dims)
    mot = make_motion("daily", geometry=geom, hold_s=2.0, heading_deg=140.0, seed=4)
    r = run_body(mot, 12.0, seed=4, geometry=Geometry.from_dimensions(1.62, dims))
    s = r.summary(6.0)
    assert s["joint_rms_deg"] <= 0.5 and s["position_rms_m"] <= 0.01, s
    # the default (height-only) model is centimetres off for the same body
    wrong = run_body(mot, 12.0, seed=4, geometry=Geometry.from_height(1.62))
    assert wrong.summary(6.0)["position_rms_m"] > 2 * s["position_rms_m"] + 0.01


def test_real_sensor_errors_walking():
    r = _run("walk", dur=14.0, sensors=SensorParams())
    s = r.summary(8.0)
    assert s["joint_rms_deg"] <= 2.0 and s["position_rms_m"] <= 0.02, s


def test_a_foot_turned_out_in_the_npose_is_found_by_its_ankle():
    # the guided procedure's squat flexes the ankles enough (walking alone does not: 0.019 rad^2)
    r = _run("functional", dur=16.0, seed=5, motion_kw=dict(npose_twist_deg={"foot_r": 15.0}))
    i = SEGS.index("foot_r")
    err = np.sqrt(np.mean(r.heading_errors_deg(11.0)[:, i] ** 2))     # the squat is over by 9.5 s
    assert err < 3.5, err
    assert r.summary(11.0)["joint_rms_deg"] < 1.0
    off = _run("functional", dur=16.0, seed=5, motion_kw=dict(npose_twist_deg={"foot_r": 15.0}),
               tracker_kw=dict(functional_params=FunctionalParams(own_deg=180.0)))
    assert np.sqrt(np.mean(off.heading_errors_deg(11.0)[:, i] ** 2)) > 10.0     # the body's heading alone


def test_recovery_after_a_saturated_gyro():
    lsb = np.radians(1000.0) / 32767            # a +-1000 deg/s part: the flicks peak at 1700 deg/s
    kw = dict(motion_kw=dict(start_s=3.0, flicks=2), heading=30.0, functional="off",
              heading_rad=np.radians(30.0), gyr_lsb=lsb, sensors=SensorParams())
    r = _run("flick", dur=10.0, seed=1, **kw)
    i = SEGS.index("hand_r")
    e = r.orientation_errors_deg()[:, i]
    end = 2.0 + 3.0 + 1.0                        # hold, start, two flicks of 0.5 s
    after = r.t >= end + 2.0
    assert e[r.t < 4.9].max() < 1.0
    assert e[after].max() <= 2.0, e[after].max()
    assert r.tracker.recoveries[i] >= 1 and r.tracker.saturated[i] > 0
    flagged = r.t[(r.flags[:, i] & FLAG_RECOVERING) > 0]
    assert len(flagged) and flagged.min() < end and flagged.max() > end
    assert r.tracker.recoveries.sum() == r.tracker.recoveries[i]       # no other segment restarted
    # without the recovery (no range known, no disagreement test) the hand stays lost
    lost = _run("flick", dur=10.0, seed=1, tracker_kw=dict(gyr_range_rps=1e9, recover_deg=180.0), **kw)
    assert lost.orientation_errors_deg()[lost.t >= end + 2.0, i].min() > 10.0


def test_dimensions_geometry_and_config():
    g = Geometry.from_dimensions(1.80, dict(hip_height=0.95, knee_height=0.50, ankle_height=0.08, sole=0.02))
    assert g.offset["lower_trunk"][2] == pytest.approx(0.97)
    assert -g.distal["thigh_r"][2] == pytest.approx(0.45) and -g.distal["shank_r"][2] == pytest.approx(0.42)
    assert g.distal["foot_r"][2] == pytest.approx(-0.10)
    g = Geometry.from_dimensions(1.70, dict(shoulder_width=0.40, elbow_span=1.00), offsets={"head": (0, 0.02, 0.3)})
    assert g.offset["upper_arm_r"][0] == pytest.approx(0.20) and -g.distal["upper_arm_l"][2] == pytest.approx(0.30)
    assert np.allclose(g.offset["head"], [0, 0.02, 0.3])
    with pytest.raises(ValueError, match="must increase"):
        Geometry.from_dimensions(1.7, dict(hip_height=0.5, knee_height=0.6))
    base = '[[isp]]\nsegment = "head"\nport = "sim://head"\n'
    with pytest.raises(ConfigError, match="body.dimensions.*waist"):
        loads('[body.dimensions]\nwaist = 0.8\n' + base)
    with pytest.raises(ConfigError, match="body.dimensions.*increase"):
        loads('[body.dimensions]\nhip_height = 0.5\nknee_height = 0.6\n' + base)
    cfg = loads('[body]\nheight_m = 1.6\n[body.dimensions]\nhip_height = 0.85\n' + base)
    assert cfg.body.geometry().offset["lower_trunk"][2] == pytest.approx(0.85)


def test_a_refined_calibration_persists_with_its_npose():
    r = _run("daily", dur=8.0)
    cal = r.tracker.calibration
    back = MountCalibration.from_dict(cal.to_dict())
    assert np.allclose(back.R_sensor_seg, cal.R_sensor_seg) and np.allclose(back.npose_R_sensor_seg,
                                                                          cal.npose_R_sensor_seg)
    assert back.functional == cal.functional and np.allclose(back.confidence, cal.confidence)
    assert abs(back.heading_rad - back.npose_heading_rad) > np.radians(3)
    # an N-pose-only file of an earlier release still loads
    old = {"segments": SEGS, "R_sensor_seg": np.repeat(np.eye(3)[None], 15, 0).tolist(), "heading_rad": 0.2}
    c = MountCalibration.from_dict(old)
    assert c.functional is None and np.allclose(c.npose_R_sensor_seg, c.R_sensor_seg) and c.confidence.max() == 0
    assert FunctionalParams().min_excitation > 0


def test_a_magnet_near_the_thigh_the_knee_holds_its_heading():
    from isptrack.sim.sensors import Disturbance
    from isptrack.tracker import FLAG_HEADING_HELD
    dist = (Disturbance("thigh_r", 8.0, 14.0, (15.0, 10.0, -5.0)),)
    r = _run("walk", dur=16.0, seed=3, sensors=SensorParams(), disturbances=dist)
    je = dict(zip(r.body.joints, np.sqrt((r.joint_errors_deg(8.0) ** 2).mean(0))))
    assert je["hip_r"] <= 3.0 and je["knee_r"] <= 3.0, je
    i = SEGS.index("thigh_r")
    held = r.t[(r.flags[:, i] & FLAG_HEADING_HELD) > 0]
    assert len(held) and held.min() >= 8.0 and held.min() < 9.0
    assert not (r.flags[:, SEGS.index("shank_r")] & FLAG_HEADING_HELD).any()
    # held by nothing, the thigh's joints are several degrees off
    free = _run("walk", dur=16.0, seed=3, sensors=SensorParams(), disturbances=dist,
                tracker_kw=dict(hold_heading=False))
    je = dict(zip(free.body.joints, np.sqrt((free.joint_errors_deg(8.0) ** 2).mean(0))))
    assert je["hip_r"] > 4.0 and je["knee_r"] > 4.0, je


class _SwingFlick:
    """A walk whose right arm swings hard (the hand never still for 0.1 s) and whose hand is flicked about
    its forward axis past a +-1000 deg/s gyro's range (1700 deg/s peaks) from 4 s after the hold."""

    @staticmethod
    def make(seed):
        from isptrack.sim.motion import Flick, Walk

        class SwingFlick(Walk):
            name = "swing_flick"

            def __init__(self, *a, **k):
                super().__init__(*a, **k)
                self.flick = Flick(*a, start_s=4.0, flicks=3, period_s=0.5, **k)

            def joint_rotvecs(self, t):
                out = super().joint_rotvecs(t)
                ph = 2 * np.pi * t / self.period
                z = np.zeros_like(t)
                out["upper_arm_r"] = np.stack([-0.9 * np.sin(ph), z - 0.1, z], -1)
                out["lower_arm_r"] = np.stack([0.9 + 0.5 * np.sin(ph + 0.5), z, z], -1)
                out["hand_r"] = out["hand_r"] + self.flick.joint_rotvecs(t)["hand_r"]
                return out
        return SwingFlick(hold_s=2.0, heading_deg=30.0, seed=seed)


def test_recovery_while_moving_a_swinging_hand_comes_back_without_standing_still():
    """The gyro saturates on every flick of a hand that swings with its arm: its track comes back within
    2 s of the last flick though it never stands still (the lost angle is about the saturated axis, and
    the magnetometer, which the hand's acceleration does not disturb, tells how much), flagged; without
    it the hand stays lost until it stops."""
    lsb = np.radians(1000.0) / 32767
    kw = dict(seed=2, sensors=SensorParams(), functional="off", heading_rad=np.radians(30.0), gyr_lsb=lsb)
    i = SEGS.index("hand_r")
    r = run_body(_SwingFlick.make(2), 12.0, **kw)
    e = r.orientation_errors_deg()[:, i]
    end = 2.0 + 4.0 + 1.5                         # hold, start, three flicks of 0.5 s
    assert r.tracker.saturated[i] > 0 and r.tracker.recoveries_moving[i] >= 1
    # back to what the fusion gives this hard-swinging hand before any flick (about 4 deg), within 2 s
    before = np.sqrt(np.mean(e[(r.t > 3.0) & (r.t < 5.9)] ** 2))
    after = np.sqrt(np.mean(e[r.t >= end + 2.0] ** 2))
    assert after <= before + 1.0 and after < 6.0, (before, after)
    flagged = r.t[(r.flags[:, i] & FLAG_RECOVERING) > 0]
    assert len(flagged) and flagged.max() > end - 0.5
    assert r.tracker.recoveries.sum() == r.tracker.recoveries[i]       # no other segment restarted
    import isptrack.tracker as T
    saved = T.RECOVER_AFTER_S
    T.RECOVER_AFTER_S = 1e9                        # the stillness-only recovery of before
    try:
        still = run_body(_SwingFlick.make(2), 12.0, **kw)
    finally:
        T.RECOVER_AFTER_S = saved
    e0 = still.orientation_errors_deg()[:, i]
    assert np.sqrt(np.mean(e0[still.t >= end + 2.0] ** 2)) > 4 * after
