"""The port multiplexer against real pseudo-terminals fed by another process."""

import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from isptrack.body import SEGMENTS
from isptrack.config import IspConfig
from service.ports import PortManager, SampleStore
from tests.conftest import ROOT

# timing-sensitive (real-time streams, recovery times): run in one worker after the others (Makefile)
pytestmark = pytest.mark.serial


def start_writer(tmp_path, *extra):
    p = subprocess.Popen([sys.executable, str(ROOT / "tests" / "ptywriter.py"), str(tmp_path),
                          "--names", ",".join(SEGMENTS), *extra], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                         text=True, cwd=ROOT)
    assert p.stdout.readline().strip() == "ready"
    return p


def wait_open(pm, timeout=10.0):
    t = time.monotonic() + timeout
    while time.monotonic() < t:
        if all(p.is_open for p in pm.ports):
            return
        time.sleep(0.05)
    raise AssertionError("ports did not open")


def drain_counts(pm, counts, keep=None):
    rows, n = pm.store.drain()
    for i, (s, k) in enumerate(zip(pm.store.segments, n)):
        counts[s] = counts.get(s, 0) + int(k)
        if keep is not None and s in keep and k:
            keep[s].append((time.monotonic_ns(), rows[i, :k].copy()))


def run(tmp_path, seconds, extra=(), keep=None, meanwhile=None, recorder=None):
    w = start_writer(tmp_path, "--seconds", str(seconds), *extra)
    pm = PortManager([IspConfig(segment=s, port=str(tmp_path / s)) for s in SEGMENTS])
    pm.set_recorder(recorder)
    pm.start()
    if meanwhile is not None:
        threading.Thread(target=meanwhile, args=(pm,), daemon=True).start()
    counts = {}
    lines = []
    stop = threading.Event()

    def drainer():          # the fusion loop's part: drain every 10 ms
        while not stop.wait(0.01):
            drain_counts(pm, counts, keep)
    th = threading.Thread(target=drainer)
    try:
        wait_open(pm)
        th.start()
        w.stdin.write("go\n")
        w.stdin.flush()
        for line in w.stdout:
            lines.append(line.split())
            if line.startswith("done"):
                break
        time.sleep(0.5)
    finally:
        stop.set()
        if th.is_alive():
            th.join()
        drain_counts(pm, counts, keep)
        pm.stop()
        w.wait(10)
    return pm, counts, lines


def test_fifteen_ports_at_1khz_for_10s_lose_nothing(tmp_path):
    pm, counts, lines = run(tmp_path, 10)
    n = int(lines[-1][1])
    assert n == 10000
    for p in pm.ports:
        c = p.decoder.counters
        assert (c.crc_errors, c.lost_samples, c.dropped_no_info, c.bytes_discarded) == (0, 0, 0, 0), p.url
    assert counts == {s: n for s in SEGMENTS}
    assert not pm.store.dropped.any()


def test_captures_started_and_stopped_while_samples_flow_lose_nothing(tmp_path):
    # a calibration procedure starts, reads and stops its capture from another thread than the one that
    # ingests (sensorcal): a capture stopped between ingest's check and its append must not fail the port
    seen = []

    def toggler(pm):
        t_end = time.monotonic() + 2.5
        while time.monotonic() < t_end:
            for s in SEGMENTS:
                pm.start_capture(s)
            time.sleep(0.0002)
            seen.append(sum(len(pm.captured(s)) for s in SEGMENTS))
            for s in SEGMENTS:
                pm.stop_capture(s)
            time.sleep(0.0002)
    old = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)                      # the threads interleave as finely as they can
    try:
        pm, counts, lines = run(tmp_path, 3, meanwhile=toggler)
    finally:
        sys.setswitchinterval(old)
    n = int(lines[-1][1])
    assert len(seen) > 300 and sum(seen) > 0         # captures did catch samples
    for p in pm.ports:
        assert p.reconnects == 0 and p.errors == 0, (p.url, p.last_error)
    assert counts == {s: n for s in SEGMENTS}


