"""``isptrack kernels``: which compiled kernels run, and their ahead-of-time build (``isptrack kernels
--build``; ``make`` and ``deploy/install.sh`` run it).

numba compiles the kernels at run time (JIT), which costs the daemon about 100 MB of memory (numba's
compiler and LLVM stay loaded), a second at every start, executable memory (refused by systemd's
``MemoryDenyWriteExecute``), and a dispatch on every call. This builds the same functions once, ahead of
time, into a plain extension module next to ``isptrack/kernels/`` (``_aot_<tag>.<abi>.so``, numba.pycc). At run time
it needs numpy only: numba is not imported. ``tag`` is a hash of the kernels' sources and of numpy's
version, so a module built from other sources is never loaded (the loader falls back to the JIT, and says
why in ``kernels.status()``).

Each kernel is exported with the one signature it is called with. The build learns those signatures by
running the objects that call the kernels (trackers of every filter variant, the batch API, the gyro
prediction, the binary decoder) under the JIT first, and fails if a kernel was called with two (an argument passed with
another dtype or layout somewhere) or not at all. Building needs numba and a C compiler; it takes about
half a minute. Without ``--build`` the tool prints what runs (``aot``, ``jit`` or numpy, and why) and exits
0 only when the ahead-of-time module is loaded.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path


def _calls() -> None:
    """Call every kernel as the library does (under the JIT: each dispatcher records its signature)."""
    import numpy as np

    from isptrack import fusion
    from isptrack.body import SEGMENTS
    from isptrack.tracker import Tracker
    for method in ("zhu2004", "zhu2004_fading", "zhu2004_bias", "zhu2004_robust"):
        for loop_hz, correct_hz in ((100.0, None), (1000.0, 100.0)):
            Tracker(list(SEGMENTS), method=method, loop_hz=loop_hz, correct_hz=correct_hz, compiled=True).warm_up()
        n = 50
        gyr = np.zeros((n, 3))
        acc = np.tile([0.0, 0.0, 9.80665], (n, 1))
        mag = np.tile([0.0, 21.0, -45.0], (n, 1))
        fusion.estimate(gyr, acc, mag, 100.0, method=method)
        f = fusion.make_filter(method, 3, compiled=True)
        f.transition(np.zeros((3, 4, 3)), np.full((3, 4), 0.01), np.array([4, 2, 0]))
    t = Tracker(list(SEGMENTS), compiled=True)     # the knees' heading hold, a thigh's field disturbed
    t._mag_dist[list(SEGMENTS).index("thigh_r")] = 1.0
    t._turn_headings(t.filter.matrix(), np.full(len(SEGMENTS), 0.1))
    t.filter.turn_heading(np.full(len(SEGMENTS), 0.01))
    from isptrack import kernels  # a replay's tick (service.replay.ReplayFeeder.feed), with its types
    keys, cursor, end, counts = (np.arange(4, dtype=np.int64), np.zeros(2, dtype=np.int64),
                                 np.array([2, 4], dtype=np.int64), np.zeros(2, dtype=np.int64))
    K = kernels.replay_due(keys, np.array([0, 2], dtype=np.int64), 10, cursor, end, counts)
    kernels.replay_gather(np.zeros((4, 10)), cursor, counts, np.empty((2, K, 10)))
    from isptrack.body import BodyModel
    from isptrack.locomotion import Locomotion
    b = BodyModel(list(SEGMENTS), compiled=True)
    lo = Locomotion(b, compiled=True)
    lo.state.contact[:] = True
    pose = b.pose(np.tile(np.eye(3), (len(SEGMENTS), 1, 1)))
    lo.lock(pose.R_world_seg, pose.p_prox)
    from isptrack import messages  # a tick's frame (FramePacker.pack), as service.zapi packs it
    segs = list(SEGMENTS)
    fp = messages.FramePacker("b", segs, segs[1:], segs[:-1], segs[1:], contact=True, com=True, compiled=True)
    fp.pack(0, 0, 0, pose.quat, pose.p_prox, pose.p_dist, np.ones(len(segs), dtype=bool),
            np.zeros(len(segs), dtype=np.uint8), pose.joint_angle, pose.joint_axis, np.ones(len(segs) - 1, dtype=bool),
            pose.joint_limit, np.ones(2, dtype=bool), np.zeros(2), np.zeros(3))
    from isptrack.functional import AxisStats
    eye = np.tile(np.eye(3), (len(SEGMENTS), 1, 1))
    AxisStats(list(SEGMENTS), compiled=True).add_sensor(eye, eye, 0.02, np.ones(len(SEGMENTS), dtype=bool))
    from isptrack.align import ClockAligner
    c = ClockAligner(compiled=True)
    for k in range(20):         # 12 s of reads (a line fitted), one receive time a read (the usual case) ...
        c.update(np.arange(4, dtype=np.int64) * 1000 + k * 600_000, 1e9 + k * 6e8)
    c.update(np.arange(4, dtype=np.int64) * 1000 + 12_000_000, np.full(4, 13e9))     # ... and one a sample
    c.update_reads(np.arange(8, dtype=np.int64) * 1000 + 13_000_000, np.array([0, 4, 8]), np.array([14e9, 14.1e9]))
    from isptrack import protocol as P
    d = P.BinaryDecoder(compiled=True)
    d.feed(P.encode_info(P.Info(1, "BUILD", 1, 0, 100, *P.REFERENCE_LSB)) + P.encode_sample(1, 0, 0, (0,) * 3, (0,) * 3,
                                                                                          (0,) * 3))
    al = ClockAligner(compiled=True)       # the reading path's usual read (PortManager._read)
    for k in range(3):
        d.feed_rows(P.encode_samples(1, np.arange(1, 5) + 4 * k, (np.arange(1, 5) + 4 * k) * 10_000,
                                     np.zeros((4, 9), dtype=np.int64)), 1, al, 1e9 + k * 4e7)


def _build(out_dir: Path) -> Path:
    os.environ["ISPTRACK_AOT"] = "0"                 # this process must run the JIT dispatchers
    from isptrack import kernels
    if kernels.BACKEND != "jit":
        raise SystemExit(f"cannot build the kernels: numba is not usable here ({kernels.REASON})")
    from numba.pycc import CC
    _calls()
    name = kernels.aot_module_name()
    cc = CC(name)
    cc.output_dir = str(out_dir)
    cc.verbose = False
    for kname in kernels.KERNELS:
        disp = getattr(kernels, kname)
        sigs = list(disp.overloads.values())
        if not sigs:
            raise SystemExit(f"kernel {kname} was never called by the build: add its caller to _calls()")
        if len(sigs) != 1:
            raise SystemExit(f"kernel {kname} was called with {len(sigs)} signatures "
                             f"({[str(s.signature) for s in sigs]}): every call must pass the same types")
        cc.export(kname, sigs[0].signature)(disp.py_func)
    with tempfile.TemporaryDirectory() as tmp:      # pycc builds in the working directory's temp files
        cwd = os.getcwd()
        os.chdir(tmp)
        try:
            cc.compile()
        finally:
            os.chdir(cwd)
    built = [p for p in out_dir.glob(f"{name}.*") if p.suffix in (".so", ".pyd")]
    if not built:
        raise SystemExit(f"pycc built nothing in {out_dir}")
    for old in out_dir.glob("_aot_*"):              # modules of other sources: never loaded, so removed
        if not old.name.startswith(name + "."):
            old.unlink(missing_ok=True)
    return built[0]


DESCRIPTION = __doc__.split("\n\n")[1]


def add_arguments(p) -> None:
    p.add_argument("--build", action="store_true", help="build the ahead-of-time module (needs numba and a C compiler)")
    p.add_argument("--if-possible", action="store_true",
                   help="with --build: exit 0 with a note when it cannot be built (the JIT or numpy runs instead)")
    p.add_argument("--out", type=Path, default=None, help="where to write the module (default: the package's kernels)")


def _status() -> tuple[str, str]:
    """The backend and reason a fresh interpreter loads (this one may have loaded another)."""
    code = "from isptrack import kernels; print(kernels.BACKEND, kernels.REASON, sep='|')"
    r = subprocess.run([sys.executable, "-P", "-c", code], capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        return "error", r.stderr.strip().splitlines()[-1] if r.stderr.strip() else "?"
    backend, _, reason = r.stdout.strip().partition("|")
    return backend, reason


def run(args) -> int:
    from isptrack import kernels
    out = args.out or Path(kernels.__file__).resolve().parent
    backend, reason = _status()
    if not args.build:
        print({"aot": "compiled ahead of time", "jit": "compiled at run time (numba JIT)"}.get(backend, "numpy")
              + (f" ({reason})" if reason else ""))
        return 0 if backend == "aot" else 1
    if backend == "aot" and args.out is None:
        print("isptrack kernels: up to date")
        return 0
    cmd = [sys.executable, "-P", "-m", "service.tools.kernels", str(out)]
    if args.if_possible:
        cmd.append("--if-possible")
    return subprocess.run(cmd, env=dict(os.environ, ISPTRACK_AOT="0")).returncode


def _main(argv: list[str]) -> int:
    """The build itself, in a process of its own that runs the JIT (``run`` starts it)."""
    out, if_possible = Path(argv[0]), "--if-possible" in argv[1:]
    try:
        path = _build(out)
    except (SystemExit, Exception) as e:  # noqa: BLE001 - any failure of the toolchain is reported whole
        msg = e.code if isinstance(e, SystemExit) else f"{type(e).__name__}: {e}"
        print(f"isptrack kernels: not built: {msg}", file=sys.stderr)
        return 0 if if_possible else 1
    print(f"isptrack kernels: built {path}")
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))
