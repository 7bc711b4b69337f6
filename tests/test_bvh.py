"""Simulation from motion-capture clips (isptrack.sim.bvh) and packs strapped on at any angle: the clip's
parser against hand-made files, a walk written as BVH by ``isptrack export`` and played back as the
same walk, the skeleton families, the mounting kinds, the ``sim://`` options, and the heading from motion
at any mounting (flagged until known, then right)."""

import numpy as np
import pytest

from isptrack import rotations as rot
from isptrack.body import SEGMENTS, BodyModel
from isptrack.sim import bvh
from isptrack.sim.motion import make_motion
from isptrack.sim.sensors import SensorParams, mounts
from isptrack.sim.session import run_body
from isptrack.tracker import FLAG_HEADING_UNKNOWN

SEGS = list(SEGMENTS)

CHAIN = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Knee
  {
    OFFSET 0 -40 0
    CHANNELS 3 Zrotation Xrotation Yrotation
    End Site
    {
      OFFSET 0 -40 0
    }
  }
}
MOTION
Frames: 2
Frame Time: 0.01
1 90 2 0 0 0 0 0 0
1 90 2 30 -20 10 90 0 0
"""


def test_the_parser_composes_channels_in_their_order_and_turns_y_up_into_z_up(tmp_path):
    f = tmp_path / "chain.bvh"
    f.write_text(CHAIN)
    clip = bvh.read_bvh(str(f))
    assert clip.names == ["Hips", "Knee"] and list(clip.parent) == [-1, 0] and clip.dt == 0.01
    # frame 0: the hips at (1, 90, 2) in BVH axes are (1, -2, 90) in ours (x right, y forward, z up)
    assert np.allclose(clip.p[0, 0], [1.0, -2.0, 90.0]) and np.allclose(clip.p[0, 1], [1.0, -2.0, 50.0])
    # frame 1: R = Rz(30) Rx(-20) Ry(10) in BVH axes; the knee hangs 40 below the hips in the hips' frame
    def ax(a, deg):
        return rot.rot_axis_angle(np.array(a, dtype=float), np.radians(deg))
    R_bvh = ax([0, 0, 1], 30) @ ax([1, 0, 0], -20) @ ax([0, 1, 0], 10)
    C = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])
    assert np.allclose(clip.R[1, 0], C @ R_bvh)
    assert np.allclose(clip.p[1, 1], C @ (np.array([1.0, 90, 2]) + R_bvh @ [0, -40, 0]))
    assert np.allclose(clip.R[1, 1], C @ R_bvh @ ax([0, 0, 1], 90))
    assert np.allclose(clip.end[1], [0, -40, 0])


@pytest.mark.parametrize("text, error", [("HIERARCHY\nROOT a\n{\nOFFSET 0 0 0\n", "end of file"),
                                         ("NOT A BVH", "not a BVH"),
                                         (CHAIN.replace("Frames: 2", "Frames: 3"), "3 frames")])
def test_a_malformed_clip_is_a_clear_error(tmp_path, text, error):
    f = tmp_path / "bad.bvh"
    f.write_text(text)
    with pytest.raises(ValueError, match=error):
        bvh.read_bvh(str(f))


def test_an_unknown_skeleton_names_what_it_lacks():
    with pytest.raises(ValueError, match="lacks"):
        bvh.family_of(["Hips", "Spine", "Head"])
    assert bvh.family_of(["mixamorig:" + n for n in ("Hips", "Spine2", "Head", "LeftArm", "LeftForeArm",
                          "LeftHand", "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToeBase", "RightArm",
                          "RightForeArm", "RightHand", "RightUpLeg", "RightLeg", "RightFoot",
                          "RightToeBase")]) == "mixamo"


def _walk_as_bvh(tmp_path, seconds=8.0):
    """A walk's truth written as BVH by ``isptrack export`` (the frames the daemon would publish)."""
    from service.export import to_bvh
    walk = make_motion("walk", hold_s=2.0, heading_deg=0.0)
    body = BodyModel(SEGS, walk.geometry)
    t = np.arange(0.0, seconds, 0.01)
    R, P = walk.frames(t)
    frames = []
    for k in range(len(t)):
        pose = body.pose(R[k])
        frames.append({"segments": SEGS, "parent": [SEGS[i] for i in body.joint_parent],
                       "child": [SEGS[i] for i in body.joint_child], "q": rot.quat_from_matrix(R[k]),
                       "p_prox": P[k], "p_dist": pose.p_dist - pose.p_prox[0] + P[k, 0], "t_ns": int(t[k] * 1e9)})
    out = tmp_path / "walk.bvh"
    to_bvh(frames, str(out))
    return walk, out


