import numpy as np
import pytest

from isptrack import fusion
from isptrack import rotations as rot
from isptrack.fusion import FLAG_MAG
from isptrack.sim.motion import make_motion
from isptrack.sim.sensors import DeviceParams, Disturbance, EmulatedIsp, SensorParams

I15 = np.repeat(np.eye(3)[None], 15, 0)


def record(motion, params, rate=100.0, dur=20.0, dist=()):
    e = EmulatedIsp(make_motion(motion, hold_s=1.0), "upper_trunk", DeviceParams(rate_hz=rate), params,
                    mounts=I15, disturbances=dist)
    _, t = e.pending(dur)
    acc, gyr, mag = e.measure(t)
    R, _, _ = e.truth(t)
    return t, gyr, acc, mag, rot.quat_from_matrix(R)


def errors(q, qt):
    qe = rot.quat_mul(q, rot.quat_conj(qt))
    w, z = np.abs(qe[:, 0]), qe[:, 3]
    tot = np.degrees(2 * np.arccos(np.clip(w, 0, 1)))
    inc = np.degrees(2 * np.arccos(np.clip(np.sqrt(w * w + z * z), 0, 1)))
    return tot, inc


@pytest.mark.parametrize("method", fusion.METHODS)
def test_every_method_tracks_the_noise_free_rotating_table(method):
    t, gyr, acc, mag, qt = record("table", SensorParams.ideal())
    q = fusion.estimate(gyr, acc, mag, 100.0, method)
    assert q.shape == (len(t), 4)
    tot, _ = errors(q, qt)
    limit = 1.5 if method == "accmag" else 0.3     # accmag sees the table's centripetal acceleration
    assert np.sqrt(np.mean(tot[t > 2] ** 2)) < limit


def test_gyro_integration_is_exact_on_ideal_data_and_kalman_filters_correct_bias():
    t, gyr, acc, mag, qt = record("random", SensorParams.ideal(gyr_bias=np.radians(0.5)), dur=30)
    tot_g, _ = errors(fusion.estimate(gyr, acc, mag, 100.0, "gyro"), qt)
    tot_k, _ = errors(fusion.estimate(gyr, acc, mag, 100.0, "zhu2004_fading"), qt)
    assert tot_g[-1] > 5.0             # 0.5 deg/s bias integrates into degrees of drift
    assert np.sqrt(np.mean(tot_k[t > 5] ** 2)) < 3.0


def _two_lanes_one_masked(method, motion, dur):
    """The batch estimate of a recording, and a 2-lane filter fed it online with lane 1 masked every other
    sample."""
    t, gyr, acc, mag, qt = record(motion, SensorParams(), dur=dur)
    qb = fusion.estimate(gyr, acc, mag, 100.0, method)
    f = fusion.make_filter(method, 2)
    for k in range(len(t)):
        f.update(np.repeat(gyr[k:k + 1], 2, 0), np.repeat(acc[k:k + 1], 2, 0), np.repeat(mag[k:k + 1], 2, 0),
                 np.full(2, 0.01), mask=np.array([True, k % 2 == 0]))
    return f, qb


def test_online_and_batch_agree_and_dt_ahead_propagates():
    f, qb = _two_lanes_one_masked("zhu2004", "wave", 5)
    np.testing.assert_allclose(f.quat()[0], qb[-1], atol=1e-12)
    assert not np.allclose(f.quat()[1], qb[-1], atol=1e-6)      # masked segment kept its own state
    q0 = f.quat()[0]
    q1 = f.quat(np.array([0.05, 0.05]))[0]
    R_pred = rot.matrix_from_quat(q0) @ rot.rotvec_to_matrix(f.last_gyr[0] * 0.05)
    np.testing.assert_allclose(rot.matrix_from_quat(q1), R_pred, atol=1e-9)


def test_fading_variant_flags_magnetic_disturbance_and_keeps_inclination():
    dist = (Disturbance("upper_trunk", 8.0, 14.0, (25.0, 10.0, 0.0)),)
    t, gyr, acc, mag, qt = record("table", SensorParams(mag_hard=0, mag_soft=0), dur=20, dist=dist)
    q, flags = fusion.estimate(gyr, acc, mag, 100.0, "zhu2004_fading", return_flags=True)
    on = (t > 8.2) & (t < 14)
    assert (flags[on] & FLAG_MAG).mean() > 0.9 and (flags[t < 7] & FLAG_MAG).mean() < 0.05
    qp = fusion.estimate(gyr, acc, mag, 100.0, "zhu2004")
    tot_f, inc_f = errors(q, qt)
    tot_p, _ = errors(qp, qt)
    assert tot_f[on].max() < tot_p[on].max()
    assert inc_f[on].max() < 2.0


def test_unknown_method():
    with pytest.raises(ValueError):
        fusion.make_filter("kalman9000", 1)