def test_unplug_and_replug_recovers_one_port_only(tmp_path):
    pm, counts, lines = run(tmp_path, 6, ("--rate", "500", "--unplug", "thigh_l:2:1.5"))
    replug_ns = int([x for x in lines if x[0] == "replugged"][0][1])
    for p in pm.ports:
        c = p.decoder.counters
        if p.url.endswith("thigh_l"):
            assert p.reconnects == 1 and p.errors >= 1
            d = p.devices[0]
            assert d.samples > 0
        else:
            assert p.reconnects == 0 and p.errors == 0
            assert (c.crc_errors, c.lost_samples) == (0, 0)
            assert counts[p.devices[0].segment] == 3000
    # recovered within 1 s of the replug: samples of the replugged port arrived after it
    thigh = [p for p in pm.ports if p.url.endswith("thigh_l")][0]
    assert thigh.first_rx_after_open_ns - replug_ns < 1_000_000_000
    assert counts["thigh_l"] > 3000 * 0.3


def test_a_pack_swapped_on_its_port_starts_a_new_clock_epoch(tmp_path):
    # another pack on the same port: a new INFO (serial), its clock 30 s ahead, its seq going on (no jump
    # backwards to give it away): its samples must not be mapped with the old pack's clock fit
    from isptrack import recording
    from service.recorder import Recorder
    from service.replay import ReplayFeeder
    keep = {"head": []}
    rec = Recorder(tmp_path / "rec", lambda: recording.header({}, None, {}, 0, 0), 1 << 30, 3600.0)
    rec.open()
    pm, counts, lines = run(tmp_path, 6, ("--rate", "200", "--swap", "head:3"), keep, recorder=rec)
    rec.close()
    swapped_ns = int([x for x in lines if x[0] == "swapped"][0][1])
    d = pm.device("head")
    assert d.serial == "SWAP" and d.restarts >= 1
    head = [p for p in pm.ports if p.url.endswith("/head")][0].devices[0]
    assert head.aligner.epochs == 2                  # one when the port opened, one at the swap
    # after the swap, sample instants follow the new pack's clock at the rate it samples: 5 ms apart,
    # within a few ms of their arrival (the old fit would pile them up at their receive times)
    after = np.concatenate([r for t, r in keep["head"] if t > swapped_ns + 1e9])[:, 0]
    step = np.abs(np.diff(after) - 5e6)
    # a young epoch's offset falls at once when a window's minimum is over 2 ms lower than before (its first
    # reads waited that long: a loaded machine; seen in a full run beside another test): a step or two
    assert (step < 0.5e6).mean() > 0.99 and len(step) > 300, np.sort(step)[-5:]
    # the recording says another pack answers from the swap on, and its replay maps every instant as the
    # live reader did (a swap record missing or misplaced would carry the old pack's clock over)
    with open(rec.files[0], "rb") as f:
        swaps = [r for r in recording.read(f) if r["k"] == "swap"]
    assert [(r["seg"], r["serial"]) for r in swaps] == [("head", "SWAP")]
    re = PortManager([IspConfig(segment=s, port=str(tmp_path / s)) for s in SEGMENTS])
    feeder = ReplayFeeder(rec.files[0], re, fast=True)
    feeder.feed(1 << 62)
    assert feeder.done and re.device("head").serial == "SWAP"
    rows, k = re.store.drain()
    i = re.store.segments.index("head")
    live = np.concatenate([r for t, r in keep["head"]])[:, 0]
    assert np.array_equal(rows[i, :k[i], 0], live)


@pytest.mark.parametrize("url", ["/nonexistent/isp0", "sim://no_such_segment"])
def test_a_port_that_cannot_open_is_retried_without_harm(url):
    pm = PortManager([IspConfig(segment="head", port=url), IspConfig(segment="hand_r", port="sim://hand_r?rate=200")])
    pm.start()
    try:
        time.sleep(1.5)
        bad = [p for p in pm.ports if p.url == url][0]
        assert not bad.is_open and bad.last_error
        rows, n = pm.store.drain()
        assert n[pm.store.index["hand_r"]] > 100
    finally:
        pm.stop()


