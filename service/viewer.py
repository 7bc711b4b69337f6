"""``isptrack view``: a zenoh consumer that serves one web page and streams to it over a WebSocket.

Threads: zenoh's callbacks keep the latest frame and status of every subject seen on ``body/**`` and its
liveliness; a health poller queries ``body/*/health`` every two seconds; one thread per browser sends
the latest of everything at most ``--max-hz`` times a second. A browser that reads slowly blocks only its
own thread, which then sends the newest frame when it can: frames are dropped, never queued, and the
memory used does not grow with time. The page (service/view_page/index.html) is plain HTML and
JavaScript with a hand-written canvas renderer: no build step, no CDN, it works offline.
"""

from __future__ import annotations

import json
import logging
import sys
import threading
import time
from importlib import resources

from isptrack import messages
from service.signals import StopFlag, stop_on_signals

log = logging.getLogger("isptrack.view")

FRAME_FIELDS = ("subject", "tick", "t_ns", "t_wall_ns", "segments", "p_prox", "p_dist", "valid", "flags",
                "joints", "angle", "joint_valid", "limit")


def _round(v, nd):
    if isinstance(v, list):
        return [_round(x, nd) for x in v]
    return round(v, nd) if isinstance(v, float) else v


MAX_SUBJECTS = 64          # subjects kept: anyone may publish under body/**, the table must not grow unbounded


class Hub:
    """The latest state of every subject, shared by the zenoh callbacks and the browser threads. Frames
    are checked against the message contract before they are kept (``bad`` counts those refused), and at
    most ``MAX_SUBJECTS`` subjects are kept."""

    def __init__(self):
        self.cond = threading.Condition()
        self.version = 0
        self.subjects: dict[str, dict] = {}
        self.bad = 0

    def _sub(self, name: str) -> dict | None:
        s = self.subjects.get(name)
        if s is None:
            if len(self.subjects) >= MAX_SUBJECTS:
                return None
            s = self.subjects[name] = {"name": name, "alive": False, "frame": None, "frame_seq": 0, "json": None,
                                       "json_seq": -1, "status": None, "health": None, "rx_ns": 0,
                                       "latency_ms": None, "frames": 0}
        return s

    def _bump(self):
        self.version += 1
        self.cond.notify_all()

    @staticmethod
    def _decode(sample) -> tuple[str, dict] | None:
        """(subject, message) of a msgpack message naming its subject; None for anything else."""
        try:
            m = messages.unpack(sample.payload.to_bytes())
            return str(m["subject"]), m
        except Exception:
            return None

    def on_frame(self, sample) -> None:
        got = self._decode(sample)
        if got is None:
            return
        name, fr = got
        try:                        # a malformed frame must not reach the browsers' threads
            messages.Frame.model_validate(fr)
        except Exception:
            with self.cond:
                self.bad += 1
            return
        now = time.time_ns()
        with self.cond:
            s = self._sub(name)
            if s is None:
                return
            s["frame"] = fr
            s["frame_seq"] += 1
            s["frames"] += 1
            s["rx_ns"] = now
            s["alive"] = True
            s["latency_ms"] = (now - int(fr.get("t_wall_ns", now))) / 1e6
            self._bump()

    def on_status(self, sample) -> None:
        got = self._decode(sample)
        if got is None:
            return
        with self.cond:
            s = self._sub(got[0])
            if s is not None:
                s["status"] = got[1]
                self._bump()

    def on_alive(self, sample) -> None:
        parts = str(sample.key_expr).split("/")
        if len(parts) < 3:
            return
        import zenoh
        with self.cond:
            s = self._sub(parts[1])
            if s is not None:
                s["alive"] = sample.kind == zenoh.SampleKind.PUT
                self._bump()

    def on_health(self, name: str, health: dict) -> None:
        with self.cond:
            s = self._sub(name)
            if s is not None:
                s["health"] = health
                self._bump()

    def frame_json(self, name: str) -> tuple[int, str | None]:
        """(seq, JSON text) of the subject's latest frame, converted once for every browser."""
        with self.cond:
            s = self.subjects[name]
            if s["frame"] is None:
                return 0, None
            if s["json_seq"] != s["frame_seq"]:
                fr = s["frame"]
                out = {k: _round(fr[k], 4) for k in FRAME_FIELDS if k in fr}
                out["angle"] = [round(a * 57.29577951308232, 2) for a in fr.get("angle", [])]
                s["json"] = json.dumps({"type": "frame", "frame": out, "latency_ms": s["latency_ms"]},
                                       separators=(",", ":"))
                s["json_seq"] = s["frame_seq"]
            return s["frame_seq"], s["json"]

    def summary_json(self) -> str:
        with self.cond:
            subs = []
            for s in self.subjects.values():
                h = s["health"] or {}
                subs.append({"name": s["name"], "alive": s["alive"], "frames": s["frames"],
                             "age_s": (time.time_ns() - s["rx_ns"]) / 1e9 if s["rx_ns"] else None,
                             "status": s["status"],
                             "health": {"state": h.get("state"), "isp": h.get("isp", []), "loop": h.get("loop"),
                                        "calibration": (h.get("calibration") or {}).get("state")} if h else None})
        return json.dumps({"type": "subjects", "t_wall_ns": time.time_ns(), "subjects": subs},
                          separators=(",", ":"), default=str)


def _page() -> bytes:
    return resources.files("service").joinpath("view_page/index.html").read_bytes()


