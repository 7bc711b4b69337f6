"""``isptrack``: the command-line tools around the daemon.

    isptrack decode FILE|-          decode a capture of a serial line: one JSON object per message
    isptrack list [PORT ...]        the ISPs attached, with their serial numbers (from INFO)
    isptrack sim --dir DIR          simulated ISPs on pseudo-terminals (ports DIR/<segment>)
    isptrack record OUT             the frames published on zenoh, to a file
    isptrack recording ACTION       start, stop or inquire the daemon's own raw recording
    isptrack export IN --format F   frames to BVH, CSV or OpenSim .sto
    isptrack plot IN OUT.png        frames to a picture: joint angles over time, paths of segment ends
    isptrack echo KEYEXPR           every zenoh message under KEYEXPR as a JSON line
    isptrack health                 the daemon's health report; exit 0 only when running and healthy
    isptrack calibrate              N-pose (or functional: N-pose then movement) calibration of the packs'
                                    mounting on the body; per-ISP sensor calibrations
    isptrack body                   the body model a configuration makes (offsets, lengths, heights)
    isptrack watch                  live terminal view of joint angles, rates and validity
    isptrack view                   live view in the browser: the body in 3D, joint angles, health
    isptrack bridge vmc|osc         frames to OSC over UDP: avatars (VMC) or plain OSC

Each tool is a module with ``HELP``, ``add_arguments(parser)`` and ``run(args)`` (service/tools/, and the
bridge and the viewer); :data:`TOOLS` lists them in the order of the help. Zenoh tools take
``--mode/--connect/--listen/--config`` like zenoh's own examples (service/tools/common.py).
"""

from __future__ import annotations

import argparse
import importlib
import sys

TOOLS = {
    "decode": "service.tools.decode", "list": "service.tools.ports", "sim": "service.tools.sim",
    "record": "service.tools.record", "recording": "service.tools.recording", "export": "service.tools.export",
    "plot": "service.tools.plot", "echo": "service.tools.echo", "health": "service.tools.health",
    "calibrate": "service.tools.calibrate", "body": "service.tools.body", "watch": "service.tools.watch",
    "view": "service.viewer", "bridge": "service.bridge",
}


def main(argv: list[str] | None = None) -> int:
    from service.systemd import setup_logging

    ap = argparse.ArgumentParser(prog="isptrack", description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name, module in TOOLS.items():
        m = importlib.import_module(module)
        p = sub.add_parser(name, help=m.HELP, description=getattr(m, "DESCRIPTION", None))
        m.add_arguments(p)
        p.set_defaults(fn=m.run)
    args = ap.parse_args(argv)
    setup_logging("WARNING" if args.cmd != "sim" else "INFO")
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