def test_the_sample_store_drains_every_segment_at_once_and_drops_the_oldest_when_full():
    st = SampleStore(["head", "hand_r"], capacity=8)
    rows = lambda a, b: np.column_stack([np.arange(a, b, dtype=float), np.zeros((b - a, 9))])  # noqa: E731
    st.push(1, rows(0, 5))
    st.push(1, rows(5, 11))            # 11 rows into 8: the three oldest go
    st.push(0, rows(100, 102))
    assert len(st) == 10
    out, n = st.drain()
    assert list(n) == [2, 8] and out.shape == (2, 8, 10)
    assert list(out[1, :, 0]) == list(range(3, 11)) and list(out[0, :2, 0]) == [100, 101]
    assert list(st.dropped) == [0, 3] and list(st.total) == [2, 11]
    out, n = st.drain()
    assert len(st) == 0 and list(n) == [0, 0] and out.shape == (2, 0, 10)
    st.push(0, rows(0, 20))             # more than the capacity in one push
    out, n = st.drain()
    assert list(out[0, :, 0]) == list(range(12, 20)) and st.dropped[0] == 12


@pytest.mark.parametrize("kernel", [True, False])
def test_the_sample_store_takes_every_segment_at_once_as_one_push_each(kernel):
    # push_many (the I/O process's cycle frames, through the compiled copy where every FIFO has room) keeps
    # the same rows, totals and drops as a push per segment, overflowing FIFOs included
    rng = np.random.default_rng(4)
    a, b = SampleStore(["head", "hand_r", "foot_l"], capacity=16), SampleStore(["head", "hand_r", "foot_l"], 16)
    a._kernel = kernel and a._kernel
    for k in range(40):
        counts = rng.integers(0, 6, 3)
        if k == 20:
            counts[1] = 30                  # more than the capacity in one go
        rows = rng.normal(size=(3, int(counts.max()), 10))
        a.push_many(rows, counts)
        for i in range(3):
            b.push(i, rows[i, :counts[i]])
        if k % 7 == 6:                      # the loop drains now and then; the FIFOs fill in between
            (ra, na), (rb, nb) = a.drain(), b.drain()
            assert list(na) == list(nb)
            for i in range(3):
                np.testing.assert_array_equal(ra[i, :na[i]], rb[i, :nb[i]])
    assert list(a.total) == list(b.total) and list(a.dropped) == list(b.dropped) and a.dropped[1] > 0


@pytest.mark.parametrize("compiled", [True, False])
def test_the_sample_store_hands_its_rows_straight_to_the_trackers_queue(compiled):
    from isptrack.tracker import Tracker
    st = SampleStore(["head", "upper_trunk"], capacity=64)
    rows = lambda a, b: np.column_stack([np.arange(a, b, dtype=float), np.zeros((b - a, 9))])  # noqa: E731
    st.push(0, rows(10, 15))
    st.push(1, rows(20, 22))
    tr = Tracker(["upper_trunk", "head"], compiled=compiled)
    st.drain_into(tr.push_many)
    assert len(st) == 0 and tr.pending() == 7
    assert list(tr._pend[0, :5, 0]) == [10, 11, 12, 13, 14] and list(tr._pend[1, :2, 0]) == [20, 21]
    st.drain_into(tr.push_many)        # nothing buffered: nothing queued
    assert tr.pending() == 7


def test_an_unreachable_socket_port_does_not_starve_the_others():
    # socket:// connects with pyserial's 5 s timeout (a sim:// port here, that blocks as long: this sandbox
    # answers every TCP connect): while it tries, and retries, the other port streams
    pm = PortManager([IspConfig(segment="head", port="sim://head?unreachable_s=5"),
                      IspConfig(segment="hand_r", port="sim://hand_r?rate=200")], io_period_s=0.004)
    pm.start()
    try:
        got, t0 = 0, time.monotonic()
        gaps = []
        last = t0
        while time.monotonic() - t0 < 3.0:
            time.sleep(0.05)
            _, n = pm.store.drain()
            k = int(n[pm.store.index["hand_r"]])
            now = time.monotonic()
            if k:
                gaps.append(now - last)
                last = now
            got += k
        bad = [p for p in pm.ports if "unreachable" in p.url][0]
        assert not bad.is_open and bad.opening
        assert got > 200 * 2.0 and max(gaps) < 0.5, (got, max(gaps))
    finally:
        pm.stop()


