"""VMC and plain OSC bridges: the conversion to Unity checked against hand-computed quaternions, and the
bridge between a real daemon and a real OSC receiver, each in its own process."""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from isptrack import rotations as rot
from isptrack.avatar import Avatar, quat_to_unity, vec_to_unity
from isptrack.body import SEGMENTS, BodyModel
from tests.conftest import tool

pytest.importorskip("pythonosc")

S2 = np.sqrt(0.5)
IDENT = [0.0, 0.0, 0.0, 1.0]


def unity_angle_deg(a, b):
    """Angle between two Unity (x, y, z, w) quaternions, deg."""
    return np.degrees(2 * np.arccos(min(1.0, abs(float(np.dot(a, b))))))


def pose(**turns):
    """Segment orientations (S, 3, 3): identity (N-pose facing north) but the given {segment: R}."""
    R = np.repeat(np.eye(3)[None], len(SEGMENTS), axis=0)
    for s, r in turns.items():
        R[SEGMENTS.index(s)] = r
    return R


def test_axes_and_quaternion_conventions():
    # east, north, up -> Unity right, forward, up
    np.testing.assert_allclose(vec_to_unity(np.array([1.0, 2.0, 3.0])), [1.0, 3.0, 2.0])
    # a turn to the left (counter-clockwise from above, +z in ours) is a negative turn about Unity's y
    q = rot.quat_from_axis_angle(np.array([0, 0, 1.0]), np.radians(30))
    np.testing.assert_allclose(quat_to_unity(q), [0, -np.sin(np.radians(15)), 0, np.cos(np.radians(15))], atol=1e-12)
    # the Unity quaternion rotates Unity vectors as ours rotates ours: R_u = M R M
    M = np.array([[1.0, 0, 0], [0, 0, 1], [0, 1, 0]])
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        x, y, z, w = quat_to_unity(q)
        np.testing.assert_allclose(rot.matrix_from_quat(np.array([w, x, y, z])), M @ rot.matrix_from_quat(q) @ M,
                                   atol=1e-12)


def test_known_poses_give_the_rotations_unity_expects():
    av = Avatar(BodyModel())
    b = {name: i for i, name in enumerate(av.bones)}
    # N-pose: a normalized humanoid is in T-pose at identity, so only the upper arms turn: the right one
    # -90 deg about Unity's forward axis (z) to hang down, the left one +90 deg
    L = av.local_rotations(pose())
    for name in av.bones:
        want = {"RightUpperArm": [0, 0, -S2, S2], "LeftUpperArm": [0, 0, S2, S2]}.get(name, IDENT)
        assert unity_angle_deg(L[b[name]], want) < 1e-3, name
    # right elbow bent 90 deg (forearm forward): the lower arm turns -90 deg about Unity's up axis (y),
    # relative to the upper arm (whose T-pose is along +x)
    elbow = rot.rot_axis_angle(np.array([1.0, 0, 0]), np.pi / 2)
    L = av.local_rotations(pose(lower_arm_r=elbow, hand_r=elbow))
    assert unity_angle_deg(L[b["RightLowerArm"]], [0, -S2, 0, S2]) < 1e-3
    assert unity_angle_deg(L[b["RightHand"]], IDENT) < 1e-3
    assert unity_angle_deg(L[b["RightUpperArm"]], [0, 0, -S2, S2]) < 1e-3
    # head turned 45 deg to the left: -45 deg about Unity's y
    L = av.local_rotations(pose(head=rot.rot_axis_angle(np.array([0, 0, 1.0]), np.pi / 4)))
    c, s = np.cos(np.pi / 8), np.sin(np.pi / 8)
    assert unity_angle_deg(L[b["Head"]], [0, -s, 0, c]) < 1e-3
    # the whole body turned to face east (-90 deg about our z): only the hips carry it, +90 deg about y
    turn = rot.rot_axis_angle(np.array([0, 0, 1.0]), -np.pi / 2)
    L = av.local_rotations(np.repeat(turn[None], len(SEGMENTS), axis=0))
    assert unity_angle_deg(L[b["Hips"]], [0, S2, 0, S2]) < 1e-3
    assert unity_angle_deg(L[b["Spine"]], IDENT) < 1e-3
    # bone offsets: hips above the floor, the right upper arm to the right of the spine's top
    assert av.bone_pos[b["Hips"]][1] > 0.8 and av.bone_pos[b["RightUpperArm"]][0] > 0.1
    assert av.bone_pos[b["RightLowerArm"]][0] > 0.2 and abs(av.bone_pos[b["RightLowerArm"]][1]) < 1e-9