def test_robust_default_keeps_inclination_under_a_magnet_and_learns_bias_at_rest():
    dist = (Disturbance("upper_trunk", 8.0, 14.0, (25.0, 10.0, -20.0)),)
    t, gyr, acc, mag, qt = record("table", SensorParams(mag_hard=0, mag_soft=0), dur=20, dist=dist)
    _, _, _, mag0, _ = record("table", SensorParams(mag_hard=0, mag_soft=0), dur=20)
    _, inc = errors(fusion.estimate(gyr, acc, mag, 100.0), qt)          # the default method
    _, inc0 = errors(fusion.estimate(gyr, acc, mag0, 100.0), qt)        # the same without the magnet
    on = (t > 8) & (t < 14)
    assert np.abs(inc[on] - inc0[on]).max() < 0.05                      # the magnet never tilts the segment
    # at rest the bias converges within seconds
    e = EmulatedIsp(make_motion("npose"), "head", DeviceParams(rate_hz=100.0),
                    SensorParams.ideal(gyr_bias=np.radians(0.8), gyr_noise=np.radians(0.05)), mounts=I15, seed=3)
    _, t = e.pending(8.0)
    acc, gyr, mag = e.measure(t)
    f = fusion.make_filter(fusion.DEFAULT, 1)
    for k in range(len(t)):
        f.update(gyr[k:k + 1], acc[k:k + 1], mag[k:k + 1], np.array([0.01]))
    np.testing.assert_allclose(f.bias[0], e.model.b_gyr, atol=np.radians(0.05))


@pytest.mark.parametrize("method", fusion.METHODS)
def test_every_method_runs_in_the_tracker(method):
    from isptrack.tracker import Tracker
    tr = Tracker(["upper_trunk", "head"], method)
    rows = np.zeros((3, 10))
    rows[:, 0] = [1e7, 1.5e7, 2e7]
    rows[:, 6], rows[:, 8], rows[:, 9] = 9.80665, 21.0, -45.0
    tr.push(0, rows)
    tr.push(1, rows)
    res = tr.tick(int(2.5e7))
    assert res.valid.all() and np.allclose(np.linalg.norm(res.pose.quat, axis=1), 1.0)
    assert np.allclose(res.pose.joint_angle, 0.0, atol=1e-6)     # both packs agree: no joint rotation


def _swung_on_an_arm(r_s, rate=286.0, dur=40.0):
    """A sensor held still for 2 s, then swung up to +-60 deg at 1 Hz about the world's x axis (its own x
    axis), sitting at r_s (m, sensor axes) from that axis: gyro (interval means), accelerometer (gravity
    plus the lever's centripetal and tangential acceleration), magnetometer, and the true quaternions."""
    t = np.arange(int(dur * rate)) / rate
    ramp = np.clip((t - 2.0) / 3.0, 0.0, 1.0)
    th = np.radians(60.0) * ramp * ramp * np.sin(2 * np.pi * t)
    gyr = np.zeros((len(t), 3))
    gyr[1:, 0] = np.diff(th) * rate
    w = np.zeros((len(t), 3))
    w[:, 0] = np.gradient(th, 1 / rate)
    w_dot = np.gradient(w, 1 / rate, axis=0)
    r = np.broadcast_to(r_s, w.shape)
    R_ws = rot.rot_axis_angle(np.array([1.0, 0.0, 0.0]), th)
    up = np.einsum("nji,j->ni", R_ws, np.array([0.0, 0.0, 9.80665]))
    acc = up + rot.cross(w, rot.cross(w, r)) + rot.cross(w_dot, r)
    mag = np.einsum("nji,j->ni", R_ws, np.array([0.0, 20.0, -40.0]))
    return t, gyr, acc, mag, rot.quat_from_matrix(R_ws)


def test_robust_learns_the_lever_arm_and_keeps_inclination_on_a_swinging_arm():
    r_s = np.array([0.0, 0.13, 0.05])
    t, gyr, acc, mag, qt = _swung_on_an_arm(r_s)
    late = t > 20
    rms = lambda e: np.sqrt(np.mean(e[late] ** 2))  # noqa: E731
    # a light ridge and a long memory: the fit itself recovers r (its y and z; x lies on the swing's axis)
    P = fusion.RobustParams(lever_ridge_s4=30.0, lever_tau_s=5.0)
    f = fusion.make_filter("zhu2004_robust", 1, P, rate_hz=286.0)
    for k in range(len(t)):
        f.update(gyr[k:k + 1], acc[k:k + 1], mag[k:k + 1], np.array([1 / 286.0]))
    np.testing.assert_allclose(f.lever[0, 1:], r_s[1:], atol=0.01)
    assert abs(f.lever[0, 0]) < 0.01
    # the default (heavily regularised, short memory) keeps inclination within a fifth of a degree
    _, inc = errors(fusion.estimate(gyr, acc, mag, 286.0, "zhu2004_robust"), qt)
    assert rms(inc) < 0.2


