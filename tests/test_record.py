"""Raw recording, deterministic replay, and export, with real daemon processes and real files."""

import csv
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from isptrack import recording
from isptrack import rotations as rot
from isptrack.messages import Frame
from service import export
from tests.conftest import tool

SEGS = ("lower_trunk", "upper_trunk", "head", "thigh_r", "shank_r")


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def write_cfg(tmp, port, record=True, reader="auto"):
    lines = ['subject = "s1"', "[loop]", "rate_hz = 50", f'io_reader = "{reader}"', "[zenoh]",
             f'listen = ["tcp/127.0.0.1:{port}"]',
             "[record]", f"enabled = {str(record).lower()}"]
    for s in SEGS:
        lines += ["[[isp]]", f'segment = "{s}"', f'port = "sim://{s}?motion=walk&rate=100&hold=1.5"']
    p = tmp / "config.toml"
    p.write_text("\n".join(lines) + "\n")
    return p


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("rec")
    port = free_port()
    cfg = write_cfg(tmp, port)
    env = dict(os.environ, STATE_DIRECTORY=str(tmp))
    d = subprocess.Popen([tool("isptrackd"), "--config", str(cfg)], env=env, stderr=subprocess.DEVNULL)
    # meanwhile, a recorder of the published frames on another process
    time.sleep(1.0)
    r = subprocess.Popen([tool("isptrack"), "record", str(tmp / "live.frames"), "--count", "60",
                          "-e", f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE, text=True)
    time.sleep(4.0)
    d.send_signal(signal.SIGTERM)
    assert d.wait(10) == 0
    r.wait(30)
    files = sorted((tmp / "recordings").glob("*.isprec"))
    assert files
    return tmp, files[0], port


def test_recording_has_header_and_every_sample(rec):
    tmp, f, _ = rec
    with open(f, "rb") as fh:
        recs = list(recording.read(fh))
    h = recs[0]
    assert h["k"] == "header" and h["config"]["subject"] == "s1" and "wall_minus_mono_ns" in h
    samples = [r for r in recs[1:] if r["k"] == "s"]
    per = {}
    for r in samples:
        t_us, rs, gyr, acc, mag = recording.values(r)
        per[r["seg"]] = per.get(r["seg"], 0) + len(t_us)
        assert gyr.shape == acc.shape == mag.shape == (len(t_us), 3)
    assert set(per) == set(SEGS) and min(per.values()) > 200       # ~4 s at 100 Hz, less before INFO
    # a truncated copy reads everything before the cut
    data = f.read_bytes()
    cut = tmp / "cut.isprec"
    cut.write_bytes(data[:-37])
    with open(cut, "rb") as fh:
        n = len(list(recording.read(fh)))
    assert n in (len(recs) - 1, len(recs))


def test_replay_is_deterministic_bit_for_bit(rec, tmp_path):
    tmp, f, _ = rec
    outs = []
    for k in range(2):
        out = tmp_path / f"frames{k}.bin"
        r = subprocess.run([tool("isptrackd"), "--replay", str(f), "--fast", "--frames-out", str(out)],
                           capture_output=True, text=True, timeout=120,
                           env=dict(os.environ, STATE_DIRECTORY=str(tmp_path)))
        assert r.returncode == 0, r.stderr
        outs.append(out.read_bytes())
    assert outs[0] == outs[1] and len(outs[0]) > 0
    frames = export.read_frames(str(tmp_path / "frames0.bin"))
    assert len(frames) > 150                                   # ~4 s at 50 Hz
    Frame.model_validate(frames[-1])
    ticks = [x["tick"] for x in frames]
    assert ticks == list(range(len(ticks)))
    # the loop's own packer (messages.packer) makes the bytes messages.pack makes
    from isptrack import messages
    assert b"".join(messages.pack(x) for x in frames) == outs[0]


def test_a_fast_replay_with_a_bad_configuration_exits_78_at_once(rec, tmp_path):
    """isptrackd starts a fast replay's reading process before it reads its configuration
    (service.isptrackd): a configuration it refuses still names the key and exits 78, the process with it
    (which shares its stderr: the run would wait for it)."""
    _, f, _ = rec
    bad = tmp_path / "bad.toml"
    bad.write_text("[loop]\nrate_hz = -5\n")
    r = subprocess.run([tool("isptrackd"), "--replay", str(f), "--fast", "--config", str(bad)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 78 and "loop.rate_hz" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr, r.stderr


def test_sigkill_loses_at_most_the_last_second(tmp_path):
    port = free_port()
    cfg = write_cfg(tmp_path, port)
    d = subprocess.Popen([tool("isptrackd"), "--config", str(cfg)], stderr=subprocess.DEVNULL,
                         env=dict(os.environ, STATE_DIRECTORY=str(tmp_path)))
    time.sleep(4.0)
    killed = time.monotonic_ns()
    d.kill()
    d.wait(10)
    f = sorted((tmp_path / "recordings").glob("*.isprec"))[0]
    with open(f, "rb") as fh:
        recs = list(recording.read(fh))
    last_rx = max(r["rx"] for r in recs if r.get("k") == "s")
    assert killed - last_rx < 1.5e9


def test_export_bvh_csv_sto_c3d(rec, tmp_path):
    tmp, f, _ = rec
    frames_file = tmp_path / "f.bin"
    subprocess.run([tool("isptrackd"), "--replay", str(f), "--fast", "--frames-out", str(frames_file)],
                   check=True, capture_output=True, timeout=120, env=dict(os.environ, STATE_DIRECTORY=str(tmp_path)))
    frames = export.read_frames(str(frames_file))
    for fmt in ("bvh", "csv", "sto", "c3d"):
        r = subprocess.run([tool("isptrack"), "export", str(frames_file), "--format", fmt, "--out",
                            str(tmp_path / f"out.{fmt}")], capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
    # C3D, read back with ezc3d: the joints' and chain ends' virtual markers in mm, the centre of mass, rate
    ezc3d = pytest.importorskip("ezc3d")
    c = ezc3d.c3d(str(tmp_path / "out.c3d"))
    labels = c["parameters"]["POINT"]["LABELS"]["value"]
    assert labels[:len(SEGS)] == [export.C3D_PROXIMAL[s] for s in frames[0]["segments"]] and labels[-1] == "COM"
    assert labels[len(SEGS):-1] == [export.C3D_DISTAL[s] for s in frames[0]["segments"] if s in export.C3D_DISTAL]
    rate = 1e9 / np.median(np.diff([fr["t_ns"] for fr in frames]))
    assert c["parameters"]["POINT"]["RATE"]["value"][0] == pytest.approx(rate, rel=1e-6)
    pts = c["data"]["points"]
    assert pts.shape[1:] == (len(labels), len(frames))
    k = len(frames) // 2
    if all(frames[k]["valid"]):
        np.testing.assert_allclose(pts[:3, :len(SEGS), k].T, np.array(frames[k]["p_prox"]) * 1000, atol=0.01)
        np.testing.assert_allclose(pts[:3, -1, k], np.array(frames[k]["com"]) * 1000, atol=0.01)
    # CSV: one row per frame, joint angles in degrees
    rows = list(csv.reader(open(tmp_path / "out.csv")))
    assert len(rows) == len(frames) + 1
    j = rows[0].index("knee_r_angle_deg")
    np.testing.assert_allclose([float(r[j]) for r in rows[1:]], np.degrees([fr["angle"][frames[0]["joints"]
                                                                            .index("knee_r")] for fr in frames]),
                               atol=1e-3)
    # STO: OpenSense header and one quaternion per segment
    sto = (tmp_path / "out.sto").read_text().splitlines()
    assert sto[1] == "DataType=Quaternion" and sto[4] == "endheader" and "pelvis_imu" in sto[5]
    assert len(sto) == 6 + len(frames)
    # BVH, read back with an independent parser: world positions and rotations of every segment
    bvhio = pytest.importorskip("bvhio")
    root = bvhio.readAsHierarchy(str(tmp_path / "out.bvh"))
    joints = {j[0].Name: j[0] for j in root.layout()}
    assert set(joints) == set(SEGS)

    def world_rot(j):
        q = j.RotationWorld          # glm quat (w, x, y, z)
        return rot.matrix_from_quat(np.array([q.w, q.x, q.y, q.z]))
    root.loadRestPose()              # bvhio orients its joints along the bones: compare against rest
    rest = {s: world_rot(j) for s, j in joints.items()}
    for k in (0, len(frames) // 2, len(frames) - 1):
        root.loadPose(k)
        fr = frames[k]
        for i, s in enumerate(fr["segments"]):
            p = np.array(joints[s].PositionWorld)
            np.testing.assert_allclose(p, export.C @ np.array(fr["p_prox"][i]) * 100, atol=0.05)
            Rb = world_rot(joints[s]) @ rest[s].T
            R = export.C @ rot.matrix_from_quat(np.array(fr["q"][i])) @ export.C.T
            assert np.degrees(rot.axis_angle_from_matrix(Rb.T @ R)[1]) < 0.05


def test_record_cli_captures_published_frames(rec):
    tmp, _, _ = rec
    with open(tmp / "live.frames", "rb") as fh:
        frames = list(recording.read(fh))
    assert 50 <= len(frames) <= 60
    Frame.model_validate(frames[0])
    ticks = [x["tick"] for x in frames]
    assert ticks == sorted(ticks)


@pytest.fixture(scope="module")
def frames_file(rec, tmp_path_factory):
    tmp, f, _ = rec
    out = tmp_path_factory.mktemp("frames") / "f.bin"
    subprocess.run([tool("isptrackd"), "--replay", str(f), "--fast", "--frames-out", str(out)], check=True,
                   capture_output=True, timeout=120, env=dict(os.environ, STATE_DIRECTORY=str(out.parent)))
    return out


def test_plot_draws_joint_angles_and_paths(frames_file, tmp_path):
    pytest.importorskip("matplotlib")
    from service import plot
    png = tmp_path / "p.png"
    r = subprocess.run([tool("isptrack"), "plot", str(frames_file), "--out", str(png), "--joints", "knee_r,hip_r",
                        "--ends", "shank_r,head"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    import matplotlib.image as mpimg
    img = mpimg.imread(png)
    assert img.shape[:2] == (700, 1200)
    assert (img[..., :3].min(axis=2) < 0.9).mean() > 0.02          # something is drawn, not a blank page
    frames = export.read_frames(str(frames_file))
    fig = plot.figure(frames, ["knee_r", "hip_r"], ["shank_r", "head"])
    lines = fig.axes[0].get_lines()
    assert [ln.get_label() for ln in lines] == ["knee_r", "hip_r"]
    k = frames[0]["joints"].index("knee_r")
    want = np.degrees([fr["angle"][k] if fr["joint_valid"][k] else np.nan for fr in frames])
    np.testing.assert_allclose(lines[0].get_ydata(), want)
    s = frames[0]["segments"].index("shank_r")
    top = fig.axes[1].get_lines()[0]
    valid = np.array([fr["valid"][s] for fr in frames])
    np.testing.assert_allclose(np.asarray(top.get_xdata())[valid],
                               [fr["p_dist"][s][0] for fr in frames if fr["valid"][s]])
    # a joint the frames do not hold is an error that names it
    r = subprocess.run([tool("isptrack"), "plot", str(frames_file), "--out", str(png), "--joints", "knee_x"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "knee_x" in r.stderr


def test_recorder_rotates_by_size_with_a_header_per_file(tmp_path):
    from service.recorder import Recorder
    n_hdr = {"n": 0}

    def header():
        n_hdr["n"] += 1
        return recording.header({"subject": "s1"}, None, {}, 0, 0)
    r = Recorder(tmp_path, header, max_bytes=20_000, max_s=3600)
    r.open()
    rng = np.random.default_rng(1)
    sent = []
    for k in range(200):
        g, a, m = (rng.normal(size=(5, 3)) for _ in range(3))
        rec_ = recording.samples("head", 0, k * 10_000_000, np.arange(5) + 5 * k, None, g, a, m)
        sent.append(rec_)
        r.write(rec_)
    r.close()
    r.write(sent[0])                       # after close: ignored, not an error
    files = sorted(tmp_path.glob("*.isprec"))
    assert len(files) == len(r.files) >= 3 and n_hdr["n"] == len(files)
    got = []
    for i, f in enumerate(files):
        assert f.stat().st_size < 20_000 + 2_000
        with open(f, "rb") as fh:
            recs = list(recording.read(fh))
        assert recs[0]["k"] == "header" and recs[0]["part"] == i
        got += recs[1:]
    assert got == sent                     # nothing lost or reordered across the rotation


def _recording(port, action, *extra):
    r = subprocess.run([tool("isptrack"), "recording", action, "--json", "-e", f"tcp/127.0.0.1:{port}", *extra],
                       capture_output=True, text=True, timeout=60)
    return r.returncode, (json.loads(r.stdout) if r.returncode == 0 else r.stderr)


@pytest.mark.parametrize("reader", ["thread", "process"])
def test_raw_samples_on_zenoh_and_recording_started_over_zenoh(tmp_path, reader):
    """publish.raw: a recorder on another process captures the raw samples (and frames) into a file that
    replays; the daemon's own recording is started and stopped by queries. With the ports read in a thread
    of the daemon or in its I/O process (the raw records cross the pipe)."""
    port = free_port()
    cfg = write_cfg(tmp_path, port, record=False, reader=reader)
    cfg.write_text(cfg.read_text().replace("[record]", "[publish]\nraw = true\n[record]"))
    env = dict(os.environ, STATE_DIRECTORY=str(tmp_path))
    d = subprocess.Popen([tool("isptrackd"), "--config", str(cfg)], env=env, stderr=subprocess.DEVNULL)
    try:
        rc, st = (1, None)
        for _ in range(40):                      # until the daemon answers
            rc, st = _recording(port, "status")
            if rc == 0:
                break
            time.sleep(0.25)
        assert rc == 0 and st["recording"] is False
        remote = tmp_path / "remote.isprec"
        r = subprocess.Popen([tool("isptrack"), "record", str(remote), "--raw", "--duration", "4",
                              "-e", f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE, text=True)
        time.sleep(0.5)
        rc, st = _recording(port, "start")
        assert rc == 0 and st["recording"] and st["started"], st
        rc, again = _recording(port, "start")          # already running: same file, not a second one
        assert rc == 0 and not again["started"] and again["file"] == st["file"]
        for sel in ("body/s1/record?action=rewind", "body/s1/record?speed=2"):   # a bad query: an error reply
            g = subprocess.run([sys.executable, "-m", "tests.zget", f"tcp/127.0.0.1:{port}", sel],
                               capture_output=True, text=True, timeout=60)
            replies = json.loads(g.stdout)
            assert len(replies) == 1 and "err" in replies[0] and replies[0]["err"]["ok"] is False, replies
        out = r.communicate(timeout=30)[0]
        assert r.returncode == 0 and "raw samples" in out
        rc, stopped = _recording(port, "stop")
        assert rc == 0 and stopped["stopped"] and stopped["records"] > 0
    finally:
        d.send_signal(signal.SIGTERM)
        assert d.wait(10) == 0
    local = Path(st["file"])
    assert local.is_file() and local.parent == tmp_path / "recordings"
    with open(local, "rb") as fh:
        loc = list(recording.read(fh))
    with open(remote, "rb") as fh:
        rem = list(recording.read(fh))
    assert loc[0]["k"] == "header" and rem[0]["k"] == "header" and rem[0]["config"]["subject"] == "s1"
    rem_s = [x for x in rem if x.get("k") == "s"]
    rem_frames = [x for x in rem if "q" in x]
    assert rem_frames and {x["seg"] for x in rem_s} == set(SEGS)
    rx = [x["rx"] for x in rem_s]
    assert rx == sorted(rx)                                         # written in receive order
    # the raw records published are the very records the daemon recorded, byte for byte
    loc_s = {(x["seg"], x["rx"]): x for x in loc if x.get("k") == "s"}
    span = (min(k[1] for k in loc_s), max(k[1] for k in loc_s))
    both = [x for x in rem_s if span[0] <= x["rx"] <= span[1]]
    assert len(both) > 100 and all(loc_s[(x["seg"], x["rx"])] == x for x in both)
    # the remote file replays through the unchanged pipeline
    frames_out = tmp_path / "replayed.bin"
    rr = subprocess.run([tool("isptrackd"), "--replay", str(remote), "--fast", "--frames-out", str(frames_out)],
                        capture_output=True, text=True, timeout=120, env=env)
    assert rr.returncode == 0, rr.stderr
    frames = export.read_frames(str(frames_out))
    assert len(frames) > 100 and all(frames[-1]["valid"])


def _samples(k):
    rng = np.random.default_rng(k)
    g, a, m = (rng.normal(size=(8, 3)) for _ in range(3))
    return recording.samples("head", 0, k * 10_000_000, np.arange(8) + 8 * k, None, g, a, m)


def _hdr():
    return recording.header({"subject": "s1"}, None, {}, 0, 0)


def test_a_stop_and_a_start_in_one_second_make_two_files_and_the_floor_is_kept(tmp_path):
    from service.recorder import Recorder
    a = Recorder(tmp_path, _hdr, 10**9, 3600)
    a.open()
    a.write(_samples(1))
    a.close()
    b = Recorder(tmp_path, _hdr, 10**9, 3600)
    b.open()
    b.write(_samples(2))
    b.close()
    files = sorted(tmp_path.glob("*.isprec"))
    assert len(files) == 2 and a.files != b.files
    for f, k in zip([a.files[0], b.files[0]], (1, 2)):
        with open(f, "rb") as fh:
            recs = list(recording.read(fh))
        assert [r["k"] for r in recs] == ["header", recs[1]["k"]] and recs[1] == _samples(k)
    c = Recorder(tmp_path, _hdr, 10**9, 3600, min_free_bytes=10**18)     # more than any disk has free
    with pytest.raises(OSError, match="free"):
        c.open()
    assert len(list(tmp_path.glob("*.isprec"))) == 2


def test_the_reading_path_never_waits_for_the_disk(tmp_path):
    from service.recorder import Recorder
    r = Recorder(tmp_path, _hdr, 10**9, 3600, queue_records=10)
    for k in range(25):                  # the writer is not running: the queue fills, the rest is counted
        r.write(_samples(k))
    assert r.dropped == 15 and r.status()["queued"] == 10


def test_a_full_disk_closes_the_part_and_recording_resumes_in_a_new_one(tmp_path):
    # the file-size limit makes writes fail as a full disk does (EFBIG; no tmpfs needed): each part that
    # fails is closed and stays readable, the recorder says so, and resumes in a new part
    code = (
        "import resource, signal, sys, time\n"
        "signal.signal(signal.SIGXFSZ, signal.SIG_IGN)\n"
        "resource.setrlimit(resource.RLIMIT_FSIZE, (40_000, 40_000))\n"
        "from tests.test_record import _samples, _hdr\n"
        "from service.recorder import Recorder\n"
        "r = Recorder(sys.argv[1], _hdr, 10**9, 3600, fsync_s=0.05)\n"
        "r.open()\n"
        "states = set()\n"
        "for k in range(400):\n"
        "    r.write(_samples(k)); time.sleep(0.003); states.add(r.state)\n"
        "time.sleep(1.5)\n"
        "r.close()\n"
        "import json; print(json.dumps([r.errors, len(r.files), r.records, r.dropped, sorted(states)]))\n")
    import sys
    out = subprocess.run([sys.executable, "-c", code, str(tmp_path)], capture_output=True, text=True,
                         cwd=Path(__file__).parent.parent, timeout=120)
    assert out.returncode == 0, out.stderr
    errors, nfiles, records, dropped, states = json.loads(out.stdout.strip().splitlines()[-1])
    assert int(errors) >= 1 and int(nfiles) >= 2 and "waiting for space" in states, out.stdout
    total = 0
    for f in sorted(tmp_path.glob("*.isprec")):
        with open(f, "rb") as fh:
            recs = list(recording.read(fh))
        assert recs[0]["k"] == "header"          # every part opens with its header and reads back
        total += len(recs) - 1
    # every record is counted once: on disk (records: flushed), or dropped (a failed flush's buffer, a full
    # queue, waiting for space); what was counted on disk reads back (a failed part may end in a fragment)
    assert total >= int(records) and int(records) + int(dropped) <= 400


@pytest.fixture(scope="module")
def jumps_rec(tmp_path_factory):
    """A raw recording of all 15 packs on a subject doing six forward jumps (sim:// ports, live daemon)."""
    from isptrack.body import SEGMENTS
    tmp = tmp_path_factory.mktemp("jumps")
    lines = ['subject = "s1"', "[loop]", "rate_hz = 50", "[zenoh]", f'listen = ["tcp/127.0.0.1:{free_port()}"]',
             "[record]", "enabled = true", "[calibration]", "still_s = 0.5"]
    for s in SEGMENTS:
        lines += ["[[isp]]", f'segment = "{s}"', f'port = "sim://{s}?motion=jumps&rate=100&hold=2"']
    (tmp / "config.toml").write_text("\n".join(lines) + "\n")
    d = subprocess.Popen([tool("isptrackd"), "--config", str(tmp / "config.toml")], stderr=subprocess.DEVNULL,
                         env=dict(os.environ, STATE_DIRECTORY=str(tmp)))
    time.sleep(13.0)                      # the N-pose, six jumps, standing
    d.send_signal(signal.SIGTERM)
    assert d.wait(10) == 0
    return tmp, sorted((tmp / "recordings").glob("*.isprec"))[0]


def test_a_smoothed_replay_revises_the_flights_and_nothing_else(jumps_rec, tmp_path):
    tmp, f = jumps_rec
    env = dict(os.environ, STATE_DIRECTORY=str(tmp_path))
    out = {}
    for name, extra in (("live", []), ("smoothed", ["--smooth", "1"])):
        out[name] = tmp_path / f"{name}.bin"
        r = subprocess.run([tool("isptrackd"), "--replay", str(f), "--fast", "--frames-out", str(out[name]), *extra],
                           capture_output=True, text=True, timeout=120, env=env)
        assert r.returncode == 0, r.stderr
    a, b = export.read_frames(str(out["live"])), export.read_frames(str(out["smoothed"]))
    got = re.search(r"smoother: (\d+) flights revised, (\d+) passed through", r.stderr)
    down = np.array([x["contact"] for x in a]).any(1)
    air = ~down & np.maximum.accumulate(down)                  # no foot down, after one was
    # flights whose landing and the 80 ms after it are in the recording (50 Hz: 5 frames down)
    lands = np.flatnonzero(air[:-1] & down[1:]) + 1
    flights = sum(bool(down[k:k + 5].all()) and k + 5 <= len(down) for k in lands)
    assert got and int(got[1]) == flights >= 5 and got[2] == "0", (got and got[0], flights)
    # every frame, in order, the last second's too (flushed at the end)
    assert [x["tick"] for x in a] == [x["tick"] for x in b] and len(a) > 400
    assert all(x["smoothed_s"] == 1.0 for x in b) and "smoothed_s" not in a[0]
    Frame.model_validate(b[-1])
    assert np.array_equal([x["q"] for x in a], [x["q"] for x in b])
    assert [x["contact"] for x in a] == [x["contact"] for x in b]
    d = np.array([x["p_prox"] for x in b]) - np.array([x["p_prox"] for x in a])
    assert np.abs(d - d[:, :1]).max() < 1e-9                    # one translation a frame, the same for all
    first = np.argmax(air)
    assert first > 50 and np.abs(d[:first]).max() == 0.0         # nothing before the first take-off
    assert np.abs(d[air, 0, 2]).max() > 0.005                    # the flights' heights revised
    # the same smoother over the frames at export: the same frames; frames smoothed already are refused
    r = subprocess.run([tool("isptrack"), "export", str(out["live"]), "--format", "csv", "--smooth", "1",
                        "--out", str(tmp_path / "s.csv")], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    rows = list(csv.reader(open(tmp_path / "s.csv")))
    col = rows[0].index("lower_trunk_prox_z")
    np.testing.assert_allclose([float(x[col]) for x in rows[1:]], [x["p_prox"][0][2] for x in b], atol=1e-5)
    r = subprocess.run([tool("isptrack"), "export", str(out["smoothed"]), "--smooth"], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 65 and "smoothed already" in r.stderr
    r = subprocess.run([tool("isptrackd"), "--smooth", "1"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "needs --replay" in r.stderr


def _doctored(src: Path, dst: Path) -> None:
    """A copy of recording ``src`` with what a short live run seldom holds: sensor calibrations for two
    segments, a read beginning an epoch, a swap, a frame record, a record of a segment not configured
    (due times still follow it), an empty read, a record received earlier than the one before it, and five
    damaged records and a stray value."""
    from isptrack.calib import SensorCalibration
    with open(src, "rb") as fh:
        recs = list(recording.read(fh))
    h = recs[0]
    rng = np.random.default_rng(3)
    cals = {}
    for seg in ("thigh_r", "head"):
        c = SensorCalibration(f"SN-{seg}")
        c.gyr_bias, c.acc_offset = rng.normal(0, 0.01, 3), rng.normal(0, 0.05, 3)
        c.acc_scale, c.mag_offset = 1 + rng.normal(0, 0.01, 3), rng.normal(0, 3, 3)
        c.mag_soft = np.eye(3) + rng.normal(0, 0.03, (3, 3))
        cals[seg] = c.to_dict()
    h["sensor_calibration"] = cals
    body = [r for r in recs[1:] if r["k"] == "s"]
    out = [h]
    for k, r in enumerate(body):
        if k == len(body) // 3 and r["seg"] == body[k]["seg"]:
            r = dict(r, rs=[True] + [False] * (len(r["t_us"]) - 1))
        if k == len(body) // 2:
            out.append(recording.swap(r["seg"], r["dev"], r["rx"], "SN-other"))
            out.append({"k": "frame", "rx": r["rx"] + 10**9})
            out.append(recording.samples("nowhere", 1, r["rx"] + 30_000_000, np.arange(3), None,
                                         np.zeros((3, 3)), np.zeros((3, 3)), np.zeros((3, 3))))
        if k == 2 * len(body) // 3:
            out.append(dict(r, t_us=[], v=b"", rs=None))
            r = dict(r, rx=r["rx"] - 9_000_000)
        if k == 3 * len(body) // 4:       # damaged records: counted and skipped, the rest as ever
            out += [dict(r, v=r["v"][:-5]), dict(r, t_us="garbage"), dict(r, rx=None),
                    dict(r, rs=[True] * (len(r["t_us"]) + 1)), {"k": "swap", "seg": r["seg"], "rx": r["rx"]}, [1, 2, 3]]
        out.append(r)
    import msgpack
    with open(dst, "wb") as fh:
        for r in out:
            fh.write(msgpack.packb(r, use_bin_type=True))


def test_the_batched_replay_feeds_the_rows_record_by_record_feeding_does(rec, tmp_path):
    """ReplayFeeder's read-ahead (the clock mapped over many reads in one call, every segment's rows
    handed over at once) against the reference, record by record through PortManager.ingest: the same
    rows, bit for bit, at every tick of a 240 Hz loop, and the same clocks and counters at the end."""
    from isptrack import config as cfgmod
    from service.ports import PortManager
    from service.replay import ReplayFeeder
    _, f, _ = rec
    doc = tmp_path / "doctored.isprec"
    _doctored(f, doc)
    runs = []
    for batch, process in ((True, True), (True, False), (False, False)):
        with open(doc, "rb") as fh:
            cfg = cfgmod.from_dict(next(recording.read(fh))["config"], "the recording")
        ports = PortManager(cfg.isp, segments=list(SEGS))
        fd = ReplayFeeder(str(doc), ports, fast=True, batch=batch, process=process)
        ticks = []
        t = fd.t0
        while not fd.done:
            t += 1_000_000_000 // 240
            fd.feed(t)
            rows, counts = ports.store.drain()
            ticks.append([rows[i, :counts[i]] for i in range(len(SEGS))])
        fd.close()
        assert fd.bad_records == 5
        devs = {d.segment: d for _, d in ports.device_stats()}
        runs.append((ticks, devs, fd.samples, ports.status()))
    (p, dp, np_, sp), (a, da, na, _), (b, db, nb, sb) = runs
    assert len(a) == len(b) == len(p) > 1000 and na == nb == np_ > 2000
    for other in (a, p):
        assert all(np.array_equal(x, y) for ta, tb in zip(other, b) for x, y in zip(ta, tb))
    assert sum(len(x) for t in a for x in t) == na
    for seg in SEGS:
        x, y = da[seg], db[seg]
        assert (x.samples, x.rate_hz, x.serial, x.aligner.epochs) == (y.samples, y.rate_hz, y.serial, y.aligner.epochs)
        assert np.array_equal(x.aligner._st, y.aligner._st, equal_nan=True)
        assert np.array_equal(x.aligner._arrival, y.aligner._arrival, equal_nan=True)
        assert x.aligner._pts_t == y.aligner._pts_t and x.aligner.drift_ppm == y.aligner.drift_ppm
    # health, where the process read ahead, shows its clocks and counters: at the end, the reference's
    import dataclasses
    assert [dataclasses.replace(x, cal=None) for x in sp] == [dataclasses.replace(x, cal=None) for x in sb]
    assert da["thigh_r"].cal is not None and any(x.aligner.epochs for x in da.values())
    assert any(x.serial == "SN-other" for x in da.values())


def test_a_replay_whose_reading_process_dies_stops_with_a_clear_error(rec):
    from isptrack import config as cfgmod
    from service.ports import PortManager
    from service.replay import ReplayError, ReplayFeeder
    _, f, _ = rec
    with open(f, "rb") as fh:
        cfg = cfgmod.from_dict(next(recording.read(fh))["config"], "the recording")
    fd = ReplayFeeder(str(f), PortManager(cfg.isp, segments=list(SEGS)), fast=True)
    fd._proc.kill()                   # before it has imported anything: it never sends a chunk
    with pytest.raises(ReplayError, match="ended before the recording did"):
        fd.feed(fd.t0 + 10**9)
    fd.close()


def test_a_replay_in_real_time_gives_the_frames_of_a_fast_one(rec, tmp_path):
    # the two read ahead differently (a tenth of a second in the loop's process; a second, in a process of
    # their own): the frames must not tell
    _, f, _ = rec
    outs = []
    for fast in (True, False):
        out = tmp_path / f"frames-{fast}.bin"
        cmd = [tool("isptrackd"), "--replay", str(f), "--frames-out", str(out)] + (["--fast"] if fast else [])
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=120,
                           env=dict(os.environ, STATE_DIRECTORY=str(tmp_path)))
        assert r.returncode == 0, r.stderr
        outs.append(out.read_bytes())
    assert outs[0] == outs[1] and len(outs[0]) > 0
