"""``isptrack recording``: start, stop or inquire the daemon's own raw recording (on its disk)."""

from __future__ import annotations

import json
import sys

from service.tools import common


def add_arguments(p) -> None:
    p.add_argument("action", choices=["start", "stop", "status"])
    common.add_common(p, timeout=3.0, json_out=True)


def run(args) -> int:
    """Start, stop or inquire the daemon's own raw recording (on its disk)."""
    replies = common.query(args, f"body/{args.subject}/record?action={args.action}", "recording")
    if replies is None:
        return 69
    for r in replies:
        if r.ok is not None:
            out = json.loads(r.ok.payload.to_bytes())
            print(json.dumps(out, indent=1) if args.json else
                  (f"recording to {out.get('file')} ({out.get('records', 0)} records)" if out.get("recording")
                   else f"not recording (last file {out.get('file')})"))
            return 0
        if r.err is not None:
            print(f"isptrack recording: {json.loads(r.err.payload.to_bytes()).get('error')}", file=sys.stderr)
            return 1
    print(f"isptrack recording: no daemon answered body/{args.subject}/record", file=sys.stderr)
    return 69
