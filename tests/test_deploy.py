"""Deployment: the systemd unit, the udev rule, install.sh into a scratch root, the container's scripts,
and remote access over mutual TLS with access control (real daemon and consumer processes)."""

import json
import os
import re
import shutil
import socket
import subprocess
import time
from pathlib import Path

import pytest

from tests.conftest import BIN, ROOT, tool

UNIT = ROOT / "deploy" / "isptrackd.service"


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def unit(tmp_path):
    p = tmp_path / "isptrackd.service"
    p.write_text(UNIT.read_text().replace("/opt/isptrack/venv/bin/isptrackd", str(BIN / "isptrackd")))
    return p


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed "
                    "(.ci/run installs Debian's systemd package)")
def test_unit_verifies_and_is_well_sandboxed(unit):
    r = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert "isptrackd.service" not in r.stderr, r.stderr      # no warnings about our unit
    r = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(unit)], capture_output=True, text=True)
    m = re.search(r"Overall exposure level for isptrackd.service: ([0-9.]+)", r.stdout)
    assert m, r.stdout[-2000:] + r.stderr
    assert float(m.group(1)) <= 3.0
    text = UNIT.read_text()
    for key in ("Type=notify", "WatchdogSec=", "Restart=on-failure", "SupplementaryGroups=dialout",
                "StateDirectory=isptrack", "ProtectSystem=strict", "DevicePolicy=closed", "NoNewPrivileges=yes"):
        assert key in text


def test_udev_rule_names_isps_by_serial():
    rules = [x for x in (ROOT / "deploy" / "99-isptrack.rules").read_text().splitlines()
             if x.strip() and not x.startswith("#")]
    assert rules
    known = {"SUBSYSTEM", "ENV", "ATTRS", "ATTR", "DRIVERS", "SYMLINK", "GROUP", "MODE"}
    for line in rules:
        for part in (p.strip() for p in line.split(",")):
            key = re.match(r"([A-Z]+)(\{[^}]+\})?\s*(==|!=|\+=|=)", part)
            assert key and key.group(1) in known, part
    assert any('SYMLINK+="isp/$env{ID_SERIAL_SHORT}"' in r for r in rules)


