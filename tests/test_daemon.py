"""isptrackd end to end: a pty simulator process, the daemon process, and zenoh consumers in this and
other processes (client mode), all real."""

import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from isptrack import rotations as rot
from isptrack.body import SEGMENTS, BodyModel
from isptrack.messages import Frame, Health, Status
from isptrack.sim.motion import make_motion
from service.health import StealMeter
from service.simpty import read_truth
from tests.conftest import ROOT, tool

# timing-sensitive (real-time streams, recovery times): run in one worker after the others (Makefile)
pytestmark = pytest.mark.serial

RATES = {s: (50, 100, 200)[i % 3] for i, s in enumerate(SEGMENTS)}
LOOP_HZ = 50
UNPLUG = ("hand_l", 16.0, 3.0)
HOLD = 7.0


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def client(endpoint):
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    return zenoh.open(conf)

def poll_health(ep, proc, done, box, log=lambda: "", every=0.5, timeout=60.0) -> dict:
    """The daemon's health over zenoh, asked every ``every`` s until ``done(health)``; the session is left
    in ``box["session"]`` (for the caller to close, whatever happens here)."""
    deadline = time.monotonic() + timeout
    while True:
        assert time.monotonic() < deadline and proc.poll() is None, log()
        try:
            box["session"] = box.get("session") or client(ep)
            r = list(box["session"].get("body/s1/health", timeout=3.0))
            h = json.loads(r[0].ok.payload.to_bytes()) if r and r[0].ok is not None else None
        except zenoh.ZError:
            h = None
        if h and done(h):
            return h
        time.sleep(every)



def write_config(path, portdir, endpoint, **loop):
    # the ports read in a process of their own, as above 250 Hz (the other modules' daemons use a thread)
    lines = ['subject = "s1"', "[loop]", f"rate_hz = {loop.get('rate_hz', LOOP_HZ)}", "delay_ms = 20",
             'io_reader = "process"',
             "[zenoh]", 'mode = "router"', f'listen = ["{endpoint}"]',
             "[publish]", "perkey_hz = 25",           # every 2nd tick at 50 Hz (the default 120: every tick)
             "[calibration]", "on_start = true", "still_s = 1.0"]
    for s in SEGMENTS:
        lines += ["[[isp]]", f'segment = "{s}"', f'port = "{portdir}/{s}"']
    path.write_text("\n".join(lines) + "\n")