def test_robust_masked_segments_keep_their_own_state():
    f, qb = _two_lanes_one_masked("zhu2004_robust", "random", 8)
    np.testing.assert_allclose(f.quat()[0], qb[-1], atol=1e-9)
    assert not np.allclose(f.quat()[1], qb[-1], atol=1e-6)


def test_robust_batched_steps_of_varying_size_agree_with_sample_steps():
    # the daemon's ticks hand each segment 1..K samples at once, over intervals that vary: the low-pass and
    # the lever fit must mean the same thing whatever the step
    t, gyr, acc, mag, qt = record("walk", SensorParams(), dur=12)
    one = fusion.make_filter("zhu2004_robust", 1)
    many = fusion.make_filter("zhu2004_robust", 1)
    rng = np.random.default_rng(3)
    sizes = []
    k = 0
    while k < len(t):
        n = min(int(rng.integers(1, 6)), len(t) - k)
        sizes.append(n)
        for j in range(k, k + n):
            one.update(gyr[j:j + 1], acc[j:j + 1], mag[j:j + 1], np.array([0.01]))
        many.update_many(gyr[None, k:k + n], acc[None, k:k + n], mag[None, k:k + n], np.full((1, n), 0.01),
                         np.array([n]))
        k += n
        if k > 300:            # after the first 3 s: the gravity estimate stays on the low-pass, both ways
            assert np.linalg.norm(many.acc_lpf[0] - many.x[0, :3]) < 0.2
    tot, _ = errors(many.quat(), one.quat())
    assert tot[0] < 0.3
    _, inc = errors(many.quat(), qt[-1:])
    assert inc[0] < 1.0


@pytest.mark.parametrize("method", ["zhu2004_robust", "gyro"])
def test_multi_rate_tracker_corrects_at_its_rate_and_follows_the_gyro_every_tick(method):
    # the daemon at 1 kHz: every tick takes its sample and turns the orientation with the gyro, the Kalman
    # correction runs every 10th tick over the ten samples held; the filter is then exactly that of a 100 Hz
    # loop, while every frame is as good as the 1 kHz filter's
    from isptrack.tracker import Tracker
    rate = 1000.0
    t, gyr, acc, mag, qt = _swung_on_an_arm(np.array([0.0, 0.1, 0.0]), rate=rate, dur=8.0)
    rows = np.column_stack([np.round(t * 1e9 + 1e6), gyr, acc, mag])
    seg = ["lower_trunk"]
    multi = Tracker(seg, method, loop_hz=rate, correct_hz=100.0)
    every = Tracker(seg, method, loop_hz=rate)
    slow = Tracker(seg, method, loop_hz=100.0)
    assert (multi.hold, every.hold, slow.hold) == (10, 1, 1)
    q_multi, q_every, q_slow = [], [], []
    for k, r in enumerate(rows):
        for tr in (multi, every):
            tr.push(0, r[None])
        q_multi.append(multi.tick(int(r[0])).pose.quat[0])
        q_every.append(every.tick(int(r[0])).pose.quat[0])
        slow.push(0, r[None])
        if k % 10 == 9:
            q_slow.append(slow.tick(int(r[0])).pose.quat[0])
            np.testing.assert_array_equal(multi.filter.matrix(), slow.filter.matrix())
    q_multi, q_every, q_slow = np.array(q_multi), np.array(q_every), np.array(q_slow)
    late = t > 3.0
    tot_multi, _ = errors(q_multi, qt)
    tot_every, _ = errors(q_every, qt)
    assert np.mean(tot_multi[late]) < 1.5 * np.mean(tot_every[late]) + 0.05
    between, _ = errors(q_multi, q_every)
    assert np.max(between[late]) < 0.5
    # the frames between corrections are not the correction's pose held: it swings up to 380 deg/s
    held, _ = errors(np.repeat(q_slow, 10, axis=0)[:len(t) - 9], q_multi[9:])
    assert np.max(held[late[9:]]) > 2.0


def test_a_stalled_loop_catches_up_without_losing_inclination():
    # the loop stops ticking for 5 s (a stalled machine) while samples keep coming, then takes them all at
    # once: in steps of at most MAX_STEP samples, the filter comes out as if it had ticked all along
    from isptrack.tracker import Tracker
    t, gyr, acc, mag, qt = record("walk", SensorParams(), rate=100, dur=14)
    rows = np.column_stack([np.round(t * 1e9) + 1e6, gyr, acc, mag])
    out = {}
    for stall in (False, True):
        tr = Tracker(["upper_trunk"], "zhu2004_robust", loop_hz=100)
        inc = []
        for k, r in enumerate(rows):
            tr.push(0, r[None])
            if stall and 400 <= k < 900:
                continue
            q = tr.tick(int(r[0])).pose.quat[:1]
            if k >= 900:
                inc.append(errors(q, qt[k:k + 1])[1][0])
        out[stall] = np.array(inc)
    assert out[True].max() < out[False].max() + 0.3 and out[True].mean() < 1.2 * out[False].mean() + 0.1