def test_install_into_a_scratch_root_is_idempotent(tmp_path):
    root = tmp_path / "root"
    # KERNELS=0: the kernels' build (half a minute) is make's and is tested through it (tests/test_kernels.py)
    env = dict(os.environ, DESTDIR=str(root), PIP_DISABLE_PIP_VERSION_CHECK="1", KERNELS="0")
    r = subprocess.run(["bash", str(ROOT / "deploy" / "install.sh")], env=env, capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr
    cfg = root / "etc" / "isptrack" / "config.toml"
    assert cfg.exists() and (root / "etc/systemd/system/isptrackd.service").exists()
    assert (root / "etc/udev/rules.d/99-isptrack.rules").exists()
    daemon = root / "opt/isptrack/venv/bin/isptrackd"
    r = subprocess.run([str(daemon), "--check-config", str(cfg)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    cfg.write_text(cfg.read_text() + "\n# edited by the operator\n")
    r = subprocess.run(["bash", str(ROOT / "deploy" / "install.sh")], env=env, capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0 and "kept existing" in r.stdout
    assert cfg.read_text().endswith("# edited by the operator\n")
    # the container's HEALTHCHECK script, installed with it, fails when no daemon answers
    hc = root / "opt/isptrack/deploy/healthcheck.sh"
    r = subprocess.run([str(hc)], env=dict(os.environ, ISPTRACK_HEALTH_ENDPOINT=f"tcp/127.0.0.1:{free_port()}"),
                       capture_output=True, timeout=60)
    assert r.returncode != 0
    # the TLS variant of the configuration, for consumers on other machines
    tls = cfg.parent / "config-tls.toml"
    r = subprocess.run([str(daemon), "--check-config", str(tls)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    z = json.loads(r.stdout)["zenoh"]
    assert z["listen"] == [] and z["config_file"] == "/etc/isptrack/zenoh/daemon.json5"
    # the Dockerfile runs install.sh and that HEALTHCHECK script, nothing else; in two stages (the image
    # has neither the sources nor the build's files), listening on loopback unless given the TLS config
    df = (ROOT / "Dockerfile").read_text()
    assert "deploy/install.sh" in df and "healthcheck.sh" in df and "EXPOSE 7447" in df and "USER isptrack" in df
    assert df.count("FROM ") == 2 and "COPY --from=build" in df and "LISTEN=tcp/0.0.0.0" not in df
    assert "config-tls.toml" in df and "ISPTRACK_HEALTH_FILE" in df
    ignored = (ROOT / ".dockerignore").read_text().split()
    assert ".git" in ignored and ".venv" in ignored


def start_daemon(tmp, zenoh_lines, isps=("upper_trunk", "head")):
    cfg = tmp / "config.toml"
    lines = ['subject = "s1"', "[loop]", "rate_hz = 50", "[zenoh]", *zenoh_lines, "[calibration]", "on_start = false"]
    for s in isps:
        lines += ["[[isp]]", f'segment = "{s}"', f'port = "sim://{s}?motion=wave&rate=100"']
    cfg.write_text("\n".join(lines) + "\n")
    env = dict(os.environ, STATE_DIRECTORY=str(tmp))
    return subprocess.Popen([tool("isptrackd"), "--config", str(cfg)], env=env, stderr=open(tmp / "d.log", "wb"))


def test_healthcheck_script_against_a_running_daemon(tmp_path):
    port = free_port()
    d = start_daemon(tmp_path, ['mode = "router"', f'listen = ["tcp/127.0.0.1:{port}"]'])
    try:
        hc = ROOT / "deploy/docker/healthcheck.sh"
        env = dict(os.environ, ISPTRACK_HEALTH_ENDPOINT=f"tcp/127.0.0.1:{port}", ISPTRACK_BIN=tool("isptrack"))
        deadline = time.monotonic() + 30
        while True:
            r = subprocess.run(["sh", str(hc)], env=env, capture_output=True, timeout=60)
            if r.returncode == 0 or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert r.returncode == 0
    finally:
        d.terminate()
        assert d.wait(10) == 0


def test_healthcheck_from_the_health_file_passes_degraded_and_fails_when_stale(tmp_path):
    # the image's way (any network configuration): one ISP missing makes the daemon degraded, which is
    # healthy for Docker; a daemon gone leaves a stale file, which is not
    port = free_port()
    hf = tmp_path / "health.json"
    cfg = tmp_path / "config.toml"
    lines = ['subject = "s1"', "[loop]", "rate_hz = 50", "[zenoh]", 'mode = "router"',
             f'listen = ["tcp/127.0.0.1:{port}"]', "[calibration]", "on_start = false",
             "[[isp]]", 'segment = "upper_trunk"', 'port = "sim://upper_trunk?rate=100"',
             "[[isp]]", 'segment = "head"', f'port = "{tmp_path}/no-such-port"']
    cfg.write_text("\n".join(lines) + "\n")
    env = dict(os.environ, STATE_DIRECTORY=str(tmp_path), ISPTRACK_HEALTH_FILE=str(hf))
    hc = ROOT / "deploy/docker/healthcheck.sh"
    assert subprocess.run(["sh", str(hc)], env=env, timeout=60).returncode != 0       # no file yet
    d = subprocess.Popen([tool("isptrackd"), "--config", str(cfg)], env=env, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 40
        while not (hf.exists() and json.loads(hf.read_text())["state"] == "degraded"):
            assert time.monotonic() < deadline and d.poll() is None
            time.sleep(0.3)
        assert any("head" in r for r in json.loads(hf.read_text())["reasons"])
        assert subprocess.run(["sh", str(hc)], env=env, timeout=60).returncode == 0
    finally:
        d.terminate()
        assert d.wait(10) == 0
    h = json.loads(hf.read_text())
    hf.write_text(json.dumps({**h, "t_wall_ns": time.time_ns() - 60 * 10**9}))        # a minute old
    assert subprocess.run(["sh", str(hc)], env=env, timeout=60).returncode != 0


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is not installed")
def test_remote_access_over_mutual_tls_with_access_control(tmp_path):
    certs = tmp_path / "certs"
    subprocess.run(["bash", str(ROOT / "deploy/zenoh/make-certs.sh"), str(certs)], check=True, capture_output=True)
    port = free_port()
    zd = tmp_path / "daemon.json5"
    text = (ROOT / "deploy/zenoh/daemon.json5").read_text().replace("/etc/isptrack/zenoh/certs", str(certs))
    zd.write_text(text.replace("tls/0.0.0.0:7447", f"tls/127.0.0.1:{port}"))
    d = start_daemon(tmp_path, ['mode = "router"', "listen = []", f'config_file = "{zd}"'])

    def consumer(name, cert):
        text = (ROOT / "deploy/zenoh/consumer.json5").read_text().replace("certs/", f"{certs}/")
        text = text.replace("tls/localhost:7447", f"tls/localhost:{port}")
        if cert is None:
            text = re.sub(r".*connect_(private_key|certificate).*\n", "", text).replace("enable_mtls: true",
                                                                                       "enable_mtls: false")
        else:
            text = text.replace("consumer", cert)
        p = tmp_path / f"{name}.json5"
        p.write_text(text)
        return str(p)
    ok, op, none = consumer("c1", "consumer"), consumer("op", "operator"), consumer("anon", None)
    try:
        deadline = time.monotonic() + 30
        while True:   # the right certificate: frames arrive
            r = subprocess.run([tool("isptrack"), "echo", "body/s1/frame", "--count", "3", "--duration", "5", "-c", ok],
                               capture_output=True, text=True, timeout=60)
            lines = [json.loads(x) for x in r.stdout.splitlines()]
            if len(lines) >= 3 or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert len(lines) >= 3 and lines[0]["payload"]["v"] == 1, r.stderr
        r = subprocess.run([tool("isptrack"), "health", "--json", "-c", ok], capture_output=True, text=True, timeout=60)
        assert '"subject": "s1"' in r.stdout, r.stderr
        # no certificate: cannot connect at all
        r = subprocess.run([tool("isptrack"), "health", "-c", none], capture_output=True, text=True, timeout=60)
        assert r.returncode == 69 and "zenoh" in r.stderr
        # a consumer that is not the operator gets no calibration; the operator gets an answer
        r = subprocess.run([tool("isptrack"), "calibrate", "--timeout", "3", "-c", ok], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 3 and "no daemon answered" in r.stderr
        r = subprocess.run([tool("isptrack"), "calibrate", "--timeout", "8", "-c", op], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode in (0, 1) and ("calibrat" in r.stdout + r.stderr), r.stdout + r.stderr
    finally:
        d.terminate()
        assert d.wait(10) == 0, (tmp_path / "d.log").read_text()


def test_local_access_control_keeps_calibrate_and_record_to_operators(tmp_path):
    # one machine, several users, no TLS: deploy/zenoh/local.json5 with the credentials make-users.sh
    # writes. Anyone with the consumer file watches; only the operator file calibrates or records;
    # without credentials, nothing; nobody may publish under body/**
    zdir = tmp_path / "zenoh"
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    subprocess.run(["bash", str(ROOT / "deploy/zenoh/make-users.sh"), str(zdir), ep], check=True,
                   capture_output=True)
    assert oct((zdir / "operator-local.json5").stat().st_mode & 0o777) == "0o600"
    zd = tmp_path / "local.json5"
    zd.write_text((ROOT / "deploy/zenoh/local.json5").read_text().replace("/etc/isptrack/zenoh", str(zdir))
                  .replace("tcp/127.0.0.1:7447", ep))
    d = start_daemon(tmp_path, ['mode = "router"', "listen = []", f'config_file = "{zd}"'])
    consumer, operator = str(zdir / "consumer-local.json5"), str(zdir / "operator-local.json5")
    anon = tmp_path / "anon.json5"
    anon.write_text('{ mode: "client", connect: { endpoints: ["%s"] }, scouting: { multicast: { enabled: false } } }'
                    % ep)
    try:
        deadline = time.monotonic() + 30
        while True:
            r = subprocess.run([tool("isptrack"), "echo", "body/s1/frame", "--count", "3", "--duration", "5", "-c",
                                consumer], capture_output=True, text=True, timeout=60)
            lines = [json.loads(x) for x in r.stdout.splitlines()]
            if len(lines) >= 3 or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        assert len(lines) >= 3, r.stderr
        r = subprocess.run([tool("isptrack"), "health", "--json", "-c", consumer], capture_output=True, text=True,
                           timeout=60)
        assert '"subject": "s1"' in r.stdout, r.stderr
        r = subprocess.run([tool("isptrack"), "health", "--timeout", "3", "-c", str(anon)], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode != 0 and '"subject"' not in r.stdout
        for args in (["calibrate"], ["recording", "start"]):
            r = subprocess.run([tool("isptrack"), *args, "--timeout", "3", "-c", consumer], capture_output=True,
                               text=True, timeout=60)
            assert r.returncode != 0 and "no daemon answered" in r.stderr, (args, r.stdout, r.stderr)
        r = subprocess.run([tool("isptrack"), "recording", "status", "--timeout", "8", "-c", operator],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "recording" in r.stdout, r.stdout + r.stderr
        # a consumer publishing a fake frame: the daemon's router does not pass it to the other consumer
        import zenoh
        got = []
        with zenoh.open(zenoh.Config.from_file(consumer)) as a, zenoh.open(zenoh.Config.from_file(operator)) as b:
            sub = b.declare_subscriber("body/fake/**", lambda smp: got.append(smp))
            time.sleep(1.0)
            for _ in range(5):
                a.put("body/fake/frame", b"forged")
                time.sleep(0.1)
            time.sleep(1.0)
            sub.undeclare()
        assert got == []
    finally:
        d.terminate()
        assert d.wait(10) == 0, (tmp_path / "d.log").read_text()


def test_list_reports_attached_isps(tmp_path):
    sim = subprocess.Popen([tool("isptrack"), "sim", "--dir", str(tmp_path / "p"), "--segments", "head,foot_l"],
                           stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20
        while not all((tmp_path / "p" / s).exists() for s in ("head", "foot_l")):
            assert time.monotonic() < deadline
            time.sleep(0.05)
        r = subprocess.run([tool("isptrack"), "list", "--json", str(tmp_path / "p/head"), str(tmp_path / "p/foot_l")],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        found = json.loads(r.stdout)
        assert {Path(x["port"]).name for x in found} == {"head", "foot_l"}
        assert all(x["serial"].startswith("SIM") and x["rate_hz"] == 100 for x in found)
    finally:
        sim.terminate()
        sim.wait(10)


def test_systemd_notify_readiness_status_and_watchdog(tmp_path):
    """The daemon under a stand-in for systemd: a datagram socket at $NOTIFY_SOCKET."""
    sock_path = str(tmp_path / "notify")
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    srv.bind(sock_path)
    srv.settimeout(1.0)
    port = free_port()
    cfg = tmp_path / "config.toml"
    lines = ['subject = "s1"', "[zenoh]", f'listen = ["tcp/127.0.0.1:{port}"]', "[calibration]", "on_start = false"]
    for s in ("upper_trunk", "head"):
        lines += ["[[isp]]", f'segment = "{s}"', f'port = "sim://{s}?rate=100"']
    cfg.write_text("\n".join(lines) + "\n")
    d = subprocess.Popen([tool("isptrackd"), "--config", str(cfg)], stderr=subprocess.DEVNULL,
                         env=dict(os.environ, NOTIFY_SOCKET=sock_path, WATCHDOG_USEC="1000000",
                                  STATE_DIRECTORY=str(tmp_path)))
    got = []
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and not (any(m == "READY=1" for m in got)
                                                  and any(m.startswith("STATUS=running") for m in got)
                                                  and got.count("WATCHDOG=1") >= 2):
            try:
                got.append(srv.recv(4096).decode())
            except socket.timeout:
                pass
        assert "READY=1" in got, got
        assert any(m.startswith("STATUS=running: 2/2 ISPs") for m in got), got
        assert got.count("WATCHDOG=1") >= 2
        r = subprocess.run([tool("isptrack"), "watch", "--count", "1", "-e", f"tcp/127.0.0.1:{port}"],
                           capture_output=True, text=True, timeout=60)
        assert r.returncode == 0 and "neck" in r.stdout and "frames/s" in r.stdout, r.stdout + r.stderr
    finally:
        d.terminate()
        assert d.wait(10) == 0
        srv.close()


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze is not installed "
                    "(.ci/run installs Debian's systemd package)")
def test_the_unit_lets_the_loop_ask_for_its_realtime_priority():
    """The unit's SystemCallFilter= lines taken in order as systemd does (the first, an allow list, sets
    the default; a later ~ line removes its calls, a later plain line adds them back), each group expanded
    by systemd-analyze itself: the calls that set the loop's SCHED_FIFO priority end up allowed (@resources
    alone would deny them, and RestrictRealtime=no and LimitRTPRIO would then do nothing)."""
    def expand(names):
        out = set()
        for n in names:
            if n.startswith("@"):
                r = subprocess.run(["systemd-analyze", "syscall-filter", n], capture_output=True, text=True)
                assert r.returncode == 0, r.stderr
                for line in r.stdout.splitlines()[1:]:
                    w = line.strip()
                    if w and not w.startswith("#"):
                        out |= expand([w]) if w.startswith("@") else {w}
            else:
                out.add(n)
        return out
    lines = [ln.split("=", 1)[1].split() for ln in UNIT.read_text().splitlines()
             if ln.startswith("SystemCallFilter=")]
    assert lines and not lines[0][0].startswith("~")          # an allow list first: the default is deny
    allowed = expand(lines[0])
    for ln in lines[1:]:
        if ln[0].startswith("~"):
            allowed -= expand([ln[0][1:]] + ln[1:])
        else:
            allowed |= expand(ln)
    assert {"sched_setscheduler", "sched_setattr", "sched_setparam"} <= allowed
    assert "reboot" not in allowed and "mount" not in allowed and "setrlimit" not in allowed