class Run:
    """A simulator and a daemon running, and every frame this process received."""

    def __init__(self, tmp):
        self.tmp = tmp
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        env = dict(os.environ, STATE_DIRECTORY=str(tmp / "state"))
        env.pop("NOTIFY_SOCKET", None)
        self.env = env
        rates = ",".join(f"{k}={v}" for k, v in RATES.items())
        self.truth = tmp / "truth.bin"
        self.sim = subprocess.Popen(
            [tool("isptrack"), "sim", "--dir", str(tmp / "ports"), "--motion", "walk", "--ideal", "--hold", str(HOLD),
             "--rates", rates, "--truth", str(self.truth), "--unplug", ":".join(map(str, UNPLUG))],
            env=env, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 20
        while not all((tmp / "ports" / s).exists() for s in SEGMENTS):
            assert time.monotonic() < deadline, "simulator did not start"
            time.sleep(0.05)
        cfg = tmp / "config.toml"
        write_config(cfg, tmp / "ports", self.endpoint)
        self.daemon = subprocess.Popen([tool("isptrackd"), "--config", str(cfg)], env=env, cwd=tmp,
                                       stderr=open(tmp / "daemon.log", "wb"))
        self.frames = []
        self.alive = []
        self.session = None
        deadline = time.monotonic() + 30
        while self.session is None:
            try:
                self.session = client(self.endpoint)
            except zenoh.ZError:
                assert time.monotonic() < deadline and self.daemon.poll() is None, self.log()
                time.sleep(0.2)
        self.lock = threading.Lock()
        self.sub = self.session.declare_subscriber("body/s1/frame", self._on_frame)
        self.status = []
        self.sub_status = self.session.declare_subscriber("body/s1/status",
                                                          lambda s: self.status.append(s.payload.to_bytes()))
        self.live = self.session.liveliness().declare_subscriber(
            "body/s1/alive", lambda s: self.alive.append((str(s.kind), time.monotonic())), history=True)

    def _on_frame(self, sample):
        with self.lock:
            self.frames.append((time.monotonic_ns(), sample.payload.to_bytes(), str(sample.encoding)))

    def log(self):
        return (self.tmp / "daemon.log").read_text(errors="replace")[-3000:]

    def sim_time(self):
        header, _ = read_truth(str(self.truth))
        return (time.monotonic_ns() - header["t0_ns"]) / 1e9

    def wait_sim(self, t):
        while self.sim_time() < t:
            assert self.daemon.poll() is None, self.log()
            time.sleep(0.1)

    def health(self):
        replies = list(self.session.get("body/s1/health", timeout=5.0))
        assert replies and replies[0].ok is not None
        return json.loads(replies[0].ok.payload.to_bytes())

    def close(self):
        for e in (self.sub, self.sub_status, self.live):
            e.undeclare()
        self.session.close()
        for p in (self.daemon, self.sim):
            if p.poll() is None:
                p.kill()
                p.wait()


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    r = Run(tmp_path_factory.mktemp("daemon"))
    try:
        yield r
    finally:
        r.close()


def joint_errors_deg(frames, motion, t0_ns):
    """Per frame (decoded dicts), the angle between each published joint rotation and the truth, deg."""
    t = np.array([(f["t_ns"] - t0_ns) / 1e9 for f in frames])
    R_true, _ = motion.frames(t)
    body = BodyModel(list(SEGMENTS))
    errs = []
    for k, f in enumerate(frames):
        q_pc, _, _ = body.joint_angles(R_true[k])
        R_pc = rot.rot_axis_angle(np.array(f["axis"]), np.array(f["angle"]))
        errs.append(np.degrees(rot.axis_angle_from_matrix(np.swapaxes(R_pc, -1, -2) @ rot.matrix_from_quat(q_pc))[1]))
    return np.array(errs)


def decoded(run, t_from=None):
    with run.lock:
        fr = list(run.frames)
    out = [msgpack.unpackb(p) for _, p, _ in fr]
    return out


def test_frames_at_loop_rate_valid_schema(run):
    run.wait_sim(HOLD + 1.0)
    n0 = len(run.frames)
    time.sleep(4.0)
    win = decoded(run)[n0:]
    # a frame for every tick the loop made meanwhile, and the loop on its grid: the frames' instants span
    # the window's 4 s, in ticks at the loop's rate less the slots a loaded machine made it skip (counted
    # in health; test_health_and_status checks that accounting)
    ticks = [x["tick"] for x in win]
    assert ticks == list(range(ticks[0], ticks[0] + len(ticks))), "a frame lost or out of order"
    span = (win[-1]["t_ns"] - win[0]["t_ns"]) / 1e9
    assert 3.4 < span < 4.6, span
    slots = span * LOOP_HZ
    assert 0.5 * slots < len(ticks) - 1 <= slots + 1, (len(ticks), slots)
    _, payload, enc = run.frames[-1]
    assert "msgpack" in enc
    f = Frame.model_validate(msgpack.unpackb(payload))
    assert f.v == 1 and f.segments == list(SEGMENTS) and len(f.joints) == 14
    assert all(np.isclose(np.linalg.norm(q), 1) for q in f.q)


def test_health_and_status(run):
    run.wait_sim(HOLD + 1.0)
    h = Health.model_validate(run.health())
    assert h.state in ("running", "degraded") and len(h.isp) == 15
    assert h.calibration["state"] == "calibrated", h.calibration
    by = {x["segment"]: x for x in h.isp}
    for s, r in RATES.items():
        assert abs(by[s]["rate_hz"] - r) < 0.1 * r, (s, by[s]["rate_hz"])
        assert by[s]["corrupt"] == 0
        assert abs(by[s]["clock_drift_ppm"]) <= 150
        assert by[s]["low_latency"] is False          # asked, and refused by a pseudo-terminal
        assert by[s]["clock_drift_carried"] is False  # nothing restarted: no drift carried over
        if h.uptime_s < 25:
            assert by[s]["clock_converged"] is False       # the clock fit spans 30 s only after 30 s
    # the operator's view says which ports deliver in bursts (every pseudo-terminal here)
    r = subprocess.run([tool("isptrack"), "health", "-e", run.endpoint], capture_output=True, text=True, timeout=60)
    assert "no low-latency mode on 15 port(s)" in r.stdout, r.stdout + r.stderr
    # consumers on this machine (zenoh's shared memory on, their default) got health replies of some 11 KB,
    # which zenoh would put in a 16 MiB shared pool: the daemon keeps that transport off (zenoh.shared_memory)
    maps = open(f"/proc/{run.daemon.pid}/maps").read()
    assert ".zenoh" not in maps, [x for x in maps.splitlines() if ".zenoh" in x]
    # nor OpenSSL's libcrypto, 3.3 MB that pydantic's import of hashlib would load (no_openssl_hashing)
    assert "libcrypto" not in maps, [x for x in maps.splitlines() if "libcrypto" in x]
    # the loop stays on its grid: every slot since the first tick was either ticked or counted skipped
    # (how many ticks overran depends on the machine's load: a shared CI runner once saw 11 %, and timing
    # goals belong to bench/bench_daemon.py)
    lp = h.loop
    assert 0 <= lp["overruns"] <= lp["skipped"] and lp["overruns"] <= lp["ticks"]
    slots = (lp["ticks"] - 1 + lp["skipped"]) / LOOP_HZ
    span = (lp["ticks"] - 1) / lp["measured_hz"]
    assert abs(slots - span) < 0.1 + 0.02 * span, (slots, span, lp)
    assert h.loop["gc_frozen"] > 10000           # the start's objects are out of the collector's way
    assert 0.0 <= h.loop["steal_pct"] <= 100.0 and 0.0 <= h.loop["steal_pct_run"] <= 100.0   # Linux counts it
    body = run.health()["body"]
    assert body["root_mode"] == "contacts" and body["foot_lock"] is False and body["locked_ticks"] >= 0
    assert run.status, "no status published"
    st = Status.model_validate(msgpack.unpackb(run.status[-1]))
    assert st.subject == "s1" and len(st.isp) == 15
    assert ("SampleKind.PUT" in run.alive[0][0]) or ("PUT" in run.alive[0][0])


def test_joint_angles_match_truth_at_the_tick_instant(run):
    run.wait_sim(HOLD + 6.0)
    header, _ = read_truth(str(run.truth))
    motion = make_motion(header["motion"], hold_s=header["hold"], heading_deg=header["heading"], seed=header["seed"])
    frames = [f for f in decoded(run) if (f["t_ns"] - header["t0_ns"]) / 1e9 > HOLD + 1.5]
    frames = [f for f in frames if (f["t_ns"] - header["t0_ns"]) / 1e9 < UNPLUG[1] - 0.5][-150:]
    assert len(frames) > 100
    errs = joint_errors_deg(frames, motion, header["t0_ns"])
    # at the arrival instant instead (delay_ms later), the error would be much larger at walking speed
    assert np.median(errs) < 2.0 and np.percentile(errs, 95) < 5.0, (np.median(errs), np.percentile(errs, 95))


def test_unplugged_isp_marks_only_its_segment_invalid_then_recovers(run):
    seg, at, dur = UNPLUG
    run.wait_sim(at + dur + 3.0)
    header, _ = read_truth(str(run.truth))
    i = SEGMENTS.index(seg)
    during, after, others_bad = [], [], 0
    for f in decoded(run):
        ts = (f["t_ns"] - header["t0_ns"]) / 1e9
        if at + 0.5 < ts < at + dur - 0.2:
            during.append(f["valid"][i])
            others_bad += sum(not v for j, v in enumerate(f["valid"]) if j != i)
        if ts > at + dur + 2.0:
            after.append(f["valid"][i])
    assert during and not any(during)
    assert others_bad == 0
    assert after and all(after)
    h = run.health()
    x = [x for x in h["isp"] if x["segment"] == seg][0]
    assert x["reconnects"] >= 1


def test_calibrate_queryable_errors(run):
    run.wait_sim(HOLD + 2.0)
    r = list(run.session.get("body/s1/calibrate?procedure=juggle", timeout=5.0))
    assert r and r[0].err is not None and "procedure" in json.loads(r[0].err.payload.to_bytes())["error"]
    r = list(run.session.get("body/s1/calibrate?colour=blue", timeout=5.0))
    assert r and r[0].err is not None
    r = list(run.session.get("body/s1/calibrate", timeout=8.0))      # the subject is walking
    assert r and r[0].err is not None and "moved" in json.loads(r[0].err.payload.to_bytes())["error"]


def test_many_consumers_and_a_stalled_one(run):
    # ten consumers of everything (body/**: frames, joints, segments, status), as users subscribe, and one
    # that stops reading: every frame reaches the ten, the per-key messages do not crowd one out
    run.wait_sim(HOLD + 1.0)
    procs = [subprocess.Popen([sys.executable, str(ROOT / "tests" / "zclient.py"), run.endpoint, "--seconds", "6",
                               "--key", "body/**", "--frames"] + (["--stall"] if k == 0 else []),
                              stdout=subprocess.PIPE, text=True, cwd=ROOT)
             for k in range(11)]
    for p in procs:
        assert p.stdout.readline().strip() == "ready"
    h0 = run.health()["loop"]
    outs = [json.loads(p.communicate(timeout=60)[0].strip().splitlines()[-1]) for p in procs]
    h1 = run.health()["loop"]
    for o in outs[1:]:
        ticks = o["ticks"]
        assert len(ticks) > 4 * LOOP_HZ and o["other"] > 10 * len(ticks)    # the 29 per-key ones every 2nd tick
        # in tick order, and at most one frame of ~300 missed: eleven consumer processes, the daemon and the
        # simulator share two cores here, and one frame a run was seen dropped in a clean-clone run (the
        # per-key messages crowding frames out, which this guards against, lost 28 %)
        assert ticks == sorted(set(ticks)), "frames out of order or twice"
        assert ticks[-1] - ticks[0] + 1 - len(ticks) <= 1, f"a consumer missed frames: {o}"
    # the stalled consumer did not slow the daemon: it kept ticking (a loop held up by a consumer overruns
    # nearly every tick; eleven consumers starting on two shared cores make some ticks late)
    assert h1["ticks"] - h0["ticks"] > 5 * LOOP_HZ
    assert (h1["overruns"] - h0["overruns"]) <= 0.5 * (h1["ticks"] - h0["ticks"])


def test_per_joint_and_per_segment_keys_reach_their_subscribers(run):
    """Per-key messages are published to whoever subscribes (and skipped while nobody does), at most
    publish.perkey_hz: every 2nd tick here."""
    procs = [subprocess.Popen([sys.executable, str(ROOT / "tests" / "zclient.py"), run.endpoint, "--seconds", "3",
                               "--key", key], stdout=subprocess.PIPE, text=True, cwd=ROOT)
             for key in ("body/s1/joint/knee_r", "body/s1/segment/hand_l")]
    for p in procs:
        assert p.stdout.readline().strip() == "ready"
    for p in procs:
        ticks = json.loads(p.communicate(timeout=60)[0].strip().splitlines()[-1])["ticks"]
        assert len(ticks) > LOOP_HZ
        assert ticks[0] % 2 == 0 and ticks == list(range(ticks[0], ticks[0] + 2 * len(ticks), 2))
    assert run.health()["zenoh"]["perkey_every"] == 2


def test_io_process_killed_is_started_again_and_streams(run):
    run.wait_sim(UNPLUG[1] + UNPLUG[2] + 2.0)               # past the unplug test's window
    h = run.health()
    pid, restarts, spare = h["io"]["process"], h["io"]["restarts"], h["io"]["spare"]
    assert pid and pid != run.daemon.pid
    assert spare and spare != pid                          # imported already, waiting for its set-up
    os.kill(pid, signal.SIGKILL)
    deadline = time.monotonic() + 20
    while True:
        time.sleep(0.5)
        h = run.health()
        if h["io"]["restarts"] == restarts + 1 and h["io"]["process"] != pid and all(x["valid"] for x in h["isp"]):
            break
        assert time.monotonic() < deadline and run.daemon.poll() is None, (h["io"], run.log())
    assert h["io"]["process"] == spare                      # the spare took over; another waits
    for _ in range(20):                                     # and a new spare waits, a second or so later
        if run.health()["io"]["spare"] not in (None, pid, spare):
            break
        time.sleep(0.5)
    else:
        raise AssertionError(f"no new spare I/O process: {run.health()['io']}")
    n0 = len(run.frames)
    time.sleep(1.0)
    recent = decoded(run)[n0:]
    assert recent and all(all(f["valid"]) for f in recent[-10:])


def test_io_process_that_hangs_is_killed_and_started_again(run):
    # a child that stops answering (SIGSTOP: alive, silent) is found out within seconds, killed, and
    # replaced; meanwhile health says the reader stalled, rather than only "no samples"
    run.wait_sim(UNPLUG[1] + UNPLUG[2] + 2.0)
    h = run.health()
    pid, restarts = h["io"]["process"], h["io"]["restarts"]
    os.kill(pid, signal.SIGSTOP)
    deadline = time.monotonic() + 25
    saw_stall = False
    while True:
        time.sleep(0.5)
        h = run.health()
        saw_stall |= any("reader stalled" in r for r in h.get("reasons", []))
        if h["io"]["restarts"] == restarts + 1 and h["io"]["process"] != pid and all(x["valid"] for x in h["isp"]):
            break
        assert time.monotonic() < deadline and run.daemon.poll() is None, (h["io"], run.log())
    assert saw_stall and "hung" in h["io"]["last_error"], h["io"]
    with pytest.raises(ProcessLookupError):
        os.kill(pid, 0)
    if h["state"] == "running":
        assert h["reasons"] == []


def test_zz_sigterm_stops_cleanly_and_liveliness_goes(run):
    run.wait_sim(UNPLUG[1] + UNPLUG[2] + 3.0)
    io_pid = run.health()["io"]["process"]
    t = time.monotonic()
    run.daemon.send_signal(signal.SIGTERM)
    rc = run.daemon.wait(10)
    took = time.monotonic() - t
    assert rc == 0, run.log()
    assert took < 2.0, took
    deadline = time.monotonic() + 5
    while not any("DELETE" in k for k, _ in run.alive) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert any("DELETE" in k for k, _ in run.alive)
    assert "stopped" in run.log()
    time.sleep(0.5)
    with pytest.raises(ProcessLookupError):                 # the I/O process went with it
        os.kill(io_pid, 0)


def test_the_automatic_delay_covers_what_a_bursty_adapter_delivers(tmp_path):
    # packs behind a USB adapter whose latency timer releases bytes every 12 ms: the daemon measures each
    # ISP's arrival delays and delays its ticks to cover them (up to loop.delay_max_ms), and says so
    segs = ["lower_trunk", "upper_trunk", "head"]
    env = dict(os.environ, STATE_DIRECTORY=str(tmp_path / "state"))
    env.pop("NOTIFY_SOCKET", None)
    sim = subprocess.Popen([tool("isptrack"), "sim", "--dir", str(tmp_path / "ports"), "--motion", "walk",
                            "--segments", ",".join(segs), "--rate", "200", "--burst-ms", "12"],
                           env=env, stderr=subprocess.DEVNULL)
    ep = f"tcp/127.0.0.1:{free_port()}"
    lines = ['subject = "s1"', "[loop]", "rate_hz = 100", 'delay_ms = "auto"', "delay_max_ms = 1000",
             "[zenoh]", 'mode = "router"', f'listen = ["{ep}"]', "[calibration]", "on_start = false"]
    for s in segs:
        lines += ["[[isp]]", f'segment = "{s}"', f'port = "{tmp_path}/ports/{s}"']
    (tmp_path / "config.toml").write_text("\n".join(lines) + "\n")
    deadline = time.monotonic() + 20
    while not all((tmp_path / "ports" / s).exists() for s in segs):
        assert time.monotonic() < deadline, "simulator did not start"
        time.sleep(0.05)
    d = subprocess.Popen([tool("isptrackd"), "--config", str(tmp_path / "config.toml")], env=env,
                         stderr=open(tmp_path / "daemon.log", "wb"))
    box = {}
    try:
        h = poll_health(ep, d, lambda h: all(x["arrival_ms_p999"] for x in h["isp"]) and h["uptime_s"] > 6, box,
                        log=lambda: (tmp_path / "daemon.log").read_text()[-2000:])
        lp = h["loop"]
        arrivals = [x["arrival_ms_p999"] for x in h["isp"]]
        # a chunk's oldest sample waited up to 12 ms (without the timer: 1-4 ms, the reader's own cycle),
        # more on a busy machine (up to 100 ms seen with the tests in two workers: the cap is far above);
        # the delay covers whatever was measured
        assert lp["delay_auto"] and all(6.0 <= a <= 1000.0 for a in arrivals), arrivals
        assert max(arrivals) <= lp["delay_target_ms"] <= 1000.0 and lp["delay_ms"] >= 6.0, lp
    finally:
        if box.get("session") is not None:
            box["session"].close()
        d.send_signal(signal.SIGTERM)
        d.wait(15)
        sim.send_signal(signal.SIGTERM)
        sim.wait(10)


def test_a_stop_request_takes_no_lock(tmp_path, monkeypatch):
    # SIGTERM's handler runs in the main thread between two bytecodes, possibly while that thread holds
    # the loop's stop Event's lock on its way into a wait; a handler that set the Event then waited for
    # that lock for ever (a daemon hung on SIGTERM). Here the lock is held as the loop holds it.
    import threading

    from isptrack import config as cfgmod
    from service.daemon import Daemon
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path))
    d = Daemon(cfgmod.load(ROOT / "config.toml"), "config.toml")
    with d.stop_event._cond:
        t = threading.Thread(target=d.request_stop, args=(15,), daemon=True)
        t.start()
        t.join(2.0)
        assert not t.is_alive(), "the stop request waited for the loop's lock"
    assert d.stop_requested and d.stop_signal == 15


