"""What the tools share: the --subject/--timeout/--json options, a zenoh session from the shared zenoh
options, one query, a subscription until done, payload decoding."""

from __future__ import annotations

import json
import sys
import threading
import time

import zenoh

from isptrack.messages import unpack
from service.zsession import add_zenoh_args, config_from_args, open_when_available


def add_common(p, subject: bool = True, timeout: float | None = None, json_out: bool = False,
               zenoh_args: bool = True) -> None:
    """The options tools share: ``--subject`` (default s1), ``--timeout`` S for queries, ``--json`` output,
    and zenoh's ``--mode/--connect/--listen/--config``."""
    if subject:
        p.add_argument("--subject", default="s1", help="the subject's name in body/<subject>/... (default s1)")
    if timeout is not None:
        p.add_argument("--timeout", type=float, default=timeout, help=f"query timeout, s (default {timeout:g})")
    if json_out:
        p.add_argument("--json", action="store_true", help="JSON output")
    if zenoh_args:
        add_zenoh_args(p)


def jsonable(obj):
    """bytes as hex, recursively: a payload as JSON can carry it."""
    if isinstance(obj, bytes):
        return obj.hex()
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    return obj


def session(args):
    """A zenoh session from the shared --mode/--connect/--listen/--config options."""
    return zenoh.open(config_from_args(args))


def query(args, selector: str, name: str) -> list | None:
    """The replies to one zenoh get (``args.timeout``), or None after printing why zenoh failed."""
    try:
        with session(args) as s:
            return list(s.get(selector, timeout=args.timeout))
    except zenoh.ZError as e:
        print(f"isptrack {name}: zenoh: {e}", file=sys.stderr)
        return None


def decode_payload(sample) -> object:
    """A sample's payload by its encoding: msgpack and JSON decoded, text as text, else hex."""
    data = sample.payload.to_bytes()
    enc = str(sample.encoding)
    if "msgpack" in enc:
        return unpack(data)
    if "json" in enc:
        return json.loads(data)
    try:
        return data.decode()
    except UnicodeDecodeError:
        return data.hex()


def with_subscribers(args, pairs: list[tuple[str, object]], body, name: str,
                     until: threading.Event | None = None) -> int:
    """Open a session, subscribe each (keyexpr, callback) of ``pairs``, run ``body()`` (it returns when
    the tool is done; Ctrl-C ends it too), undeclare them before the session closes (ZENOH-NOTES.md).
    With ``until`` the session is retried every second while nothing answers (a consumer started before
    the daemon), until that event is set or ``--duration`` passes. Returns 0, or 69 after printing why
    zenoh failed."""
    try:
        if until is None:
            opened = session(args)
        else:
            duration = getattr(args, "duration", 0) or 0
            deadline = time.monotonic() + duration if duration else None
            try:
                opened = open_when_available(args, until, name, deadline)
            except KeyboardInterrupt:
                return 0
            if opened is None:
                if until.is_set():
                    return 0
                print(f"isptrack {name}: nothing answered within --duration {duration:g} s", file=sys.stderr)
                return 69
        with opened as s:
            subs = [s.declare_subscriber(k, cb) for k, cb in pairs]
            try:
                body()
            except KeyboardInterrupt:
                pass
            for sub in subs:
                sub.undeclare()
    except zenoh.ZError as e:
        print(f"isptrack {name}: zenoh: {e}", file=sys.stderr)
        return 69
    return 0


def subscribe_until(args, keyexpr: str | list[str], callback, done: threading.Event, name: str) -> int:
    """Subscribe ``callback`` to ``keyexpr`` (or several) until ``done`` is set, ``--duration`` (counted
    from the start, waiting for the daemon included) passes or Ctrl-C; a daemon not up yet is waited for."""
    keys = [keyexpr] if isinstance(keyexpr, str) else keyexpr
    t0 = time.monotonic()
    return with_subscribers(args, [(k, callback) for k in keys],
                            lambda: done.wait(max(0.0, t0 + args.duration - time.monotonic()) if args.duration
                                              else None), name, until=done)


def names(v: str | None) -> list[str] | None:
    """A comma-separated option as a list (None when not given)."""
    return [x for x in v.split(",") if x] if v else None
