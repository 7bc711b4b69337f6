"""Test helper (a separate process): a real OSC receiver on UDP 127.0.0.1:PORT for SECONDS. Prints
"ready", then one JSON line per datagram: {"t": monotonic s, "bundle": bool, "msgs": [[address,
typetags, [args]]]}, parsed with python-osc."""

import json
import socket
import sys
import time

from pythonosc import osc_bundle, osc_message


def typetags(dgram: bytes) -> str:
    end = dgram.index(b"\0")
    start = (end + 4) & ~3
    tt_end = dgram.index(b"\0", start)
    return dgram[start + 1:tt_end].decode()


def flatten(dgram: bytes, out: list) -> None:
    if osc_bundle.OscBundle.dgram_is_bundle(dgram):
        for c in _contents(dgram):
            flatten(c, out)
    else:
        m = osc_message.OscMessage(dgram)
        out.append([m.address, typetags(dgram), list(m.params)])


def _contents(dgram: bytes):
    """The raw datagrams of a bundle's elements (each: int32 size, then the element)."""
    i = 16
    while i < len(dgram):
        n = int.from_bytes(dgram[i:i + 4], "big")
        yield dgram[i + 4:i + 4 + n]
        i += 4 + n


def main():
    port, seconds = int(sys.argv[1]), float(sys.argv[2])
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", port))
    s.settimeout(0.2)
    print("ready", flush=True)
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            dgram = s.recv(65536)
        except socket.timeout:
            continue
        msgs: list = []
        flatten(dgram, msgs)
        print(json.dumps({"t": time.monotonic(), "bundle": osc_bundle.OscBundle.dgram_is_bundle(dgram),
                          "msgs": msgs}), flush=True)


if __name__ == "__main__":
    main()