def test_the_tools_stop_flag_takes_no_lock():
    # isptrack view and bridge stop on SIGTERM through service.signals.StopFlag: setting it takes no
    # lock, and a wait sees it within its slice
    import threading

    from service.signals import StopFlag
    f = StopFlag(slice_s=0.02)
    with f._sleep._cond:                       # whatever a waiter holds
        t = threading.Thread(target=f.set, daemon=True)
        t.start()
        t.join(2.0)
        assert not t.is_alive()
    t0 = time.monotonic()
    assert f.wait(5.0) and f.is_set() and time.monotonic() - t0 < 1.0
    g = StopFlag(slice_s=0.02)
    assert not g.wait(0.1)                       # times out unset


def test_the_loop_and_its_lock_sharing_threads_run_under_real_time_priority(tmp_path):
    # loop.realtime_priority: the loop's thread (the main one), the I/O process's receiver and the per-key
    # publisher (the threads that take the interpreter lock every tick) under SCHED_FIFO where permitted;
    # zenoh's threads, the I/O processes and everything else at normal priority; where not permitted,
    # health says why
    ep = f"tcp/127.0.0.1:{free_port()}"
    lines = ['subject = "s1"', "[loop]", "rate_hz = 50", 'io_reader = "process"', "realtime_priority = 5",
             "[zenoh]", 'mode = "router"', f'listen = ["{ep}"]', "[calibration]", "on_start = false"]
    for s in ("upper_trunk", "head"):
        lines += ["[[isp]]", f'segment = "{s}"', f'port = "sim://{s}?motion=walk&rate=100"']
    (tmp_path / "config.toml").write_text("\n".join(lines) + "\n")
    env = dict(os.environ, STATE_DIRECTORY=str(tmp_path))
    env.pop("NOTIFY_SOCKET", None)
    d = subprocess.Popen([tool("isptrackd"), "--config", str(tmp_path / "config.toml")], env=env,
                         stderr=subprocess.DEVNULL)
    box = {}
    try:
        h = poll_health(ep, d, lambda h: h["state"] == "running" and h["io"]["spare"], box, every=0.3)
        lp = h["loop"]

        def policy(tid):
            return os.sched_getscheduler(tid) & ~os.SCHED_RESET_ON_FORK

        def comm(pid, tid=None):
            return Path(f"/proc/{pid}/task/{tid or pid}/comm").read_text().strip()

        # the threads carry their names in the kernel (top -H, ps -L): the loop, the receiver, the publisher
        names = {comm(d.pid, t) for t in os.listdir(f"/proc/{d.pid}/task")}
        assert {"isptrackd", "isptrack-io-rx", "isptrack-perkey"} <= names, names
        assert comm(h["io"]["process"]) == comm(h["io"]["spare"]) == "isptrack-io"
        if not lp["realtime"]:
            assert "not permitted" in lp["realtime_reason"], lp
            assert policy(d.pid) == os.SCHED_OTHER
            return
        assert lp["realtime_reason"] is None
        tids = [int(t) for t in os.listdir(f"/proc/{d.pid}/task")]
        fifo = [t for t in tids if policy(t) == os.SCHED_FIFO]
        assert policy(d.pid) == os.SCHED_FIFO and os.sched_getparam(d.pid).sched_priority == 5
        assert len(fifo) == 3, fifo           # the loop (the main thread), the I/O receiver, the publisher
        others = [policy(t) for t in tids if t not in fifo]
        assert len(others) >= 3 and set(others) == {os.SCHED_OTHER}, others
        for pid in (h["io"]["process"], h["io"]["spare"]):
            assert policy(pid) == os.SCHED_OTHER
    finally:
        if box.get("session") is not None:
            box["session"].close()
        d.terminate()
        assert d.wait(10) == 0


