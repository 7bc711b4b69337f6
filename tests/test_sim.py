import numpy as np

from isptrack import protocol as P
from isptrack import rotations as rot
from isptrack.body import SEGMENTS
from isptrack.sim.motion import MOTIONS, ArmWall, derivatives, make_motion
from isptrack.sim.sensors import (
    BodySim,
    DeviceParams,
    Disturbance,
    EmulatedIsp,
    Faults,
    G,
    SensorParams,
    earth_field,
    mount_positions,
)


def test_noise_free_gyro_integrates_to_truth_for_every_motion():
    for name in MOTIONS:
        mot = ArmWall(ArmWall.paper_geometry(), hold_s=0.5) if name == "arm_wall" else make_motion(name, hold_s=0.5)
        t = np.arange(0.0, 4.0, 0.001)
        R, w, _, _ = derivatives(mot, t, mount_positions(mot))
        Ri = R[0].copy()
        for k in range(1, len(t)):  # midpoint rule on body rates
            Ri = Ri @ rot.rotvec_to_matrix(0.5 * (w[k - 1] + w[k]) * 0.001)
        err = np.degrees(rot.axis_angle_from_matrix(np.swapaxes(Ri, -1, -2) @ R[-1])[1])
        assert err.max() < 0.01, (name, err.max())


def test_accelerometer_is_gravity_plus_linear_acceleration_and_field_has_its_dip():
    mot = make_motion("walk", hold_s=0.5)
    e = EmulatedIsp(mot, "shank_r", DeviceParams(rate_hz=200), SensorParams.ideal())
    t = np.arange(0, 5, 0.005)
    acc, gyr, mag = e.measure(t)
    R, w, a = e.truth(t)
    g_s = acc - np.einsum("nji,nj->ni", R, a)            # minus the true linear acceleration
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, g_s), np.tile([0, 0, G], (len(t), 1)), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(mag, axis=1), 50.0, atol=1e-9)
    up = np.einsum("nji,j->ni", R, [0, 0, 1.0])
    dip = np.degrees(np.arcsin(-(mag * up).sum(1) / 50.0))
    np.testing.assert_allclose(dip, 65.0, atol=1e-9)
    np.testing.assert_allclose(earth_field(), [0, 50 * np.cos(np.radians(65)), -50 * np.sin(np.radians(65))])


def test_noise_density_bias_and_drift_match_configuration():
    p = SensorParams(gyr_bias_rw=0.0, acc_bias_rw=0.0, acc_scale=0, acc_cross=0, gyr_scale=0, gyr_cross=0,
                     mag_soft=0, quantise=False)
    rate = 500.0
    e = EmulatedIsp(make_motion("npose"), "head", DeviceParams(rate_hz=rate, drift_ppm=80.0), p, seed=4,
                    mounts=np.repeat(np.eye(3)[None], 15, 0))
    t = np.arange(0, 200.0, 1 / rate)
    acc, gyr, mag = e.measure(t)
    # Allan deviation at tau = 1 s equals the noise density for white noise
    def adev(x, m):
        n = len(x) // m
        means = x[:n * m].reshape(n, m, -1).mean(1)
        return np.sqrt(0.5 * np.mean(np.diff(means, axis=0) ** 2, axis=0))
    m = int(rate)
    np.testing.assert_allclose(adev(gyr, m), p.gyr_noise, rtol=0.2)
    np.testing.assert_allclose(adev(acc, m), p.acc_noise, rtol=0.2)
    np.testing.assert_allclose(gyr.mean(0), e.model.b_gyr, atol=5 * p.gyr_noise / np.sqrt(200))
    # device clock: 80 ppm fast
    k, ts = e.pending(100.0)
    us = e.device_us(ts)
    slope = np.polyfit(ts, us, 1)[0] / 1e6
    assert abs((slope - 1) * 1e6 - 80.0) < 1.0


def test_emulated_bytes_decode_without_errors_and_faults_are_counted():
    mot = make_motion("random", hold_s=0.2)
    isps = [EmulatedIsp(mot, s, DeviceParams(rate_hz=200, dev=i)) for i, s in enumerate(SEGMENTS[:4])]
    sim = BodySim(isps)
    d = P.BinaryDecoder()
    for k in range(1, 201):
        for data, _ in sim.step(k * 0.01).values():
            d.feed(data)
    assert sum(len(e.queue.t) for e in isps) > 0          # generated ahead, not yet due
    for data, _ in sim.step(sim.t_gen).values():          # everything generated so far is due by then
        d.feed(data)
    assert sum(len(e.queue.t) for e in isps) == 0
    c = d.counters
    assert c.crc_errors == 0 and c.bytes_discarded == 0 and c.lost_samples == 0
    assert c.samples == sum(e.counts["frames"] for e in isps)
    # frame loss: the decoder's seq gaps count exactly what was lost
    e = EmulatedIsp(mot, "head", DeviceParams(rate_hz=500), faults=Faults(frame_loss=0.05), seed=2)
    d = P.BinaryDecoder()
    d.feed(e.bytes_until(20.0)[0])
    assert d.counters.lost_samples == e.counts["lost"] > 300
    # byte corruption: counted as CRC errors, never as samples
    e = EmulatedIsp(mot, "head", DeviceParams(rate_hz=500), faults=Faults(byte_corruption=1e-3), seed=2)
    d = P.BinaryDecoder()
    d.feed(e.bytes_until(20.0)[0])
    hit = e.counts["corrupted_bytes"]
    assert hit > 200 and 0.8 * hit < d.counters.crc_errors + d.counters.bad_length + d.counters.lost_samples
    assert d.counters.samples <= e.counts["frames"]