def make_server(hub: Hub, host: str, port: int, max_hz: float):
    from websockets.datastructures import Headers
    from websockets.exceptions import ConnectionClosed
    from websockets.http11 import Response
    from websockets.sync.server import serve

    page = _page()
    local = host in ("127.0.0.1", "localhost", "::1")
    names = {f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}"} if local else None

    def refuse(why: str):
        body = f"forbidden: {why}\n".encode()
        return Response(403, "Forbidden", Headers([("Content-Type", "text/plain"),
                                                   ("Content-Length", str(len(body)))]), body)

    def process_request(conn, request):
        path = request.path.split("?")[0]
        h = request.headers.get("Host", "")
        # served on loopback, only loopback names: a page elsewhere cannot reach it by DNS rebinding
        if names is not None and h not in names:
            return refuse(f"Host {h!r}")
        if path == "/ws":
            # a browser says which page opened the socket: only this one's own may read the stream
            origin = request.headers.get("Origin")
            if origin is not None and origin not in (f"http://{h}", f"https://{h}"):
                return refuse(f"Origin {origin!r}")
            return None                        # the WebSocket handshake
        if path in ("/", "/index.html"):
            return Response(200, "OK", Headers([("Content-Type", "text/html; charset=utf-8"),
                                                ("Cache-Control", "no-store"),
                                                ("Content-Length", str(len(page)))]), page)
        body = b"not found\n"
        return Response(404, "Not Found", Headers([("Content-Type", "text/plain"),
                                                   ("Content-Length", str(len(body)))]), body)

    def handler(ws):
        period = 1.0 / max_hz
        sent: dict[str, int] = {}
        last_summary = 0.0
        seen = -1
        try:
            ws.send(json.dumps({"type": "hello", "max_hz": max_hz}))
            while True:
                with hub.cond:
                    if hub.version == seen:
                        hub.cond.wait(0.5)
                    seen = hub.version
                    names = list(hub.subjects)
                t0 = time.monotonic()
                if t0 - last_summary >= 0.5:
                    ws.send(hub.summary_json())
                    last_summary = t0
                for name in names:
                    seq, text = hub.frame_json(name)
                    if text is not None and sent.get(name) != seq:
                        ws.send(text)          # blocks while the browser is slow: newer frames wait here
                        sent[name] = seq
                rest = period - (time.monotonic() - t0)
                if rest > 0:
                    time.sleep(rest)
        except ConnectionClosed:
            pass
        except OSError:
            pass

    return serve(handler, host, port, process_request=process_request, compression=None, max_size=2 ** 16,
                 ping_interval=5, ping_timeout=10)


def _poll_health(session, hub: Hub, stop: threading.Event, every_s: float = 2.0) -> None:
    while not stop.is_set():
        try:
            for r in session.get("body/*/health", timeout=1.5):
                if r.ok is not None:
                    try:
                        h = json.loads(r.ok.payload.to_bytes())
                        hub.on_health(str(h.get("subject") or str(r.ok.key_expr).split("/")[1]), h)
                    except ValueError:
                        pass
        except Exception as e:  # the session closing, or nobody there: try again later
            log.debug("health poll: %s", e)
        stop.wait(every_s)


DESCRIPTION = "Serves one web page (default http://127.0.0.1:8080/, --http HOST:PORT) fed from zenoh."


def add_arguments(p) -> None:
    from service.zsession import add_zenoh_args
    p.add_argument("--http", default=None, metavar="HOST:PORT",
                   help="the page's address (default 127.0.0.1:8080; 0.0.0.0:8080 for other machines)")
    p.add_argument("--max-hz", type=float, default=30.0, help="frames per second to each browser at most")
    add_zenoh_args(p)


def run(args) -> int:
    from service.zsession import open_when_available, parse_hostport
    # earlier releases took the page's address as --listen HOST:PORT: still accepted, with a warning
    listen = args.listen or []
    old = [x for x in listen if "/" not in x]
    args.listen = [x for x in listen if "/" in x] or None
    if old:
        print(f"isptrack view: --listen {old[0]} is a web address: use --http {old[0]} (--listen is zenoh's)",
              file=sys.stderr)
    http = args.http or (old[0] if old else "127.0.0.1:8080")
    try:
        host, port = parse_hostport(http, 8080)
    except ValueError as e:
        print(f"isptrack view: --http {e}", file=sys.stderr)
        return 2
    try:
        import websockets  # noqa: F401
    except ImportError:
        print("isptrack view: needs websockets (pip install 'isptrack[view]')", file=sys.stderr)
        return 69
    hub = Hub()
    stop = stop_on_signals(StopFlag())
    try:
        server = make_server(hub, host, port, args.max_hz)
    except OSError as e:
        print(f"isptrack view: cannot listen on {host}:{port}: {e}", file=sys.stderr)
        return 71
    threading.Thread(target=server.serve_forever, name="view-http", daemon=True).start()
    print(f"isptrack view: open http://{host}:{port}/ in a browser", flush=True)
    try:
        s = open_when_available(args, stop, "view")    # meanwhile the page shows "no subject"
        if s is not None:
            with s:
                subs = [s.declare_subscriber("body/*/frame", hub.on_frame),
                        s.declare_subscriber("body/*/status", hub.on_status),
                        s.liveliness().declare_subscriber("body/*/alive", hub.on_alive, history=True)]
                poller = threading.Thread(target=_poll_health, args=(s, hub, stop), daemon=True)
                poller.start()
                stop.wait()
                poller.join(3.0)
                for x in subs:
                    x.undeclare()
    finally:
        server.shutdown()
    return 0