def test_steal_meter_reads_the_hypervisors_share(tmp_path):
    # /proc/stat's first line: user nice system idle iowait irq softirq steal (guest guest_nice), in ticks
    stat = tmp_path / "stat"
    stat.write_text("cpu  100 0 50 800 0 0 0 50 0 0\ncpu0 1 2 3\n")
    m = StealMeter(str(stat))
    stat.write_text("cpu  200 0 100 1500 0 0 0 200 0 0\n")           # 1000 ticks more, 150 of them stolen
    assert m.reading() == {"steal_pct": 15.0, "steal_pct_run": 15.0}
    stat.write_text("cpu  300 0 100 2400 0 0 0 200 0 0\n")           # 1000 more, none stolen
    assert m.reading() == {"steal_pct": 0.0, "steal_pct_run": 7.5}
    assert StealMeter(str(tmp_path / "none")).reading() == {"steal_pct": None, "steal_pct_run": None}


@pytest.mark.parametrize("reader", ["thread", "process"])
def test_the_packs_clock_drifts_are_kept_for_the_next_start(tmp_path, reader):
    # STATE_DIRECTORY/clocks.json: the drifts a run fitted (ClockAligner.carry_out, by segment with the pack's
    # serial) are carried by the next start, in either reader; a stale file, or another pack on the port, is
    # not; the file is written again at the stop. (A fit converges in 30 s: the first run's is planted.)
    ep = f"tcp/127.0.0.1:{free_port()}"
    lines = ['subject = "s1"', "[loop]", "rate_hz = 50", f'io_reader = "{reader}"', "[zenoh]", 'mode = "router"',
             f'listen = ["{ep}"]', "[calibration]", "on_start = false"]
    for s in ("upper_trunk", "head"):
        lines += ["[[isp]]", f'segment = "{s}"', f'port = "sim://{s}?motion=walk&rate=100"']
    (tmp_path / "config.toml").write_text("\n".join(lines) + "\n")
    env = dict(os.environ, STATE_DIRECTORY=str(tmp_path))
    env.pop("NOTIFY_SOCKET", None)

    def run(clocks: dict | None, until):
        if clocks is not None:
            (tmp_path / "clocks.json").write_text(json.dumps(clocks))
        d = subprocess.Popen([tool("isptrackd"), "--config", str(tmp_path / "config.toml")], env=env,
                             stderr=subprocess.DEVNULL)
        box = {}
        try:
            return poll_health(ep, d, until, box, every=0.3)
        finally:
            if box.get("session") is not None:
                box["session"].close()
            d.terminate()
            assert d.wait(10) == 0

    first = run(None, lambda h: all(x["serial"] for x in h["isp"]))
    serials = {x["segment"]: x["serial"] for x in first["isp"]}
    assert not (tmp_path / "clocks.json").exists()          # nothing converged: nothing kept
    planted = {"saved_wall": time.time() - 60, "packs": {
        "upper_trunk": {"serial": serials["upper_trunk"], "slope": -42e-6, "span_s": 100.0},
        "head": {"serial": "ANOTHER1", "slope": 70e-6, "span_s": 100.0}}}          # another pack on head now
    h = run(planted, lambda h: all(x["clock_converged"] or x["samples"] > 800 for x in h["isp"]))
    by = {x["segment"]: x for x in h["isp"]}
    assert by["upper_trunk"]["clock_drift_carried"] and abs(by["upper_trunk"]["clock_drift_ppm"] - 42.0) < 1e-6
    assert not by["head"]["clock_drift_carried"] and not by["head"]["clock_converged"]
    kept = json.loads((tmp_path / "clocks.json").read_text())        # written again at the stop
    assert kept["packs"]["upper_trunk"] == {"serial": serials["upper_trunk"], "slope": -42e-6, "span_s": 100.0}
    assert "head" not in kept["packs"] and time.time() - kept["saved_wall"] < 30
    stale = dict(planted, saved_wall=time.time() - 2 * 86400)
    h = run(stale, lambda h: all(x["samples"] > 300 for x in h["isp"]))
    assert not any(x["clock_drift_carried"] for x in h["isp"])
