import subprocess
import textwrap

import pytest

from isptrack import config
from tests.conftest import ROOT, tool

BASE = textwrap.dedent("""
    subject = "s1"
    [loop]
    rate_hz = 100
    [[isp]]
    segment = "upper_trunk"
    port = "/dev/isp/upper_trunk"
""")


def problems(text):
    with pytest.raises(config.ConfigError) as e:
        config.loads(text)
    return dict(e.value.problems)


def test_default_config_is_valid_and_embedded():
    cfg = config.load(ROOT / "config.toml")
    assert len(cfg.isp) == 15 and cfg.loop.rate_hz >= 20
    assert all(i.port.startswith("sim://") for i in cfg.isp)
    assert (ROOT / "config.toml").read_text() == config.default_path().read_text()


def test_minimal_config_gets_defaults():
    cfg = config.loads(BASE)
    assert cfg.isp[0].baud == 115200 and cfg.isp[0].protocol == "binary" and cfg.isp[0].device == 0
    assert cfg.zenoh.mode == "router"


def test_io_cycle_stays_below_the_loop_delay():
    assert config.loads(BASE).loop.io_period_s == pytest.approx(0.008)        # defaults: 8 ms, delay auto
    assert config.loads(BASE).loop.delay_ms == "auto"
    cfg = config.loads(BASE.replace("rate_hz = 100", "rate_hz = 100\ndelay_ms = 10"))
    assert cfg.loop.delay_ms == 10.0 and cfg.loop.io_period_s == pytest.approx(0.008)
    for bad in ('"soon"', "-3", "5000"):
        p = problems(BASE.replace("rate_hz = 100", f"rate_hz = 100\ndelay_ms = {bad}"))
        assert list(p) == ["loop.delay_ms"], p
    cfg = config.loads(BASE.replace("rate_hz = 100", "rate_hz = 100\ndelay_ms = 2"))
    assert cfg.loop.io_period_s == pytest.approx(0.0016)                      # a short delay shortens it
    cfg = config.loads(BASE.replace("rate_hz = 100", "rate_hz = 100\nio_period_ms = 3"))
    assert cfg.loop.io_period_s == pytest.approx(0.003)


def test_unknown_key_is_named():
    p = problems(BASE + "\n[[isp]]\nsegment='head'\nport='x'\nbaudrate=9600\n")
    assert p == {"isp[1].baudrate": "unknown key"}


def test_wrong_type_is_named():
    p = problems(BASE.replace("rate_hz = 100", 'rate_hz = "fast"'))
    assert list(p) == ["loop.rate_hz"]


def test_rate_below_20_hz():
    p = problems(BASE.replace("rate_hz = 100", "rate_hz = 10"))
    assert "loop.rate_hz" in p and "20" in p["loop.rate_hz"]


def test_duplicate_segment_and_device():
    text = BASE + "\n[[isp]]\nsegment='upper_trunk'\nport='/dev/isp/upper_trunk'\n"
    p = problems(text)
    assert "isp[1].segment" in p and "isp[0]" in p["isp[1].segment"]
    assert "isp[1].device" in p


def test_unknown_segment():
    p = problems(BASE.replace('"upper_trunk"', '"tail"', 1))
    assert "isp[0].segment" in p and "tail" in p["isp[0].segment"]


def test_bad_toml():
    p = problems("subject = ")
    assert "" in p and "TOML" in p[""]