def test_a_walk_exported_as_bvh_plays_back_as_the_same_walk(tmp_path):
    walk, f = _walk_as_bvh(tmp_path)
    m = bvh.BvhMotion(path=str(f), hold_s=1.0, heading_deg=40.0)
    assert m.family == "isptrack"
    assert m.hinge_range["shank_r"] > np.radians(30)                 # the knees flex in a walk
    t = np.arange(0.0, m.end_s, 0.05)
    R, _ = m.frames(t)
    body = BodyModel(SEGS, m.geometry)
    rel = np.swapaxes(R[:, body.joint_parent], -1, -2) @ R[:, body.joint_child]
    # the hold: the N-pose, every joint at rest, the body facing 40 deg
    hold = t < 1.0
    _, th = rot.axis_angle_from_matrix(rel[hold].reshape(-1, 3, 3))
    assert th.max() < 1e-9
    assert np.allclose(R[hold, 0], rot.rot_z(np.radians(40.0)), atol=1e-9)
    # after the blend: each joint's rotation is the walk's at the same clip time (the walk's own t)
    after = t > 1.0 + m.blend_s + 0.1
    Rw, _ = walk.frames(t[after] - 1.0)
    rel_w = np.swapaxes(Rw[:, body.joint_parent], -1, -2) @ Rw[:, body.joint_child]
    _, err = rot.axis_angle_from_matrix(np.swapaxes(rel[after], -1, -2) @ rel_w)
    assert np.degrees(err).max() < 1.0, np.degrees(err).max(axis=0)   # the B-spline through the frames
    # and the knee bends about the shank's x axis, backwards
    knee = rel[after][:, body.joints.index("knee_r")]
    axis, ang = rot.axis_angle_from_matrix(knee)
    big = ang > np.radians(20)
    assert (axis[big, 0] < -0.99).all()


def test_the_blend_into_the_clip_is_smooth():
    """No impulse where the clip starts moving: the rates and accelerations of the truth stay bounded
    through the blend (a jump in velocity would read as thousands of m/s^2)."""
    from isptrack.sim.motion import derivatives
    from isptrack.sim.sensors import mount_positions
    m = bvh.BvhMotion(path=str(_cmu_like_clip()), hold_s=1.0, heading_deg=0.0)
    t = np.arange(0.5, 3.0, 0.002)
    _, om, _, acc = derivatives(m, t, mount_positions(m))
    assert np.abs(om).max() < 20.0 and np.linalg.norm(acc, axis=-1).max() < 100.0


_TMP = {}