def test_a_port_is_opened_exclusively(tmp_path):
    import os
    import tty
    m, s = os.openpty()
    tty.setraw(s)
    link = str(tmp_path / "isp0")
    os.symlink(os.ttyname(s), link)
    first = PortManager([IspConfig(segment="head", port=link)])
    second = PortManager([IspConfig(segment="head", port=link)])
    first.start()
    try:
        wait_open(first)
        second.start()
        time.sleep(1.0)
        assert not second.ports[0].is_open and "lock" in second.ports[0].last_error.lower()
        r = subprocess.run([sys.executable, "-m", "service.cli", "list", link, "--seconds", "0.5"],
                           capture_output=True, text=True, cwd=ROOT, timeout=60)
        assert "cannot open" in r.stderr and "lock" in r.stderr.lower(), r.stderr
    finally:
        second.stop()
        first.stop()
        os.close(m)
        os.close(s)


WRITER = r"""
import os, sys, time, tty
import numpy as np
from isptrack import protocol as P
paths = sys.argv[1:]
fds = []
for path in paths:
    m, s = os.openpty(); tty.setraw(s); os.set_blocking(m, False)
    os.symlink(os.ttyname(s), path); fds.append(m)
base = time.monotonic_ns() // 1000 - 1000          # the packs' clocks: host microseconds since then
print("ready", base, flush=True)
sys.stdin.readline()
info = P.encode_info(P.Info(0, "STAMP", 1, 0, 1000, *P.REFERENCE_LSB))
for m in fds:
    os.write(m, info)
k = 0
counts = np.zeros((1, 9), dtype=np.int64)
counts[0, 2] = 1000
flood = b"".join(P.encode_samples(0, np.arange(j * 50, j * 50 + 50), np.arange(j * 50, j * 50 + 50) * 100,
                                  np.repeat(counts, 50, axis=0)) for j in range(4))
t_end = time.monotonic() + 3.0
while time.monotonic() < t_end:
    for m in fds[0::2]:                            # every other port: much to decode at every wake-up
        try:
            os.write(m, flood)
        except BlockingIOError:
            pass
    for m in fds[1::2]:                            # the others: one sample each, its t_us the write instant
        t_us = time.monotonic_ns() // 1000 - base
        try:
            os.write(m, P.encode_samples(0, np.array([k]), np.array([t_us]), counts))
        except BlockingIOError:
            pass
    k += 1
    time.sleep(0.0003)
"""


def test_a_read_is_never_stamped_before_its_bytes_were_written(tmp_path):
    # the packs' clocks here are the host's (t_us = monotonic time at the write): a read's stamp (rx) must
    # not precede the newest sample in it (by more than the microseconds between a stamp and its read).
    # One stamp per wake-up did: bytes that came while another port's flood was decoded got the earlier
    # stamp (by milliseconds), and such points turn the clock fit
    from collections import deque
    names = ["flood1", "a", "flood2", "b", "flood3", "c"]
    w = subprocess.Popen([sys.executable, "-c", WRITER, *[str(tmp_path / n) for n in names]],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT)
    ready, base = w.stdout.readline().split()
    assert ready == "ready"
    base_ns = int(base) * 1000
    segs = ["head", "hand_r", "upper_trunk", "hand_l", "lower_trunk", "foot_r"]
    pm = PortManager([IspConfig(segment=s, port=str(tmp_path / n)) for s, n in zip(segs, names)],
                     io_period_s=0.002, segments=segs)
    tap = deque(maxlen=200000)
    pm.set_raw_tap(tap)
    pm.start()
    try:
        wait_open(pm)
        w.stdin.write("go\n")
        w.stdin.flush()
        w.wait(20)
        time.sleep(0.2)
    finally:
        pm.stop()
    recs = [r for r in tap if r["seg"] in ("hand_r", "hand_l", "foot_r")]
    assert len(recs) > 300          # ~1000 here; the writer's loop slows on a loaded machine (685 seen)
    # bytes written between a stamp and its read come early by that gap: microseconds, but a read
    # preempted on a busy machine can wait longer (1.2 % of reads in a CI run); one stamp per wake-up made
    # nearly every read here early
    early = [d for d in (r["rx"] - base_ns - 1000 * max(r["t_us"]) for r in recs) if d < -200_000]
    assert len(early) < 0.04 * len(recs), \
        f"{len(early)} of {len(recs)} reads stamped up to {-min(early) / 1e3:.0f} us early"


