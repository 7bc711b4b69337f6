"""The I/O process's restart policy, with real child processes: a child that dies before it streams (a
crash loop) is restarted ever more slowly; the spare is what takes over."""

import logging
import re
import time

import pytest

from isptrack.config import IspConfig
from service.ioproc import IoProcess

# timing-sensitive (real-time streams, recovery times): run in one worker after the others (Makefile)
pytestmark = pytest.mark.serial


def test_a_child_that_crashes_at_once_is_restarted_ever_more_slowly(caplog):
    caplog.set_level(logging.ERROR, logger="isptrack.ioproc")
    io = IoProcess([IspConfig(segment="head", port="sim://head")], ["head"], 0.004, spare=False)
    io._setup["isps"] = [{"segment": "head", "no_such_key": 1}]   # every child dies reading its set-up
    io.start()
    try:
        time.sleep(3.0)
        n = io.restarts
    finally:
        io.stop()
    waits = [float(w) for w in re.findall(r"starting it again in ([0-9.]+) s", caplog.text)]
    assert waits[:3] == [0.2, 0.4, 0.8][:len(waits)] and len(waits) >= 2, caplog.text
    assert 2 <= n <= 4, n          # at once every time, ~6 starts of ~0.5 s would fit in 3 s
    assert "status 1" in io.last_error and not io._streamed


def test_the_io_process_reads_the_ports_without_the_configurations_models():
    # the child (and its spare) imports no pydantic, body model or fusion registry: 50 -> 34 MB; what the
    # daemon sends it are IspConfig's fields, every one of them
    import dataclasses
    import subprocess
    import sys

    from service.ioproc import IspSpec
    spec = {f.name: f.default for f in dataclasses.fields(IspSpec)}
    model = {n: (None if f.is_required() else f.default) for n, f in IspConfig.model_fields.items()}
    assert spec.keys() == model.keys()
    assert {k: v for k, v in spec.items() if v is not dataclasses.MISSING} == \
        {k: v for k, v in model.items() if spec[k] is not dataclasses.MISSING}
    IspSpec(**IspConfig(segment="head", port="sim://head").model_dump())
    out = subprocess.run([sys.executable, "-c", "import sys, service.ioproc; "
                          "print(sorted(m for m in ('pydantic', 'isptrack.config', 'isptrack.body', 'isptrack.fusion') "
                          "if m in sys.modules))"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out


def test_a_swapped_pack_is_noted_in_the_recording_and_not_on_the_raw_tap(tmp_path):
    # the child writes its raw records through the parent: the swap record (another pack answers for the
    # device, replay must carry no drift over to it) goes to the recording, the raw tap's consumers get
    # sample records only
    import collections
    import subprocess
    import sys

    from isptrack import recording
    from isptrack.body import SEGMENTS
    from service.recorder import Recorder
    from tests.conftest import ROOT
    w = subprocess.Popen([sys.executable, str(ROOT / "tests" / "ptywriter.py"), str(tmp_path), "--names",
                          ",".join(SEGMENTS), "--rate", "200", "--seconds", "5", "--swap", "head:2"],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    assert w.stdout.readline().strip() == "ready"
    io = IoProcess([IspConfig(segment=s, port=str(tmp_path / s)) for s in SEGMENTS], list(SEGMENTS), 0.004,
                   spare=False)
    rec = Recorder(tmp_path / "rec", lambda: recording.header({}, None, {}, 0, 0), 1 << 30, 3600.0)
    rec.open()
    tap = collections.deque(maxlen=100_000)
    io.set_recorder(rec)
    io.set_raw_tap(tap)
    io.start()
    try:
        t = time.monotonic() + 20
        while not all(d.open for d in io.status()) and time.monotonic() < t:
            time.sleep(0.05)
        w.stdin.write("go\n")
        w.stdin.flush()
        for line in w.stdout:
            if line.startswith("done"):
                break
        time.sleep(0.5)
    finally:
        io.stop()
        rec.close()
        w.wait(10)
    with open(rec.files[0], "rb") as f:
        kinds = collections.Counter((r["k"], r.get("serial")) for r in recording.read(f))
    assert kinds[("swap", "SWAP")] == 1 and kinds[("s", None)] > 15 * 10
    assert len(tap) > 15 * 10 and {r["k"] for r in tap} == {"s"}


def _wait(io, cond, timeout=20.0):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        st = io.status()
        if st and cond(st[0]):
            return st[0]
        time.sleep(0.1)
    raise AssertionError(f"not within {timeout} s: {io.status()}")


@pytest.mark.parametrize("same_pack", [True, False])
def test_a_restarted_io_process_carries_the_packs_clock_drifts(same_pack):
    # a child started again (a crash, a kill -9) gets what the one before had fitted: each pack's drift and
    # serial (ClockAligner.carry_out, in the child's state), so its instants are right from the first second
    # instead of after 30 s; a pack with another serial on the port carries nothing. The first child's carry
    # is planted in the daemon's last state (a converged fit takes 30 s), the restart is a real kill -9.
    import dataclasses
    import os
    import signal
    io = IoProcess([IspConfig(segment="head", port="sim://head?rate=200")], ["head"], 0.004, spare=False)
    io.start()
    try:
        serial = _wait(io, lambda s: s.serial is not None).serial
    finally:
        io.stop()
    io = IoProcess([IspConfig(segment="head", port="sim://head?rate=200")], ["head"], 0.004, spare=False)
    io._status = [dataclasses.replace(io._status[0], serial=serial if same_pack else "ANOTHER1",
                                      clock_carry=(-60e-6, 120.0))]
    io.start()
    try:
        if not same_pack:     # another pack: its own fit from zero drift, not converged before 30 s
            s = _wait(io, lambda s: s.samples > 1000)
            assert s.serial == serial and not s.clock_carried and not s.clock_converged and s.clock_carry is None, s
            return
        s = _wait(io, lambda s: s.samples > 1000 and s.clock_converged)
        assert s.clock_carried and abs(s.clock_drift_ppm - 60.0) < 1e-9 and s.clock_carry == (-60e-6, 120.0)
        pid = io.pid
        os.kill(pid, signal.SIGKILL)                     # a crash: the next child carries the same
        s = _wait(io, lambda s: io.pid != pid and s.samples > 0 and s.clock_converged)
        assert io.restarts == 1 and s.clock_carried and abs(s.clock_drift_ppm - 60.0) < 1e-9
    finally:
        io.stop()