def _cmu_like_clip():
    """A small clip with the CMU family's joints, legs walking (hips and knees swinging), arms bending."""
    import tempfile
    if "cmu" in _TMP:
        return _TMP["cmu"]
    names = [("Hips", None, (0, 0, 0)), ("LeftHip", "Hips", (1.2, -1.6, 0)), ("LeftKnee", "LeftHip", (0, -7.5, 0)),
             ("LeftAnkle", "LeftKnee", (0, -7.0, 0)), ("LeftToe", "LeftAnkle", (0, -0.5, 2.2)),
             ("RightHip", "Hips", (-1.2, -1.6, 0)), ("RightKnee", "RightHip", (0, -7.5, 0)),
             ("RightAnkle", "RightKnee", (0, -7.0, 0)), ("RightToe", "RightAnkle", (0, -0.5, 2.2)),
             ("Chest2", "Hips", (0, 4.0, 0)), ("Head", "Chest2", (0, 3.2, 0)),
             ("LeftShoulder", "Chest2", (3.0, 1.5, 0)), ("LeftElbow", "LeftShoulder", (0, -4.2, 0)),
             ("LeftWrist", "LeftElbow", (0, -3.3, 0)), ("RightShoulder", "Chest2", (-3.0, 1.5, 0)),
             ("RightElbow", "RightShoulder", (0, -4.2, 0)), ("RightWrist", "RightElbow", (0, -3.3, 0))]
    kids = {n: [c for c, p, _ in names if p == n] for n, _, _ in names}
    lines = ["HIERARCHY"]

    def node(n, depth):
        off = dict((a, o) for a, _, o in names)[n]
        lines.append(("ROOT " if depth == 0 else "JOINT ") + n)
        lines.append("{")
        lines.append("OFFSET %g %g %g" % off)
        lines.append("CHANNELS 6 Xposition Yposition Zposition Zrotation Yrotation Xrotation" if depth == 0
                     else "CHANNELS 3 Zrotation Yrotation Xrotation")
        for c in kids[n]:
            node(c, depth + 1)
        if not kids[n]:
            lines.extend(["End Site", "{", "OFFSET 0 -1 0", "}"])
        lines.append("}")
    node("Hips", 0)
    fr = 120
    t = np.arange(0, 4.0, 1 / fr)
    order = []

    def walk(n):
        order.append(n)
        for c in kids[n]:
            walk(c)
    walk("Hips")
    rows = []
    for tt in t:
        ph = 2 * np.pi * tt / 1.1
        v = {"Hips": [0.0, 17.0, 3.0 * tt, 0, 0, 0]}
        for side, off in (("Left", 0.0), ("Right", np.pi)):
            v[f"{side}Hip"] = [0, 0, 25 * np.sin(ph + off)]
            v[f"{side}Knee"] = [0, 0, 30 + 30 * np.cos(ph + off)]
            v[f"{side}Elbow"] = [0, 0, -(40 + 30 * np.sin(ph + off))]
        rows.append(" ".join(" ".join(f"{x:.5f}" for x in v.get(n, [0, 0, 0])) for n in order))
    lines += ["MOTION", f"Frames: {len(t)}", f"Frame Time: {1 / fr:.6f}"] + rows
    f = tempfile.NamedTemporaryFile("w", suffix=".bvh", delete=False)
    f.write("\n".join(lines) + "\n")
    f.close()
    _TMP["cmu"] = f.name
    return f.name


def test_a_cmu_skeleton_is_recognised_and_its_hinges_become_the_x_axes():
    m = bvh.BvhMotion(path=_cmu_like_clip(), hold_s=1.0)
    assert m.family == "cmu"
    t = np.arange(2.6, m.end_s, 0.02)
    R, _ = m.frames(t)
    body = BodyModel(SEGS, m.geometry)
    rel = np.swapaxes(R[:, body.joint_parent], -1, -2) @ R[:, body.joint_child]
    for j, sign in (("knee_r", -1), ("knee_l", -1), ("elbow_r", 1), ("elbow_l", 1)):
        axis, ang = rot.axis_angle_from_matrix(rel[:, body.joints.index(j)])
        big = ang > np.radians(15)
        assert big.any() and (sign * axis[big, 0] > 0.99).all(), j     # flexion about +-x as anatomy has it


def test_axes_without_an_anatomical_sign_follow_the_signed_ones_at_any_heading_error():
    """A heading error of 150 deg: the knees' signed fits say 150; the ankles', which anatomy cannot sign,
    come out nearest +x, at -30. They are turned to 150, not averaged with it (the mean of 150 and -30
    is anything), and without a signed fit they are not used at all."""
    from isptrack.functional import AxisFit, solve

    def fit(joint, seg, d, signed):
        return AxisFit(joint, seg, np.array([np.cos(d), -np.sin(d), 0.0]), d, 0.1, 0.0, True, "", signed)
    d, back = np.radians(150.0), np.radians(-30.0)
    fits = [fit("knee_r", "thigh_r", d, True), fit("knee_r", "shank_r", d, True),
            fit("ankle_r", "shank_r", back, False), fit("ankle_r", "foot_r", back, False),
            fit("ankle_l", "shank_l", back, False), fit("ankle_l", "foot_l", back, False)]
    res = solve(SEGS, fits)
    assert abs(np.degrees(res.heading_error) - 150.0) < 1e-6
    assert np.allclose(np.degrees(res.d), 150.0)
    alone = solve(SEGS, fits[2:])
    assert not any(f.usable for f in alone.fits) and not alone.ok


