"""``isptrack list``: list attached ISPs with their serial numbers (from INFO)."""

from __future__ import annotations

import json
import sys
import time


def add_arguments(p) -> None:
    p.add_argument("ports", nargs="*", help="ports to probe (default /dev/isp/*, /dev/ttyUSB*, /dev/ttyACM*)")
    p.add_argument("--baud", type=int, default=115200)
    p.add_argument("--protocol", choices=["binary"], default="binary")
    p.add_argument("--seconds", type=float, default=1.5, help="how long to wait for INFO on each port")
    p.add_argument("--json", action="store_true")


def run(args) -> int:
    """Open each serial port briefly and report the ISPs on it from their INFO messages."""
    import glob
    import os

    import serial

    from isptrack import protocol

    ports = args.ports or sorted(set(glob.glob("/dev/isp/*") + glob.glob("/dev/ttyUSB*") + glob.glob("/dev/ttyACM*")))
    if not ports:
        print("isptrack list: no serial ports found (give their paths)", file=sys.stderr)
        return 1
    found = []
    for port in ports:
        try:
            ser = serial.serial_for_url(port, baudrate=args.baud, timeout=0.1, exclusive=True)
        except (serial.SerialException, OSError, ValueError) as e:
            print(f"{port}: cannot open: {e}", file=sys.stderr)
            continue
        dec = protocol.make_decoder(args.protocol)
        infos = {}
        t_end = time.monotonic() + args.seconds
        try:
            while time.monotonic() < t_end and not infos:
                data = ser.read(4096)
                if data:
                    for info in dec.feed(data).infos:
                        infos[info.dev] = info
        except (serial.SerialException, OSError) as e:
            print(f"{port}: read failed: {e}", file=sys.stderr)
        finally:
            ser.close()
        real = os.path.realpath(port)
        if not infos:
            c = dec.counters
            print(f"{port}: no INFO in {args.seconds:g} s ({c.bytes} bytes, {c.frames} frames)", file=sys.stderr)
        for info in infos.values():
            found.append((port, real, info))
    if args.json:
        print(json.dumps([{"port": p, "device_node": r, **i.__dict__} for p, r, i in found], indent=1))
    else:
        print(f"{'port':<28} {'dev':>3} {'serial':<13} {'fw':<6} {'rate':>6}")
        for p, _, i in found:
            print(f"{p:<28} {i.dev:>3} {i.serial:<13} {i.fw_major}.{i.fw_minor:<4} {i.rate_hz:>6}")
    return 0 if found else 1