def test_the_io_thread_reads_nothing_while_the_loop_runs_a_tick():
    # the reading thread shares the interpreter lock with the loop: while a tick runs it must not decode
    # (each call the tick makes into zenoh or a kernel would let it take the lock, and the tick waited
    # for it), and it reads what came meanwhile once the tick is over
    pm = PortManager([IspConfig(segment="head", port="sim://head?motion=walk&rate=1000")], segments=["head"])
    pm.start()
    try:
        deadline = time.monotonic() + 10
        while len(pm.store) == 0:
            assert time.monotonic() < deadline, "no samples"
            time.sleep(0.02)
        pm.tick_begins()
        time.sleep(0.03)                   # a read already under way ends
        pm.store.drain()
        time.sleep(0.15)
        during = len(pm.store)
        pm.tick_ends()
        deadline = time.monotonic() + 5
        while len(pm.store) == 0 and time.monotonic() < deadline:
            time.sleep(0.01)
        after = len(pm.store)
    finally:
        pm.stop()
    assert during == 0 and after >= 100           # 150 ms of 1 kHz samples, read at once after the tick


def test_low_latency_is_asked_of_serial_drivers_and_health_says_what_they_answered(tmp_path):
    # a real pseudo-terminal has no ASYNC_LOW_LATENCY (the ioctl is refused): False, and it streams all the
    # same; a port configured not to ask: None; a sim:// port has no such setting: None
    w = start_writer(tmp_path, "--seconds", "2")
    pm = PortManager([IspConfig(segment="head", port=str(tmp_path / "head")),
                      IspConfig(segment="hand_r", port=str(tmp_path / "hand_r"), low_latency=False),
                      IspConfig(segment="foot_l", port="sim://foot_l?rate=100")])
    pm.start()
    try:
        wait_open(pm)
        w.stdin.write("go\n")
        w.stdin.flush()
        t = time.monotonic() + 10
        while time.monotonic() < t and not all(s.samples for s in pm.status()):
            time.sleep(0.05)
        got = {s.segment: (s.low_latency, s.samples) for s in pm.status()}
    finally:
        pm.stop()
        w.kill()
        w.wait(10)
    assert got["head"][0] is False and got["hand_r"][0] is None and got["foot_l"][0] is None
    assert all(n > 0 for _, n in got.values())


def _reads_of_a_day_at_the_port(rng):
    """(bytes, receive ns) of 40 s of reads of a 1 kHz pack every 8 ms: its INFO once a second, a frame
    split across reads, garbage, a seq gap, duplicates, a bit flip, another device's samples, a power cycle
    (seq and t_us back) and 16 ms bursts for a while."""
    from isptrack import protocol as P
    info = P.encode_info(P.Info(0, "ISP0", 1, 0, 1000, *P.REFERENCE_LSB))
    out, pending = [], bytearray(info)
    seq, t_us, base = 0, 123_456_789, 0
    for k in range(5000):
        n = 8
        s = np.arange(seq, seq + n)
        counts = rng.integers(-3000, 3000, (n, 9))
        f = bytearray(P.encode_samples(0, s & 0xFFFF, (t_us + (s - base) * 1000) & 0xFFFFFFFF, counts))
        seq += n
        if k % 125 == 7:
            f += info
        if k == 900:
            seq += 5                                  # a gap
        if k == 1300:
            f += f[-31:]                              # a duplicate of the last sample
        if k == 1700:
            f[40] ^= 0x08                             # a bit flip: a CRC error
        if k == 2100:
            f = bytearray(b"\x00\xa5\x13") + f        # garbage
        if k == 2500:
            f += P.encode_sample(7, 1, 1, (0, 0, 1), (0, 0, 0), (1, 1, 1))    # a device nobody configured
        if k == 3000:                                 # a power cycle: seq and t_us start over
            seq, t_us, base = 0, 5_000, 0
            s2 = np.arange(0, 8)
            f = bytearray(P.encode_samples(0, s2, t_us + s2 * 1000, counts))
            seq = 8
        pending += f
        cut = len(pending) if k % 3 else len(pending) - 17      # a frame split across reads
        burst = 16 if 3500 <= k < 4000 else 8
        rx = 1_000_000_000 + k * 8_000_000 + int(rng.integers(200_000, 900_000)) + (k % 2) * burst * 100_000
        out.append((bytes(pending[:cut]), rx))
        del pending[:cut]
    return out


