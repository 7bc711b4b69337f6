"""The command-line tools as users start them: in any order with the daemon."""

import json
import os
import signal
import subprocess
import time

from tests.conftest import tool
from tests.test_record import free_port, write_cfg


def test_a_subscriber_started_before_the_daemon_waits_for_it(tmp_path):
    port = free_port()
    echo = subprocess.Popen([tool("isptrack"), "echo", "body/s1/frame", "--count", "3", "--duration", "60",
                             "-e", f"tcp/127.0.0.1:{port}"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    time.sleep(1.5)                               # it found nothing yet, and keeps trying
    assert echo.poll() is None
    cfg = write_cfg(tmp_path, port, record=False)
    d = subprocess.Popen([tool("isptrackd"), "--config", str(cfg)], stderr=subprocess.DEVNULL,
                         env=dict(os.environ, STATE_DIRECTORY=str(tmp_path)))
    try:
        out, err = echo.communicate(timeout=60)
    finally:
        d.send_signal(signal.SIGTERM)
        d.wait(15)
    lines = [json.loads(x) for x in out.splitlines()]
    assert echo.returncode == 0 and len(lines) == 3 and lines[0]["payload"]["v"] == 1, err
    assert "retrying every second" in err
    # nobody ever comes: it gives up when --duration has passed, saying so
    r = subprocess.run([tool("isptrack"), "echo", "--duration", "2", "-e", f"tcp/127.0.0.1:{free_port()}"],
                       capture_output=True, text=True, timeout=30)
    assert r.returncode == 69 and "nothing answered within --duration 2 s" in r.stderr


def test_isptrack_list_shows_a_hostile_serial_escaped(tmp_path):
    # a device whose INFO serial carries a terminal escape (set the window title, ring the bell): the
    # operator's terminal must get it as text, not as a command
    import threading
    import tty

    from isptrack import protocol as P
    m, s = os.openpty()
    tty.setraw(s)
    link = tmp_path / "isp0"
    os.symlink(os.ttyname(s), link)
    info = P.encode_info(P.Info(0, "AB\x1b]0;x\x07Z", 1, 0, 100, *P.REFERENCE_LSB))
    stop = threading.Event()

    def feed():
        while not stop.wait(0.1):
            os.write(m, info)
    th = threading.Thread(target=feed, daemon=True)
    th.start()
    try:
        r = subprocess.run([tool("isptrack"), "list", str(link), "--seconds", "1.5"], capture_output=True,
                           text=True, timeout=60)
    finally:
        stop.set()
        th.join()
        os.close(m)
        os.close(s)
    assert r.returncode == 0, r.stderr
    assert "\x1b" not in r.stdout and "\x07" not in r.stdout
    assert "AB\\x1b]0;x\\x07Z" in r.stdout