def test_mounting_kinds():
    a, b = mounts("any", 1), mounts("any", 2)
    assert np.allclose(a @ np.swapaxes(a, -1, -2), np.eye(3), atol=1e-12) and np.allclose(np.linalg.det(a), 1)
    _, th = rot.axis_angle_from_matrix(np.concatenate([a, b]))
    assert np.degrees(th).max() > 100 and not np.allclose(a, b)       # at any angle, not within 30 deg
    _, th = rot.axis_angle_from_matrix(mounts("askew", 1))
    assert 9.9 <= np.degrees(th).min() and np.degrees(th).max() <= 30.01
    assert np.allclose(mounts("aligned", 1), np.eye(3))
    with pytest.raises(ValueError, match="mount must be"):
        mounts("sideways", 1)


def test_sim_urls_take_a_clip_and_a_mounting(tmp_path):
    from service.simhub import SimOptions
    o = SimOptions.from_query(f"bvh={_cmu_like_clip()}&mount=any&hold=2")
    assert o.mount == "any" and isinstance(o.make_motion(), bvh.BvhMotion)
    assert np.allclose(o.mounts(), mounts("any", 0))
    assert SimOptions.from_query("askew=1").mounts() is not None and SimOptions().mounts() is None
    with pytest.raises(ValueError, match="mount must be"):
        SimOptions.from_query("mount=upside").mounts()


def test_the_heading_from_motion_at_any_mounting_is_flagged_until_known_then_right():
    """Every pack at a random rotation (the lower trunk's too), the subject facing 37 deg: the N-pose
    cannot know the heading; frames say so (FLAG_HEADING_UNKNOWN) until the knees' and elbows' motion has
    found it, and from then on every segment's heading is right and no frame is flagged again."""
    m = bvh.BvhMotion(path=_cmu_like_clip(), hold_s=2.0, heading_deg=37.0)
    r = run_body(m, m.end_s, mounts=mounts("any", 1), seed=1, sensors=SensorParams.ideal())
    unknown = (r.flags & FLAG_HEADING_UNKNOWN).any(1)
    assert unknown[0] and not unknown[-1]
    k = int(np.argmax(~unknown))
    assert not unknown[k:].any()                                      # once known, known
    assert r.t[k] < 5.0, r.t[k]
    he = np.abs(r.heading_errors_deg())
    assert np.percentile(he[k:], 95) < 3.0, np.percentile(he[k:], 95)
    assert r.tracker.heading_state() == "known"
    # landing was a blend: no tick turned any segment's heading by more than 180 deg/s allows, plus motion
    est = rot.quat_from_matrix(r.R_est[:, 0])
    _, step = rot.axis_angle_from_quat(rot.quat_mul(rot.quat_conj(est[:-1]), est[1:]))
    assert np.degrees(step).max() < 5.0


def test_isptrack_sim_plays_a_clip_on_ptys_and_refuses_a_missing_one(tmp_path):
    """The command line: ``isptrack sim --bvh FILE --mount any`` makes the ptys and streams frames that
    decode; a clip that is not there is a clear error (exit 2), before any pty is made."""
    import os
    import subprocess
    import sys
    import time
    from pathlib import Path

    from isptrack import protocol as P
    exe = str(Path(sys.executable).parent / "isptrack")
    bad = subprocess.run([exe, "sim", "--dir", str(tmp_path / "x"), "--bvh", str(tmp_path / "none.bvh")],
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "none.bvh" in bad.stderr and not (tmp_path / "x").exists()
    d = tmp_path / "isp"
    p = subprocess.Popen([exe, "sim", "--dir", str(d), "--bvh", _cmu_like_clip(), "--mount", "any",
                          "--segments", "thigh_r,shank_r", "--duration", "6"], stderr=subprocess.DEVNULL)
    try:
        for _ in range(200):
            if (d / "shank_r").exists():
                break
            time.sleep(0.05)
        fd = os.open(d / "shank_r", os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
        data = b""
        t_end = time.monotonic() + 3.0
        while time.monotonic() < t_end:
            try:
                data += os.read(fd, 65536)
            except BlockingIOError:
                time.sleep(0.02)
        os.close(fd)
    finally:
        p.terminate()
        p.wait(10)
    dec = P.BinaryDecoder()
    out = dec.feed(data)
    c = dec.counters
    assert c.samples > 100 and c.crc_errors == 0 and len(out.infos) >= 1, c