@pytest.mark.parametrize("calibrated", [False, True])
def test_the_compiled_read_makes_exactly_the_rows_of_the_three_steps(calibrated, tmp_path, monkeypatch):
    """kernels.read_rows (the usual read in one call) against the reading path it stands for (decode,
    clock, rows: BinaryDecoder.feed, ClockAligner.update, rows.make), through PortManager._read on a real
    pipe: the same rows bit for bit, the same counters, clock state and arrival delays."""
    from isptrack import kernels
    if not kernels.ENABLED:
        pytest.skip(f"no compiled kernels: {kernels.REASON}")
    from isptrack import calib
    from service.ioproc import _CycleStore
    kernel, taken = kernels.read_rows, []

    def counted(*a):       # which reads the one call took whole (rows made, or fed with windows to close)
        p = kernel(*a)
        taken.append(int(a[13][5]))
        return p
    monkeypatch.setattr(kernels, "read_rows", counted)
    stores, managers = [], []
    for fast in (True, False):
        pm = PortManager([IspConfig(segment="head", port=f"/dev/null-{fast}", baud=921600)], segments=["head"])
        if calibrated:       # a sensor calibration applied to the rows (the calstore has it: cal_key set)
            from service.sensorcal import Store
            pm.calstore = Store(tmp_path / f"cal{fast}")
            pm.calstore.save("ISP0", calib.SensorCalibration("ISP0", gyr_bias=np.array([0.01, -0.02, 0.03])))
        p = pm.ports[0]
        if not fast:
            p.one = None                       # the three steps
        pm.store = _CycleStore(["head"])
        r, w = os.pipe()
        os.set_blocking(r, False)
        p.fd = r
        managers.append((pm, p, w))
        stores.append(pm.store)
    rng = np.random.default_rng(5)
    for data, rx in _reads_of_a_day_at_the_port(rng):
        for pm, p, w in managers:
            os.write(w, data)
            pm._read(p, rx)
    rows = [np.concatenate(s.rows[0]) for s in stores]
    assert len(rows[0]) > 39_000
    np.testing.assert_array_equal(rows[0], rows[1])
    (pa, a, _), (pb, b, _) = managers
    assert a.decoder.counters == b.decoder.counters
    c = a.decoder.counters
    assert len(taken) > 4900 and taken.count(1) > 4700 and taken.count(2) > 70 and 5 < taken.count(0) < 200, \
        (len(taken), taken.count(0), taken.count(1), taken.count(2))
    assert c.seq_gaps >= 1 and c.duplicates >= 1 and c.crc_errors >= 1 and c.restarts >= 1 and c.infos >= 40
    da, db = a.devices[0], b.devices[0]
    assert da.samples == db.samples
    np.testing.assert_array_equal(da.aligner._st, db.aligner._st)
    assert da.aligner.drift_ppm == db.aligner.drift_ppm and da.aligner.epochs == db.aligner.epochs == 1
    np.testing.assert_array_equal(da.aligner._arrival, db.aligner._arrival)
    assert a.unknown_device == b.unknown_device and c.dropped_no_info == 1      # no INFO of device 7
    if calibrated:
        assert da.cal is not None
    for _, p, w in managers:
        os.close(w)
        os.close(p.fd)