def test_check_config_cli(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text(BASE)
    r = subprocess.run([tool("isptrackd"), "--check-config", str(good)], capture_output=True, text=True)
    assert r.returncode == 0 and '"subject": "s1"' in r.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text(BASE.replace("rate_hz = 100", "rate_hz = 5"))
    r = subprocess.run([tool("isptrackd"), "--check-config", str(bad)], capture_output=True, text=True)
    assert r.returncode == 78 and "loop.rate_hz" in r.stderr


def test_daemon_exits_78_on_bad_config(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text(BASE + "\nbogus = 1\n")
    r = subprocess.run([tool("isptrackd"), "--config", str(bad)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 78 and "bogus" in r.stderr
    r = subprocess.run([tool("isptrackd"), "--config", str(tmp_path / "missing.toml")], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 78 and "cannot read" in r.stderr


def test_the_reader_runs_in_a_process_above_150_hz_unless_told():
    from isptrack.config import LoopConfig
    assert [LoopConfig(rate_hz=r).io_in_process for r in (100, 150, 151, 240, 1000)] == [False, False, True, True,
                                                                                         True]
    assert LoopConfig(rate_hz=100, io_reader="process").io_in_process
    assert not LoopConfig(rate_hz=1000, io_reader="thread").io_in_process


def test_plain_network_listening_needs_the_opt_in():
    p = problems(BASE + '\n[zenoh]\nlisten = ["tcp/0.0.0.0:7447"]\n')
    assert "zenoh.listen" in p and "allow_plain_network" in p["zenoh.listen"]
    p = problems(BASE + '\n[zenoh]\nlisten = ["tcp/127.0.0.1:7447", "udp/[::]:7447"]\n')
    assert "udp/[::]:7447" in p["zenoh.listen"] and "127.0.0.1" not in p["zenoh.listen"]
    for ok in ('listen = ["tcp/0.0.0.0:7447"]\nallow_plain_network = true',
               'listen = ["tls/0.0.0.0:7447", "tcp/[::1]:7447", "tcp/localhost:7448"]', "listen = []"):
        config.loads(BASE + f"\n[zenoh]\n{ok}\n")


def test_the_daemon_refuses_a_zenoh_file_that_listens_on_the_plain_network(tmp_path):
    z = tmp_path / "z.json5"
    z.write_text('{ listen: { endpoints: ["tcp/0.0.0.0:17447"] } }')
    cfg = tmp_path / "c.toml"
    cfg.write_text(BASE + f'\n[zenoh]\nlisten = []\nconfig_file = "{z}"\n')
    r = subprocess.run([tool("isptrackd"), "--config", str(cfg)], capture_output=True, text=True, timeout=60,
                       env={**__import__("os").environ, "STATE_DIRECTORY": str(tmp_path)})
    assert r.returncode == 78 and "zenoh.config_file" in r.stderr and "tcp/0.0.0.0:17447" in r.stderr


def test_an_empty_listen_list_listens_nowhere():
    """listen = [] is as written: no endpoint at all (zenoh's own default would be every interface on
    plain TCP); a config_file's endpoints win where it gives some."""
    import json

    from service.zsession import listen_endpoints, make_config
    assert listen_endpoints(make_config("router", [], listen_exact=True)) == []
    assert listen_endpoints(make_config("router", ["tcp/127.0.0.1:1"], listen_exact=True)) == ["tcp/127.0.0.1:1"]
    import tempfile
    with tempfile.NamedTemporaryFile("w", suffix=".json5", delete=False) as f:
        f.write(json.dumps({"listen": {"endpoints": ["tls/127.0.0.1:9"]}}))
    assert listen_endpoints(make_config("router", [], config_file=f.name, listen_exact=True)) == ["tls/127.0.0.1:9"]
    assert listen_endpoints(make_config("router", ["tcp/127.0.0.1:1"], config_file=f.name,
                                        listen_exact=True)) == ["tls/127.0.0.1:9"]


def test_a_daemon_told_listen_nowhere_has_no_listening_socket(tmp_path):
    """A real daemon with listen = []: none of its sockets listens (/proc), where zenoh's own default
    would listen on every interface."""
    import os
    import time
    cfg = tmp_path / "c.toml"
    cfg.write_text(BASE.replace('port = "/dev/isp/upper_trunk"', 'port = "sim://upper_trunk"')
                   + '\n[zenoh]\nlisten = []\n')
    health = tmp_path / "health.json"
    d = subprocess.Popen([tool("isptrackd"), "--config", str(cfg)], stderr=subprocess.DEVNULL,
                         env={**os.environ, "STATE_DIRECTORY": str(tmp_path), "ISPTRACK_HEALTH_FILE": str(health)})
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and d.poll() is None and not health.exists():
            time.sleep(0.2)             # written once its loop runs, with its zenoh session open
        links = []
        for f in os.listdir(f"/proc/{d.pid}/fd"):
            try:
                links.append(os.readlink(f"/proc/{d.pid}/fd/{f}"))
            except OSError:
                pass
        inodes = {x[8:-1] for x in links if x.startswith("socket:[")}
        assert d.poll() is None, "the daemon exited"
        listening = set()
        for table in ("tcp", "tcp6", "udp", "udp6"):
            with open(f"/proc/{d.pid}/net/{table}") as f:
                for line in f.readlines()[1:]:
                    col = line.split()
                    if (table.startswith("tcp") and col[3] == "0A") or table.startswith("udp"):
                        listening.add(col[9])
        assert not (listening & inodes), "the daemon listens on a socket"
    finally:
        d.terminate()
        d.wait(20)
