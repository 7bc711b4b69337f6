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
    isptrack kernels [--build]      which compiled kernels run; build them ahead of time (no numba at run time)

Each tool is a module with ``add_arguments(parser)`` and ``run(args)`` (service/tools/, and the bridge and
the viewer); :data:`TOOLS` lists them, with their help, in the order of the help. Zenoh tools take
``--mode/--connect/--listen/--config`` like zenoh's own examples (service/tools/common.py).
"""

from __future__ import annotations

import argparse
import importlib
import sys

# tool -> (its module, its one-line help); only the module of the tool that runs is imported, so that
# ``isptrack health`` does not pay for the bridge's body model (numba) or the viewer's web server
TOOLS: dict[str, tuple[str, str]] = {
    "decode": ("service.tools.decode", "decode a capture of ISP bytes (file or - for stdin)"),
    "list": ("service.tools.ports", "list attached ISPs with their serial numbers (from INFO)"),
    "sim": ("service.tools.sim", "simulated ISPs on pseudo-terminals"),
    "record": ("service.tools.record", "record the frames published on zenoh to a file"),
    "recording": ("service.tools.recording", "start, stop or inquire the daemon's own raw recording (on its disk)"),
    "export": ("service.tools.export", "frames to BVH, CSV or OpenSim .sto"),
    "plot": ("service.tools.plot", "frames to a picture: joint angles over time, paths of segment ends"),
    "echo": ("service.tools.echo", "print every message under KEYEXPR as a JSON line"),
    "health": ("service.tools.health", "query the daemon's health"),
    "calibrate": ("service.tools.calibrate", "calibration: N-pose (mounting on the body) or per-ISP sensors"),
    "body": ("service.tools.body", "print the body model a configuration makes: segments, joints, offsets"),
    "watch": ("service.tools.watch", "live view of joint angles, rates and validity"),
    "view": ("service.viewer", "live view in the browser: the body in 3D, joint angles, health"),
    "bridge": ("service.bridge", "frames to OSC over UDP: VMC for avatars (vmc) or plain OSC (osc)"),
    "kernels": ("service.tools.kernels", "which compiled kernels run; --build compiles them ahead of time"),
}


def main(argv: list[str] | None = None) -> int:
    from service.isptrackd import single_threaded_blas
    single_threaded_blas()               # (the simulator, the viewer and the rest: small matrices too)
    from service.systemd import setup_logging

    argv = sys.argv[1:] if argv is None else list(argv)
    chosen = next((a for a in argv if not a.startswith("-")), None)
    ap = argparse.ArgumentParser(prog="isptrack", description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name, (module, help_) in TOOLS.items():
        p = sub.add_parser(name, help=help_)
        if name == chosen:
            m = importlib.import_module(module)
            p.description = getattr(m, "DESCRIPTION", None)
            m.add_arguments(p)
            p.set_defaults(fn=m.run)
    args = ap.parse_args(argv)
    setup_logging("WARNING" if args.cmd != "sim" else "INFO")
    return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
