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


def test_a_pack_held_still_covers_no_direction():
    # its field samples differ by noise only (0.3 uT): that is no coverage, and the refusal says to turn
    # it (it said "done: hold still" with coverage 1.0, and blamed a magnet)
    e, t, acc, gyr, mag = record("npose", SensorParams(), 20)
    cov, missing = calib.field_coverage(mag)
    assert cov == 0.0 and len(missing) == 26 and calib.hint_for(missing) != "done: hold still"
    with pytest.raises(calib.FitError, match="not turned enough"):
        calib.fit_magnetometer(mag)
    e, t, acc, gyr, mag = record("tumble", SensorParams(), 60)
    assert calib.field_coverage(mag)[0] > 0.9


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


def test_procedures_over_zenoh_store_per_serial_and_reload(tmp_path):
    """The daemon runs magnetometer and gyro procedures started by `isptrack calibrate`, stores the
    results per serial number, applies them, and loads them again after a restart; with the ports read in
    the daemon's I/O process, whose pipe the captures and results cross (the reading thread's captures:
    test_accelerometer_procedure_over_zenoh)."""
    reader = "process"
    import json
    import os
    import socket
    import subprocess
    import time

    from service.simhub import SimOptions, make_isp
    from tests.conftest import tool

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    urls = {"upper_trunk": "sim://upper_trunk?motion=tumble&rate=100&hold=0.5",
            "head": "sim://head?motion=npose&rate=100&hold=0.5"}
    lines = ['subject = "s1"', "[loop]", f'io_reader = "{reader}"', "[zenoh]", f'listen = ["tcp/127.0.0.1:{port}"]',
             "[calibration]", "on_start = false"]
    for seg, url in urls.items():
        lines += ["[[isp]]", f'segment = "{seg}"', f'port = "{url}"']
    cfg = tmp_path / "config.toml"
    cfg.write_text("\n".join(lines) + "\n")
    env = dict(os.environ, STATE_DIRECTORY=str(tmp_path))
    ep = ["-e", f"tcp/127.0.0.1:{port}"]

    def start():
        return subprocess.Popen([tool("isptrackd"), "--config", str(cfg)], env=env, stderr=subprocess.DEVNULL)

    def health(cals=()):
        # health answers from the report the loop makes once a second: a calibration that just finished
        # shows in the next one, so wait for it (each of ``cals``: a segment whose calibration must show)
        deadline = time.monotonic() + 30
        while True:
            r = subprocess.run([tool("isptrack"), "health", "--json", *ep], capture_output=True, text=True, timeout=60)
            if r.stdout.strip():
                h = json.loads(r.stdout)
                by = {x["segment"]: x for x in h["isp"]}
                if all(x["samples"] > 0 for x in h["isp"]) and all(by[s]["sensor_calibration"] for s in cals):
                    return h
            assert time.monotonic() < deadline, r.stderr
            time.sleep(0.5)
    d = start()
    try:
        health()
        # the magnetometer procedure (30 s of tumbling) with the I/O process, whose pipe the captures cross;
        # the thread's in-process captures are proven by the gyro procedures below
        mag = reader == "process"
        if mag:
            r = subprocess.run([tool("isptrack"), "calibrate", "--procedure", "magnetometer", "--isp", "upper_trunk",
                                *ep], capture_output=True, text=True, timeout=200)
            assert r.returncode == 0, r.stdout + r.stderr
            assert "upper_trunk: ok" in r.stdout and "%" in r.stdout          # progress was shown
        # one gyro procedure on two packs: the still one is calibrated and saved, the tumbling one's is
        # refused with the reason (and the command says that not all went well)
        r = subprocess.run([tool("isptrack"), "calibrate", "--procedure", "gyro", "--isp", "head,upper_trunk", *ep],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 1 and "head: ok" in r.stdout and "moved" in r.stdout, r.stdout + r.stderr
        r = subprocess.run([tool("isptrack"), "calibrate", "--procedure", "gyro", "--isp", "tail", *ep],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 1 and "no ISP on segment" in r.stderr
        h = health(["head"] + (["upper_trunk"] if mag else []))
    finally:
        d.terminate()
        assert d.wait(10) == 0
    by = {x["segment"]: x for x in h["isp"]}
    files = {p.stem: json.loads(p.read_text()) for p in (tmp_path / "sensors").glob("*.json")}
    ut, hd = by["upper_trunk"], by["head"]
    assert (ut["serial"] in files) == mag and hd["serial"] in files
    # against the simulator's truth
    for seg, url in urls.items():
        if seg == "upper_trunk" and not mag:
            continue
        opts = SimOptions.from_query(url.split("?")[1])
        e = make_isp(seg, opts, make_motion(opts.motion))
        c = calib.SensorCalibration.from_dict(files[by[seg]["serial"]])
        if seg == "upper_trunk":
            np.testing.assert_allclose(c.mag_offset, e.model.hard, atol=1.0)
        else:   # 10 s at 0.5 deg/s per-sample noise: 1 sigma 0.016 deg/s, plus the bias's own random walk
            np.testing.assert_allclose(c.gyr_bias, e.model.b_gyr, atol=np.radians(0.1))
    assert (not mag or "magnetometer" in ut["sensor_calibration"]) and "gyro" in hd["sensor_calibration"]
    d = start()        # a restart keeps each ISP's own calibration
    try:
        h = health(["head"] + (["upper_trunk"] if mag else []))
        by = {x["segment"]: x for x in h["isp"]}
        if mag:
            assert by["upper_trunk"]["sensor_calibration"]["magnetometer"]["coverage"] > 0.85
        assert "gyro" in by["head"]["sensor_calibration"]
    finally:
        d.terminate()
        assert d.wait(10) == 0


def test_accelerometer_procedure_over_zenoh(tmp_path):
    """Six faces in turn (the simulator's `faces` motion): the daemon finds the still poses itself."""
    import json
    import os
    import socket
    import subprocess
    import time

    from service.simhub import SimOptions, make_isp
    from tests.conftest import tool

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = "sim://upper_trunk?motion=faces&rate=100&hold=0.5"
    cfg = tmp_path / "config.toml"
    cfg.write_text("\n".join(['subject = "s1"', "[zenoh]", f'listen = ["tcp/127.0.0.1:{port}"]', "[calibration]",
                              "on_start = false", "[[isp]]", 'segment = "upper_trunk"', f'port = "{url}"']) + "\n")
    d = subprocess.Popen([tool("isptrackd"), "--config", str(cfg)], stderr=subprocess.DEVNULL,
                         env=dict(os.environ, STATE_DIRECTORY=str(tmp_path)))
    try:
        r = None
        for _ in range(20):     # until the daemon answers and the ISP has streamed
            r = subprocess.run([tool("isptrack"), "calibrate", "--procedure", "accelerometer", "-e",
                                f"tcp/127.0.0.1:{port}"], capture_output=True, text=True, timeout=200)
            if not any(m in r.stderr for m in ("no daemon answered", "sent no samples", "zenoh:")):
                break
            time.sleep(0.5)
        assert r.returncode == 0, r.stdout + r.stderr
        assert "upper_trunk: ok" in r.stdout and "of 6 faces" in r.stdout
    finally:
        d.terminate()
        assert d.wait(10) == 0
    (f,) = (tmp_path / "sensors").glob("*.json")
    c = calib.SensorCalibration.from_dict(json.loads(f.read_text()))
    opts = SimOptions.from_query(url.split("?")[1])
    e = make_isp("upper_trunk", opts, make_motion(opts.motion))
    # the fit absorbs the cross-axis terms the model has no room for: offsets within 0.05 m/s^2
    np.testing.assert_allclose(c.acc_offset, e.model.b_acc, atol=0.05)
    np.testing.assert_allclose(c.acc_scale * np.diag(e.model.M_acc), 1.0, atol=0.01)


@pytest.mark.parametrize("text,field", [("null", "JSON object"), ("[]", "JSON object"),
                                        ('{"serial": "A", "mag_soft": [[1, 2], [3]]}', "mag_soft"),
                                        ('{"serial": "A", "mag_soft": [[1, 0, 0], [0, 1, 0], [0, 0, 0]]}',
                                         "invertible"),
                                        ('{"serial": "A", "gyr_bias": [0, "x", 0]}', "gyr_bias"),
                                        ('{"acc_offset": [0, 0, 0]}', "serial")])
def test_a_bad_sensor_calibration_file_is_refused_naming_what_is_wrong(tmp_path, text, field):
    import json

    from isptrack.calfiles import CalibrationFileError
    from service.sensorcal import Store
    with pytest.raises(CalibrationFileError, match=field):
        calib.SensorCalibration.from_dict(json.loads(text))
    (tmp_path / "A.json").write_text(text)
    assert Store(tmp_path).load("A") is None                  # ignored, with a warning naming the file


@pytest.mark.parametrize("bad,field", [({"R_sensor_seg": [[[1, 0, 0], [0, 1, 0], [0, 0, 2]]]}, "rotation"),
                                       ({"segments": ["head", "head"]}, "segment"),
                                       ({"heading_rad": float("nan")}, "heading_rad"),
                                       ({"confidence": [0.5, 0.5]}, "confidence")])
def test_a_bad_mount_calibration_is_refused_naming_what_is_wrong(bad, field):
    from isptrack.body import MountCalibration
    from isptrack.calfiles import CalibrationFileError
    good = MountCalibration.identity(["head"]).to_dict()
    assert MountCalibration.from_dict(good).segments == ["head"]
    with pytest.raises(CalibrationFileError, match=field):
        MountCalibration.from_dict({**good, **bad})


def test_the_daemon_runs_past_broken_calibration_files_and_names_them(tmp_path):
    # calibration.json holding null and a sensor calibration with a wrongly shaped soft-iron matrix: the
    # service must not crash-loop, nor fail every read; it ignores both and says which files
    import json
    import os
    import socket
    import subprocess
    import time

    from isptrack.body import SEGMENTS
    from tests.conftest import tool
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    (tmp_path / "calibration.json").write_text("null")
    (tmp_path / "sensors").mkdir()
    head_key = f"SIM00{SEGMENTS.index('head'):02d}000"
    (tmp_path / "sensors" / f"{head_key}.json").write_text('{"serial": "x", "mag_soft": [[1, 2], [3]]}')
    lines = ['subject = "s1"', "[zenoh]", f'listen = ["tcp/127.0.0.1:{port}"]', "[calibration]", "on_start = false"]
    for seg in ("upper_trunk", "head"):
        lines += ["[[isp]]", f'segment = "{seg}"', f'port = "sim://{seg}?rate=100"']
    (tmp_path / "config.toml").write_text("\n".join(lines) + "\n")
    env = dict(os.environ, STATE_DIRECTORY=str(tmp_path))
    log = tmp_path / "daemon.log"
    d = subprocess.Popen([tool("isptrackd"), "--config", str(tmp_path / "config.toml")], env=env,
                         stderr=open(log, "wb"))
    try:
        deadline = time.monotonic() + 40
        while True:
            assert d.poll() is None, log.read_text()[-2000:]
            r = subprocess.run([tool("isptrack"), "health", "--json", "-e", f"tcp/127.0.0.1:{port}"],
                               capture_output=True, text=True, timeout=60)
            h = json.loads(r.stdout) if r.stdout.strip() else None
            if h and all(x["samples"] > 100 and x["valid"] for x in h["isp"]):
                break
            assert time.monotonic() < deadline, (r.stderr, log.read_text()[-2000:])
            time.sleep(0.5)
        assert [x["sensor_calibration"] for x in h["isp"]] == [None, None]
    finally:
        d.send_signal(2)
        d.wait(15)
    text = log.read_text()
    assert "ignoring the calibration file" in text and "calibration.json" in text and "JSON object" in text
    assert "ignoring the sensor calibration file" in text and f"{head_key}.json" in text and "mag_soft" in text


def test_a_calibration_query_that_timed_out_never_runs_late():
    import threading

    from service.zapi import CalibrationRequest
    late = CalibrationRequest(None, "npose")
    assert late.wait(0.05) is None            # the loop was busy: answered "busy" ...
    assert not late.claim()                   # ... and the loop, coming to it later, drops it
    ok = CalibrationRequest(None, "npose")
    box = {}
    t = threading.Thread(target=lambda: box.update(r=ok.wait(5.0)))
    t.start()
    assert ok.claim()
    ok.finish({"ok": True})
    t.join()
    assert box["r"] == {"ok": True}


def test_concurrent_procedure_queries_start_one_and_a_stop_midway_saves_nothing(tmp_path):
    import json
    import os
    import signal
    import socket
    import subprocess
    import threading
    import time

    import zenoh

    from tests.conftest import tool
    from tests.test_daemon import client
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    lines = ['subject = "s1"', "[zenoh]", f'listen = ["tcp/127.0.0.1:{port}"]', "[calibration]", "on_start = false"]
    for seg in ("upper_trunk", "head"):
        lines += ["[[isp]]", f'segment = "{seg}"', f'port = "sim://{seg}?rate=100&motion=npose"']
    (tmp_path / "config.toml").write_text("\n".join(lines) + "\n")
    log = tmp_path / "daemon.log"
    d = subprocess.Popen([tool("isptrackd"), "--config", str(tmp_path / "config.toml")],
                         env=dict(os.environ, STATE_DIRECTORY=str(tmp_path)), stderr=open(log, "wb"))
    sess = None
    try:
        deadline = time.monotonic() + 40
        while True:
            assert d.poll() is None and time.monotonic() < deadline, log.read_text()[-2000:]
            try:
                sess = sess or client(f"tcp/127.0.0.1:{port}")
                r = list(sess.get("body/s1/health", timeout=3.0))
                if r and r[0].ok is not None and all(x["samples"] > 50
                                                     for x in json.loads(r[0].ok.payload.to_bytes())["isp"]):
                    break
            except zenoh.ZError:
                pass
            time.sleep(0.3)
        replies = []
        go = threading.Barrier(4)

        def ask():
            go.wait()
            r = list(sess.get("body/s1/calibrate?procedure=gyro&isp=head", timeout=5.0))
            replies.append("ok" if r[0].ok is not None else json.loads(r[0].err.payload.to_bytes())["error"])
        ts = [threading.Thread(target=ask) for _ in range(4)]
        for t in ts:
            t.start()
        for t in ts:
            t.join()
        assert replies.count("ok") == 1 and all("running" in r for r in replies if r != "ok"), replies
        time.sleep(1.5)                       # the gyro procedure wants 10 s: stop the daemon in the middle
        d.send_signal(signal.SIGTERM)
        assert d.wait(15) == 0
    finally:
        if sess is not None:
            sess.close()
        if d.poll() is None:
            d.kill()
    assert not list((tmp_path / "sensors").glob("*.json")), "a partial capture was fitted and saved"
    assert "gyro calibration cancelled" in log.read_text()
