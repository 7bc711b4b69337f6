"""The port multiplexer against real pseudo-terminals fed by another process."""

import subprocess
import sys
import threading
import time

import pytest

from isptrack.body import SEGMENTS
from isptrack.config import IspConfig
from service.ports import PortManager
from tests.conftest import ROOT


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


def drain_counts(pm, counts):
    for s, b in pm.buffers.items():
        rows = b.drain()
        counts[s] = counts.get(s, 0) + len(rows)


def run(tmp_path, seconds, extra=()):
    w = start_writer(tmp_path, "--seconds", str(seconds), *extra)
    pm = PortManager([IspConfig(segment=s, port=str(tmp_path / s)) for s in SEGMENTS])
    pm.start()
    counts = {}
    lines = []
    stop = threading.Event()

    def drainer():          # the fusion loop's part: drain every 10 ms
        while not stop.wait(0.01):
            drain_counts(pm, counts)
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
        drain_counts(pm, counts)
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
    assert all(b.dropped == 0 for b in pm.buffers.values())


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


@pytest.mark.parametrize("url", ["/nonexistent/isp0", "sim://no_such_segment"])
def test_a_port_that_cannot_open_is_retried_without_harm(url):
    pm = PortManager([IspConfig(segment="head", port=url), IspConfig(segment="hand_r", port="sim://hand_r?rate=200")])
    pm.start()
    try:
        time.sleep(1.5)
        bad = [p for p in pm.ports if p.url == url][0]
        assert not bad.is_open and bad.last_error
        assert len(pm.buffers["hand_r"].drain()) > 100
    finally:
        pm.stop()