def test_invalid_segment_keeps_its_last_rotation():
    av = Avatar(BodyModel())
    q0 = np.tile([1.0, 0, 0, 0], (len(SEGMENTS), 1))
    valid = np.ones(len(SEGMENTS), dtype=bool)
    _, L0 = av.convert(q0, np.zeros((len(SEGMENTS), 3)), valid)
    q1 = q0.copy()
    h = SEGMENTS.index("head")
    q1[h] = rot.quat_from_axis_angle(np.array([0, 0, 1.0]), 0.5)
    valid[h] = False
    _, L1 = av.convert(q1, np.zeros((len(SEGMENTS), 3)), valid)
    np.testing.assert_allclose(L1[h], L0[h])
    valid[h] = True
    _, L2 = av.convert(q1, np.zeros((len(SEGMENTS), 3)), valid)
    assert unity_angle_deg(L2[h], L0[h]) > 20


# --- end to end: daemon -> bridge -> receiver, three processes

def free_port(kind=socket.SOCK_STREAM):
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Receiver:
    def __init__(self, port, seconds=120):
        self.p = subprocess.Popen([sys.executable, "-m", "tests.oscrecv", str(port), str(seconds)],
                                  stdout=subprocess.PIPE, text=True)
        assert self.p.stdout.readline().strip() == "ready"
        self.packets = []
        self.t = threading.Thread(target=self._read, daemon=True)
        self.t.start()

    def _read(self):
        for line in self.p.stdout:
            self.packets.append(json.loads(line))

    def wait_for(self, n, timeout):
        end = time.monotonic() + timeout
        while len(self.packets) < n and time.monotonic() < end:
            time.sleep(0.1)
        return len(self.packets) >= n

    def stop(self):
        self.p.kill()
        self.p.wait(10)


def start_daemon(tmp_path, port):
    lines = ['subject = "s1"', "[loop]", "rate_hz = 50", "[zenoh]", f'listen = ["tcp/127.0.0.1:{port}"]']
    for s in SEGMENTS:
        lines += ["[[isp]]", f'segment = "{s}"', f'port = "sim://{s}?motion=npose&rate=100&hold=30"']
    cfg = tmp_path / "config.toml"
    cfg.write_text("\n".join(lines) + "\n")
    return subprocess.Popen([tool("isptrackd"), "--config", str(cfg)], stderr=subprocess.DEVNULL,
                            env=dict(os.environ, STATE_DIRECTORY=str(tmp_path)))


