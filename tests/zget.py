"""Test helper (a separate process): one zenoh get. Prints a JSON list of the replies, each
{"ok": payload} or {"err": payload}, payloads decoded from JSON where they are JSON."""

import json
import sys

import zenoh


def main():
    endpoint, selector = sys.argv[1], sys.argv[2]
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("client"))
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    out = []
    with zenoh.open(conf) as s:
        for r in s.get(selector, timeout=5.0):
            kind, smp = ("ok", r.ok) if r.ok is not None else ("err", r.err)
            data = smp.payload.to_bytes()
            try:
                out.append({kind: json.loads(data)})
            except ValueError:
                out.append({kind: data.hex()})
    print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