def test_magnetic_disturbance_changes_only_that_segment_for_that_time():
    mot = make_motion("npose")
    dist = (Disturbance("hand_r", 1.0, 2.0, (30.0, 0, 0)),)
    a = EmulatedIsp(mot, "hand_r", DeviceParams(), SensorParams.ideal(), disturbances=dist)
    b = EmulatedIsp(mot, "hand_l", DeviceParams(), SensorParams.ideal(), disturbances=dist)
    t = np.array([0.5, 1.5, 2.5])
    na = np.linalg.norm(a.measure(t)[2], axis=1)
    nb = np.linalg.norm(b.measure(t)[2], axis=1)
    assert np.isclose(na[0], 50) and not np.isclose(na[1], 50) and np.isclose(na[2], 50)
    assert np.allclose(nb, 50)


def test_ascii_emulation():
    e = EmulatedIsp(make_motion("wave"), "hand_r", DeviceParams(rate_hz=100, protocol="ascii"))
    d = P.AsciiDecoder()
    out = d.feed(e.bytes_until(2.0)[0])
    assert len(out.samples) == e.counts["frames"] and d.counters.crc_errors == 0


def test_grid_truth_matches_the_direct_derivatives():
    from isptrack.sim.motion import derivatives, derivatives_on_grid
    from isptrack.sim.sensors import mount_positions
    mot = make_motion("random", hold_s=0.2, seed=4)
    rng = np.random.default_rng(5)
    t = np.sort(rng.uniform(1.0, 1.2, 300))
    seg = rng.integers(0, len(SEGMENTS), 300)
    mp = mount_positions(mot)
    R0, w0, _, a0 = derivatives(mot, t, mp)
    n = np.arange(len(t))
    R, w, a = derivatives_on_grid(mot, t, seg, mp)
    dR = np.swapaxes(R0[n, seg], -1, -2) @ R
    ang = np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1))
    assert ang.max() < 1e-5                                        # rad
    assert np.abs(w - w0[n, seg]).max() < 1e-3 * max(1.0, np.abs(w0).max())
    assert np.abs(a - a0[n, seg]).max() < 2e-2 * max(1.0, np.abs(a0).max())


def test_frames_generated_ahead_are_emitted_when_due():
    mot = make_motion("walk", hold_s=0.2)
    isps = [EmulatedIsp(mot, s, DeviceParams(rate_hz=1000, dev=i)) for i, s in enumerate(SEGMENTS[:3])]
    sim = BodySim(isps, lookahead_s=0.04)
    prev = 0.0
    emitted = 0
    for k in range(1, 251):
        t_end = k * 0.004
        for data, t_emit in sim.step(t_end).values():
            assert np.all(t_emit <= t_end) and np.all(t_emit > prev - 1.0)  # INFO may trail its samples
            assert (len(data) > 0) == (len(t_emit) > 0)
            emitted += len(t_emit)
        # what is due now has been handed out: nothing left in the queues is due
        assert all(not np.any(e.queue.t <= t_end) for e in isps)
        prev = t_end
    assert emitted > 3 * 900


def test_a_simulated_tumble_calibrates_each_packs_magnetometer_as_the_product_does():
    # bench_locomotion --mag-calibrated: each pack's own hard and soft iron, found by the product's
    # ellipsoid fit from a tumble, leave the field's norm constant and the pack's run noise unchanged
    from isptrack.sim.session import magnetometer_fits
    m = make_motion("walk", hold_s=1.0)
    isps = [EmulatedIsp(m, s, DeviceParams(dev=i, rate_hz=100.0), SensorParams(), seed=3)
            for i, s in enumerate(SEGMENTS[:4])]
    state = [e.model.rng.bit_generator.state for e in isps]
    fits = magnetometer_fits(isps, seed=3)
    assert [e.model.rng.bit_generator.state for e in isps] == state
    for e, f in zip(isps, fits):
        assert np.linalg.norm(e.model.hard) > 0.3                              # something to find
        # A (m - o) undoes m = soft R^T h + hard: o is the hard iron, A the soft iron's inverse
        np.testing.assert_allclose(f.offset_ut, e.model.hard, atol=0.05)
        np.testing.assert_allclose(f.soft @ e.model.soft, np.eye(3), atol=2e-3)
