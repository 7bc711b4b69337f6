"""The live view in a real browser: headless Chromium opens the page of a real ``isptrack view`` process
fed by a real daemon on the simulator; the figure is drawn and moves, a stopped ISP turns its segment to
the invalid color, and the page reconnects by itself after the viewer and the daemon restart."""

import io
import os
import re
import signal
import socket
import subprocess
import time

import numpy as np
import pytest

from isptrack.body import SEGMENTS
from tests.cdp import Browser, chromium_path
from tests.conftest import tool

pytest.importorskip("websockets")
if chromium_path() is None:
    pytest.skip("chromium is not installed (.ci/run installs it)", allow_module_level=True)

OK = np.array([0x4F, 0xC3, 0xF7]) / 255
BAD = np.array([0xE5, 0x39, 0x35]) / 255
ACC = np.array([0xFF, 0xA0, 0x00]) / 255
UNPLUG_AT, UNPLUG_S = 14.0, 8.0


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_daemon(tmp, zport, unplug=True):
    lines = ['subject = "s1"', "[loop]", "rate_hz = 50", "[zenoh]", f'listen = ["tcp/127.0.0.1:{zport}"]']
    for s in SEGMENTS:
        extra = f"&unplug_at={UNPLUG_AT}&unplug_s={UNPLUG_S}" if (s == "hand_r" and unplug) else ""
        lines += ["[[isp]]", f'segment = "{s}"', f'port = "sim://{s}?motion=walk&rate=100&hold=1.5{extra}"']
    cfg = tmp / "config.toml"
    cfg.write_text("\n".join(lines) + "\n")
    return subprocess.Popen([tool("isptrackd"), "--config", str(cfg)], stderr=subprocess.DEVNULL,
                            env=dict(os.environ, STATE_DIRECTORY=str(tmp)))


def start_viewer(zport, hport):
    return subprocess.Popen([tool("isptrack"), "view", "--http", f"127.0.0.1:{hport}", "-e",
                             f"tcp/127.0.0.1:{zport}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def stop(p):
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5)


def scene_pixels(browser, png: bytes) -> np.ndarray:
    import matplotlib.image as mpimg
    img = mpimg.imread(io.BytesIO(png))[..., :3]
    x, y, w, h = browser.eval("(() => { const r = document.getElementById('scene').getBoundingClientRect();"
                              " return [r.x, r.y, r.width, r.height]; })()")
    scale = img.shape[1] / browser.eval("window.innerWidth")
    y0, y1 = int(y * scale), int((y + h - 34) * scale)       # leave out the legend's swatches at the bottom
    x0, x1 = int(x * scale), int((x + w) * scale)
    return img[y0:y1, x0:x1]


def count_color(img, rgb, tol=0.06):
    return int((np.abs(img - rgb).max(axis=2) < tol).sum())


def test_page_is_self_contained():
    from importlib import resources
    page = resources.files("service").joinpath("view_page/index.html").read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?(https?:)?//""", page)     # nothing fetched from elsewhere
    assert "<script src" not in page and "@import" not in page


def test_live_view_in_chromium(tmp_path):
    zport, hport = free_port(), free_port()
    t_daemon = time.monotonic()
    d = start_daemon(tmp_path, zport)
    v = start_viewer(zport, hport)
    b = None
    try:
        b = Browser()
        b.goto(f"http://127.0.0.1:{hport}/")
        assert b.wait_for("window.isptrackView && isptrackView.connected && isptrackView.frames > 20", 40), \
            "the page got no frames"
        # 1. the figure is drawn, and it moves (the simulated subject walks after 1.5 s)
        b.wait_for("isptrackView.subjects.s1 && isptrackView.subjects.s1.alive", 10)
        time.sleep(max(0.0, t_daemon + 5.0 - time.monotonic()))
        # while the walk ramps up from the N-pose (1 s), the whole body accelerates and every segment's
        # filter rightly ignores its accelerometer (amber): wait until most segments are tracked in blue
        # (a daemon slow to start on a loaded machine put the first screenshot into that second)
        assert b.wait_for("Object.values(isptrackView.colors.s1).filter(c => c === '#4fc3f7').length >= 8", 15), \
            b.eval("JSON.stringify(isptrackView.colors.s1)")
        a = scene_pixels(b, b.screenshot())
        time.sleep(1.0)
        png = b.screenshot()
        (tmp_path / "view.png").write_bytes(png)
        c = scene_pixels(b, png)
        # drawn as tracked: blue, or amber where the filter ignores an accelerometer (the feet, walking)
        tracked = [count_color(x, OK) + count_color(x, ACC) for x in (a, c)]
        assert min(tracked) > 500 and count_color(a, OK) > 200, f"no figure in the tracking colors: {tracked}"
        moved = (np.abs(a - c).max(axis=2) > 0.1).mean()
        assert moved > 0.001, f"the figure did not move ({moved:.5f} of the pixels changed)"
        assert b.eval("isptrackView.fps") > 5
        assert b.eval("document.querySelectorAll('#isps tbody tr').length") == 15
        # 2. the right hand's ISP stops: its segment turns to the invalid color, then recovers
        assert b.wait_for("isptrackView.colors.s1.hand_r === '#e53935'",
                          t_daemon + UNPLUG_AT + 10 - time.monotonic()), "the stopped ISP was not marked"
        time.sleep(0.5)
        img = scene_pixels(b, b.screenshot())
        assert count_color(img, BAD) > 30, "no segment drawn in the invalid color"
        others = b.eval("Object.entries(isptrackView.colors.s1).filter(([k, c]) => k !== 'hand_r' && "
                        "c === '#e53935').length")
        assert others == 0
        assert b.wait_for("document.querySelector('#isps tbody tr.bad') !== null", 5), "health does not show it"
        assert b.wait_for("isptrackView.colors.s1.hand_r !== '#e53935'",
                          t_daemon + UNPLUG_AT + UNPLUG_S + 15 - time.monotonic()), "it did not recover"
        # 3. memory: the page keeps no history beyond its fixed buffers
        b.call("HeapProfiler.enable")
        b.call("HeapProfiler.collectGarbage")
        h0 = b.call("Runtime.getHeapUsage")["usedSize"]
        time.sleep(6.0)
        b.call("HeapProfiler.collectGarbage")
        h1 = b.call("Runtime.getHeapUsage")["usedSize"]
        assert h1 - h0 < 1_000_000, f"the page's heap grew {h1 - h0} bytes in 6 s"
        # 4. the viewer restarts: the page notices, then reconnects by itself
        stop(v)
        assert b.wait_for("!isptrackView.connected", 15)
        v = start_viewer(zport, hport)
        n = b.eval("isptrackView.frames")
        assert b.wait_for(f"isptrackView.connected && isptrackView.frames > {n + 20}", 40), \
            "no frames after the viewer restarted"
        assert b.eval("isptrackView.reconnects") >= 1
        # 5. the daemon restarts: frames come back (ticks start again from zero)
        stop(d)
        time.sleep(1.0)
        d = start_daemon(tmp_path, zport, unplug=False)
        assert b.wait_for("isptrackView.lastTick.s1 < 200 && isptrackView.frames > 0", 40), \
            "no frames after the daemon restarted"
        n = b.eval("isptrackView.frames")
        assert b.wait_for(f"isptrackView.frames > {n + 20}", 20)
    finally:
        if b is not None:
            b.close()
        stop(v)
        stop(d)
