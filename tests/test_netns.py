"""Across hosts: the daemon and a consumer in two network namespaces joined by a veth pair (the project's
own test hosts, made by this test; addresses from 198.18.0.0/15, the range set aside for such tests)."""

import json
import os
import shutil
import subprocess
import time

import pytest

from tests.conftest import tool

NS_A = f"isptrack-a-{os.getpid()}"
NS_B = f"isptrack-b-{os.getpid()}"
ADDR_A, ADDR_B = "198.18.0.1", "198.18.0.2"


def sh(*cmd):
    return subprocess.run(cmd, capture_output=True, text=True)


@pytest.fixture
def two_hosts():
    if os.geteuid() != 0 or shutil.which("ip") is None:
        pytest.skip("needs root and iproute2 to make network namespaces")
    if sh("ip", "netns", "add", NS_A).returncode != 0:
        pytest.skip("network namespaces are not available here")
    try:
        for cmd in (("ip", "netns", "add", NS_B),
                    ("ip", "link", "add", f"va{os.getpid() % 10000}", "type", "veth", "peer", "name",
                     f"vb{os.getpid() % 10000}"),
                    ("ip", "link", "set", f"va{os.getpid() % 10000}", "netns", NS_A),
                    ("ip", "link", "set", f"vb{os.getpid() % 10000}", "netns", NS_B),
                    ("ip", "-n", NS_A, "addr", "add", f"{ADDR_A}/30", "dev", f"va{os.getpid() % 10000}"),
                    ("ip", "-n", NS_B, "addr", "add", f"{ADDR_B}/30", "dev", f"vb{os.getpid() % 10000}"),
                    ("ip", "-n", NS_A, "link", "set", f"va{os.getpid() % 10000}", "up"),
                    ("ip", "-n", NS_B, "link", "set", f"vb{os.getpid() % 10000}", "up"),
                    ("ip", "-n", NS_A, "link", "set", "lo", "up"),
                    ("ip", "-n", NS_B, "link", "set", "lo", "up")):
            r = sh(*cmd)
            if r.returncode != 0:
                pytest.skip(f"cannot set up the namespaces: {' '.join(cmd)}: {r.stderr.strip()}")
        yield
    finally:
        sh("ip", "netns", "del", NS_A)
        sh("ip", "netns", "del", NS_B)


def test_consumer_on_another_host_receives_frames_and_health(two_hosts, tmp_path):
    cfg = tmp_path / "config.toml"
    lines = ['subject = "s1"', "[loop]", "rate_hz = 50", "[zenoh]", 'mode = "router"',
             f'listen = ["tcp/{ADDR_A}:7447"]', "allow_plain_network = true", "[calibration]", "on_start = false"]
    for s in ("lower_trunk", "thigh_r", "shank_r"):
        lines += ["[[isp]]", f'segment = "{s}"', f'port = "sim://{s}?motion=walk&rate=100"']
    cfg.write_text("\n".join(lines) + "\n")
    d = subprocess.Popen(["ip", "netns", "exec", NS_A, tool("isptrackd"), "--config", str(cfg)],
                         env=dict(os.environ, STATE_DIRECTORY=str(tmp_path)), stderr=open(tmp_path / "d.log", "wb"))
    try:
        deadline = time.monotonic() + 40
        lines = []
        while time.monotonic() < deadline and len(lines) < 5:
            r = subprocess.run(["ip", "netns", "exec", NS_B, tool("isptrack"), "echo", "body/s1/frame", "--count",
                                "5", "--duration", "5", "-e", f"tcp/{ADDR_A}:7447"],
                               capture_output=True, text=True, timeout=60)
            lines = [json.loads(x) for x in r.stdout.splitlines()]
        assert len(lines) == 5, (r.stderr, (tmp_path / "d.log").read_text()[-2000:])
        ticks = [x["payload"]["tick"] for x in lines]
        assert ticks == list(range(ticks[0], ticks[0] + 5))
        assert lines[0]["payload"]["segments"] == ["lower_trunk", "thigh_r", "shank_r"]
        r = subprocess.run(["ip", "netns", "exec", NS_B, tool("isptrack"), "health", "--json", "-e",
                            f"tcp/{ADDR_A}:7447"], capture_output=True, text=True, timeout=60)
        assert json.loads(r.stdout)["subject"] == "s1"
        # the daemon is not reachable on the consumer host's own loopback: the traffic crossed the veth
        r = subprocess.run(["ip", "netns", "exec", NS_B, tool("isptrack"), "health", "-e", "tcp/127.0.0.1:7447"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 69
    finally:
        d.terminate()
        assert d.wait(10) == 0
