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
