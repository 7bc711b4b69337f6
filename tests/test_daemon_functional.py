"""procedure=functional end to end: a pty simulator with every pack askew (the lower trunk's too) and the
subject facing 123 deg, the daemon in its own process, this process as a zenoh client; the N-pose, the
guided movement, its progress, the saved result, the joint angles afterwards, and a refusal."""

import json
import os
import subprocess
import time

import msgpack
import numpy as np
import zenoh

from isptrack.body import SEGMENTS
from isptrack.sim.motion import make_motion
from service.simpty import read_truth
from tests.conftest import tool
from tests.test_daemon import client, free_port, joint_errors_deg

HOLD = 8.0


def test_functional_procedure_over_zenoh(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, STATE_DIRECTORY=str(tmp_path / "state"))
    env.pop("NOTIFY_SOCKET", None)
    truth = tmp_path / "truth.bin"
    sim = subprocess.Popen([tool("isptrack"), "sim", "--dir", str(tmp_path / "ports"), "--motion", "functional",
                            "--ideal", "--askew", "--heading", "123", "--hold", str(HOLD), "--truth", str(truth)],
                           env=env, stderr=subprocess.DEVNULL)
    daemon = session = None
    try:
        deadline = time.monotonic() + 20
        while not all((tmp_path / "ports" / s).exists() for s in SEGMENTS):
            assert time.monotonic() < deadline, "simulator did not start"
            time.sleep(0.05)
        lines = ['subject = "s1"', "[loop]", "rate_hz = 50", "delay_ms = 20", "[zenoh]", 'mode = "router"',
                 f'listen = ["{endpoint}"]', "[calibration]", "on_start = false", "still_s = 1.0",
                 "functional_timeout_s = 16"]
        for s in SEGMENTS:
            lines += ["[[isp]]", f'segment = "{s}"', f'port = "{tmp_path}/ports/{s}"']
        (tmp_path / "config.toml").write_text("\n".join(lines) + "\n")
        daemon = subprocess.Popen([tool("isptrackd"), "--config", str(tmp_path / "config.toml")], env=env,
                                  cwd=tmp_path, stderr=open(tmp_path / "daemon.log", "wb"))
        log = lambda: (tmp_path / "daemon.log").read_text(errors="replace")[-3000:]  # noqa: E731
        deadline = time.monotonic() + 30
        while session is None:
            try:
                session = client(endpoint)
            except zenoh.ZError:
                assert time.monotonic() < deadline and daemon.poll() is None, log()
                time.sleep(0.2)
        progress, frames = [], []
        sub_p = session.declare_subscriber("body/s1/calibration/progress",
                                           lambda s: progress.append(msgpack.unpackb(s.payload.to_bytes())))
        sub_f = session.declare_subscriber("body/s1/frame", lambda s: frames.append(s.payload.to_bytes()))
        header, _ = read_truth(str(truth))
        sim_t = lambda: (time.monotonic_ns() - header["t0_ns"]) / 1e9  # noqa: E731
        while sim_t() < HOLD - 2.5:                  # every ISP streaming, the subject still in the N-pose
            assert daemon.poll() is None, log()
            time.sleep(0.1)
        while True:
            r = list(session.get("body/s1/calibrate?procedure=functional", timeout=8.0))
            moved = bool(r) and r[0].ok is None and b"subject moved" in r[0].err.payload.to_bytes()
            if moved and sim_t() < HOLD - 1.5:    # a daemon that started late on a loaded machine: its filters
                time.sleep(0.3)                     # were still settling; the subject is still for a while yet
                continue
            break
        assert r and r[0].ok is not None, (r and r[0].err.payload.to_bytes(), log())
        started = json.loads(r[0].ok.payload.to_bytes())
        assert started["started"] == "functional" and set(started["hinges"]) == {"knee_r", "knee_l", "elbow_r",
                                                                                 "elbow_l"}
        deadline = time.monotonic() + 30
        while not any(m.get("procedure") == "functional" and m["state"] != "running" for m in progress):
            assert time.monotonic() < deadline and daemon.poll() is None, (progress[-1:], log())
            time.sleep(0.2)
        final = [m for m in progress if m["state"] != "running"][0]
        running = [m for m in progress if m["state"] == "running"]
        assert final["state"] == "done" and final["ok"] and final["saved"], final
        assert running and any(x["progress"] < 1 for x in running[0]["joints"].values())
        assert min(final["confidence"].values()) > 0.5
        saved = json.loads((tmp_path / "state" / "calibration.json").read_text())
        assert saved["functional"] and "npose_R_sensor_seg" in saved
        h = json.loads(list(session.get("body/s1/health", timeout=5.0))[0].ok.payload.to_bytes())
        assert h["calibration"]["functional"]["confidence"]["lower_trunk"] > 0.5
        assert all(x["mount_confidence"] > 0.5 for x in h["isp"])

        # the joint angles after it, against the truth in anatomical frames
        t_done = sim_t()
        while sim_t() < t_done + 2.0:
            time.sleep(0.1)
        motion = make_motion("functional", hold_s=HOLD, heading_deg=123.0, seed=header["seed"])
        errs = joint_errors_deg([msgpack.unpackb(b) for b in frames[-80:]], motion, header["t0_ns"])
        assert np.median(errs) < 1.5, np.median(errs)

        # standing still now: the N-pose succeeds, the movement never comes, refused with what was missing
        while sim_t() < HOLD + 13.5:
            time.sleep(0.1)
        progress.clear()
        r = list(session.get("body/s1/calibrate?procedure=functional", timeout=8.0))
        assert r and r[0].ok is not None, r and r[0].err.payload.to_bytes()
        deadline = time.monotonic() + 30
        while not any(m["state"] != "running" for m in progress):
            assert time.monotonic() < deadline and daemon.poll() is None, log()
            time.sleep(0.2)
        final = [m for m in progress if m["state"] != "running"][0]
        assert final["state"] == "failed" and not final["ok"]
        assert "knee_r: walk a few steps or squat" in final["error"] and "elbow_l" in final["error"], final
        sub_p.undeclare()
        sub_f.undeclare()
    finally:
        if session is not None:
            session.close()
        for p in (daemon, sim):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
