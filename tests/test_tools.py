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
