"""What the tools share: the --subject/--timeout/--json options, a zenoh session from the shared zenoh
options, one query, a subscription until done, payload decoding."""

from __future__ import annotations

import json
import sys
import threading

import zenoh

from isptrack.messages import unpack
from service.zsession import add_zenoh_args, config_from_args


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


def with_subscribers(args, pairs: list[tuple[str, object]], body, name: str) -> int:
    """Open a session, subscribe each (keyexpr, callback) of ``pairs``, run ``body()`` (it returns when
    the tool is done; Ctrl-C ends it too), undeclare them before the session closes (ZENOH-NOTES.md).
    Returns 0, or 69 after printing why zenoh failed."""
    try:
        with session(args) as s:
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
    """Subscribe ``callback`` to ``keyexpr`` (or several) until ``done`` is set, ``--duration`` passes or
    Ctrl-C."""
    keys = [keyexpr] if isinstance(keyexpr, str) else keyexpr
    return with_subscribers(args, [(k, callback) for k in keys], lambda: done.wait(args.duration or None), name)


def names(v: str | None) -> list[str] | None:
    """A comma-separated option as a list (None when not given)."""
    return [x for x in v.split(",") if x] if v else None
