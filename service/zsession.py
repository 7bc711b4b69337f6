"""Zenoh session configuration shared by the daemon and every command-line tool.

Every tool takes the options of zenoh's own examples: ``--mode``, ``--connect``, ``--listen``,
``--config``. See ZENOH-NOTES (shared/) for the facts this relies on.
"""

from __future__ import annotations

import argparse
import json

import zenoh


def add_zenoh_args(ap: argparse.ArgumentParser, default_mode: str = "client",
                   default_connect: tuple[str, ...] = ("tcp/127.0.0.1:7447",)) -> None:
    g = ap.add_argument_group("zenoh")
    g.add_argument("-m", "--mode", choices=["peer", "client", "router"], default=default_mode,
                   help=f"zenoh session mode (default {default_mode})")
    g.add_argument("-e", "--connect", action="append", default=None, metavar="ENDPOINT",
                   help=f"endpoint to connect to, repeatable (default {', '.join(default_connect)})")
    g.add_argument("-l", "--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable")
    g.add_argument("-c", "--config", dest="zenoh_config", default=None, metavar="FILE",
                   help="zenoh json5 configuration file (the options above override it)")
    ap.set_defaults(_default_connect=list(default_connect))


def make_config(mode: str, listen: list[str] | None = None, connect: list[str] | None = None,
                config_file: str | None = None, multicast_scouting: bool = False,
                shared_memory: bool | None = None, listen_exact: bool = False) -> zenoh.Config:
    """A session's configuration: ``config_file`` (json5) if given, with the other arguments over it.
    ``shared_memory`` None leaves zenoh's own setting (or the file's); the daemon passes its
    ``zenoh.shared_memory``. ``listen_exact`` (the daemon): the file's listen endpoints win where it gives
    any, else ``listen`` as written, an empty list listening nowhere (never zenoh's own default, every
    interface on plain TCP)."""
    conf = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    if listen_exact:
        if not (config_file and listen_endpoints(conf)):
            conf.insert_json5("listen/endpoints", json.dumps(list(listen or [])))
    elif listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast_scouting)))
    if shared_memory is not None:
        conf.insert_json5("transport/shared_memory/enabled", json.dumps(bool(shared_memory)))
    if mode == "router":
        conf.insert_json5("scouting/delay", json.dumps(0))
    return conf


def listen_endpoints(conf: zenoh.Config) -> list[str]:
    """The endpoints a configuration listens on, as written in it ([] where none are)."""
    try:
        v = json.loads(conf.get_json("listen/endpoints"))
    except (ValueError, zenoh.ZError):
        return []
    if isinstance(v, dict):                 # per mode: {router: [...], peer: [...]}
        v = [e for x in v.values() for e in (x or [])]
    return [str(e) for e in (v or [])]


def config_from_args(args) -> zenoh.Config:
    connect = args.connect if args.connect is not None else (
        args._default_connect if args.mode != "router" and not args.zenoh_config else None)
    return make_config(args.mode, args.listen, connect, args.zenoh_config)


def parse_hostport(s: str, default_port: int) -> tuple[str, int]:
    """``HOST[:PORT]`` (IPv6 in brackets) -> (host, port); ValueError naming the bad part."""
    host, sep, port = s.rpartition(":")
    if not sep or "]" in port:
        host, port = s, str(default_port)
    try:
        p = int(port)
    except ValueError:
        raise ValueError(f"{s!r}: the port must be a number (HOST:PORT)") from None
    if not 0 < p < 65536:
        raise ValueError(f"{s!r}: port out of range")
    return (host.strip("[]") or "127.0.0.1"), p


def open_when_available(args, stop, name: str, deadline: float | None = None) -> zenoh.Session | None:
    """A session from the tool's options, retried every second while nothing answers (a long-running
    consumer started before the daemon, or while it restarts). None when ``stop`` (a threading.Event) is
    set or the monotonic ``deadline`` passes first. Once open, zenoh reconnects by itself."""
    import sys
    import time
    warned = False
    while not stop.is_set() and (deadline is None or time.monotonic() < deadline):
        try:
            return zenoh.open(config_from_args(args))
        except zenoh.ZError as e:
            if not warned:
                print(f"isptrack {name}: zenoh: {e}; retrying every second", file=sys.stderr, flush=True)
                warned = True
            stop.wait(1.0 if deadline is None else max(0.0, min(1.0, deadline - time.monotonic())))
    return None
