"""The live view's doors, with a real ``isptrack view`` process, a real zenoh router in this process
publishing to it, and real WebSocket clients: foreign origins and host names are refused, a malformed
frame on body/** is dropped without harming the streams, and the subject table is bounded."""

import json
import signal
import socket
import subprocess
import time

import msgpack
import pytest
import zenoh

from isptrack import messages
from tests.conftest import tool

websockets = pytest.importorskip("websockets")
from websockets.exceptions import InvalidStatus  # noqa: E402
from websockets.sync.client import connect  # noqa: E402


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def frame(subject: str, tick: int) -> bytes:
    import numpy as np
    S = 2
    fr = messages.frame_dict(subject, tick, tick * 10_000_000, time.time_ns(), ["upper_trunk", "head"], ["neck"],
                             ["upper_trunk"], ["head"], np.tile([1.0, 0, 0, 0], (S, 1)), np.zeros((S, 3)),
                             np.ones((S, 3)), np.ones(S, bool), np.zeros(S, np.uint8), np.zeros(1),
                             np.tile([0.0, 0, 1], (1, 1)), np.ones(1, bool), np.zeros(1, bool))
    return messages.pack(fr)


def test_the_view_refuses_foreign_origins_and_survives_malformed_frames():
    zport, hport = free_port(), free_port()
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{zport}"]))
    with zenoh.open(conf) as z:
        v = subprocess.Popen([tool("isptrack"), "view", "--http", f"127.0.0.1:{hport}", "-e",
                              f"tcp/127.0.0.1:{zport}"], stderr=subprocess.PIPE, text=True)
        try:
            url = f"ws://127.0.0.1:{hport}/ws"
            deadline = time.monotonic() + 30
            while True:
                try:
                    with connect(url, open_timeout=2):
                        break
                except (OSError, InvalidStatus, TimeoutError):
                    assert time.monotonic() < deadline and v.poll() is None, v.stderr.read()
                    time.sleep(0.3)
            # a page on another site, open in the operator's browser, must not read the stream
            with pytest.raises(InvalidStatus) as e:
                connect(url, origin="http://evil.example", open_timeout=5)
            assert e.value.response.status_code == 403
            # nor reach the view under another host name (DNS rebinding): the page nor the socket
            import http.client
            for path in ("/", "/ws"):
                c = http.client.HTTPConnection("127.0.0.1", hport, timeout=5)
                c.putrequest("GET", path, skip_host=True)
                c.putheader("Host", f"evil.example:{hport}")
                c.endheaders()
                assert c.getresponse().status == 403
                c.close()
            # its own page may
            with connect(url, origin=f"http://127.0.0.1:{hport}", open_timeout=5) as ws:
                pub = z.declare_publisher("body/s9/frame")
                for tick in range(1, 60):
                    if tick == 20:     # garbage and a frame with the wrong types, under body/**
                        pub.put(msgpack.packb({"v": 1, "subject": "s9", "tick": "x", "angle": "boom"}))
                        pub.put(b"\x00\xff not msgpack")
                    pub.put(frame("s9", tick))
                    time.sleep(0.02)
                for k in range(MAX := 80):     # more subjects than the table keeps
                    z.put(f"body/x{k}/frame", frame(f"x{k}", 1))
                ticks, subjects = [], 0
                t_end = time.monotonic() + 4
                while time.monotonic() < t_end:
                    try:
                        m = json.loads(ws.recv(timeout=1))
                    except TimeoutError:
                        continue
                    if m["type"] == "frame" and m["frame"]["subject"] == "s9":
                        ticks.append(m["frame"]["tick"])
                    elif m["type"] == "subjects":
                        subjects = max(subjects, len(m["subjects"]))
            assert ticks and max(ticks) > 20 and all(isinstance(t, int) for t in ticks)
            assert 0 < subjects <= 64 < MAX
            assert v.poll() is None
        finally:
            v.send_signal(signal.SIGTERM)
            v.wait(15)