@pytest.fixture(scope="module")
def daemon(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("bridge")
    port = free_port()
    d = start_daemon(tmp, port)
    yield tmp, port, d
    for p in (d,):
        p.send_signal(signal.SIGTERM)
        p.wait(10)


def bridge(kind, zport, uport, rate=25):
    return subprocess.Popen([tool("isptrack"), "bridge", kind, "--target", f"127.0.0.1:{uport}", "--rate", str(rate),
                             "-e", f"tcp/127.0.0.1:{zport}"], stdout=subprocess.PIPE, text=True)


VMC_BONES = {"Hips", "Spine", "Chest", "Neck", "Head", "RightShoulder", "RightUpperArm", "RightLowerArm",
             "RightHand", "LeftShoulder", "LeftUpperArm", "LeftLowerArm", "LeftHand", "RightUpperLeg",
             "RightLowerLeg", "RightFoot", "LeftUpperLeg", "LeftLowerLeg", "LeftFoot"}


def test_osc_bridge_addresses(daemon):
    _, zport, d = daemon
    uport = free_port(socket.SOCK_DGRAM)
    rx = Receiver(uport)
    br = bridge("osc", zport, uport, rate=20)
    def knee():
        m = {x[0]: x for x in rx.packets[-1]["msgs"]}.get("/isptrack/s1/joint/knee_r")
        return None if m is None else abs(m[2][0])
    try:
        assert rx.wait_for(100, 40)        # 5 s: usually past the daemon's automatic N-pose calibration ...
        end = time.monotonic() + 30        # ... which a loaded machine delays: standing still, the knee is
        while (knee() is None or knee() >= 10) and time.monotonic() < end:   # nearly straight once calibrated
            time.sleep(0.2)
    finally:
        br.send_signal(signal.SIGTERM)
        br.wait(20)
        rx.stop()
    pk = rx.packets[-1]
    msgs = {m[0]: m for m in pk["msgs"]}
    assert msgs["/isptrack/s1/frame"][1] == "ifi"
    for s in SEGMENTS:
        m = msgs[f"/isptrack/s1/segment/{s}"]
        assert m[1] == "f" * 10 + "ii"
        assert abs(np.linalg.norm(m[2][:4]) - 1) < 1e-5
    m = msgs["/isptrack/s1/joint/knee_r"]
    assert m[1] == "ffffi" and abs(m[2][0]) < 10          # standing still: knee nearly straight (deg)
    assert len(msgs) == 1 + 15 + 14


def test_vmc_bridge_end_to_end_survives_receiver_and_daemon_restarts(daemon):
    tmp, zport, d = daemon
    uport = free_port(socket.SOCK_DGRAM)
    rx = Receiver(uport)
    br = bridge("vmc", zport, uport, rate=25)
    try:
        assert rx.wait_for(60, 40), "no VMC bundles"
        t = [p["t"] for p in rx.packets[-40:]]
        assert 15 < (len(t) - 1) / (t[-1] - t[0]) < 32          # about --rate 25 (daemon at 50 Hz)
        for pk in rx.packets[-40:]:
            assert pk["bundle"]
            addrs = [m[0] for m in pk["msgs"]]
            assert addrs[0] == "/VMC/Ext/Root/Pos" and addrs[-2:] == ["/VMC/Ext/OK", "/VMC/Ext/T"]
            bones = {m[2][0]: m for m in pk["msgs"] if m[0] == "/VMC/Ext/Bone/Pos"}
            assert set(bones) == VMC_BONES and len(bones) == addrs.count("/VMC/Ext/Bone/Pos")
            assert all(m[1] == "sfffffff" for m in bones.values())
            assert pk["msgs"][0][1] == "sfffffff" and pk["msgs"][-1][1] == "f"
        # the simulated subject stands in the N-pose: arms hang, everything else at the T-pose identity
        last = {m[2][0]: m[2][4:] for m in rx.packets[-1]["msgs"] if m[0] == "/VMC/Ext/Bone/Pos"}
        assert unity_angle_deg(last["RightUpperArm"], [0, 0, -S2, S2]) < 6
        assert unity_angle_deg(last["LeftUpperArm"], [0, 0, S2, S2]) < 6
        for name in ("Spine", "Head", "RightLowerArm", "RightUpperLeg", "LeftLowerLeg"):
            assert unity_angle_deg(last[name], IDENT) < 6, name
        # the receiver goes away and comes back: the bridge keeps sending
        rx.stop()
        time.sleep(1.0)
        rx = Receiver(uport)
        assert rx.wait_for(10, 20), "nothing after the receiver came back"
        # the daemon restarts: the bridge reconnects by itself
        d.send_signal(signal.SIGTERM)
        assert d.wait(10) == 0
        time.sleep(1.0)
        n = len(rx.packets)
        d2 = start_daemon(tmp, zport)
        try:
            assert rx.wait_for(n + 10, 40), "nothing after the daemon restarted"
            assert br.poll() is None
        finally:
            d2.send_signal(signal.SIGTERM)
            d2.wait(10)
    finally:
        rx.stop()
        br.send_signal(signal.SIGTERM)
        out = br.communicate(timeout=20)[0]
    assert br.returncode == 0 and "bundles sent" in out
