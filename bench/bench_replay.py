"""Offline speed of `isptrackd --replay FILE --fast` (#20 item 6: >= 50x real time for 15 packs at 1 kHz).

Records a raw recording of 15 simulated ISPs at 1 kHz as users make one (a separate `isptrack sim` on
pseudo-terminals, the daemon at 240 Hz with `[record] enabled = true`, `--record-s` seconds), or takes
`--recording FILE`, then replays it with `--fast --frames-out` at loop rates of 240 and 100 Hz, each
`--rounds` times, and prints the wall time of each (the process's, start included), its start alone (a
replay of the recording's first half second), and the real-time factor with and without the start.
``--base DIR`` replays the same file with the release checked out at DIR too, alternately (the same-run
baseline), and says whether its frames are byte-identical to this tree's. Each tree's sources are
byte-compiled first, as an installed service's are (pip compiles what it installs): where
PYTHONDONTWRITEBYTECODE is set, a start would otherwise compile them again, some 0.1 s of it.
"""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from isptrack import recording
from isptrack.body import SEGMENTS

BIN = Path(sys.executable).parent


def write_cfg(path: Path, ports: Path, rate_hz: float, record: bool) -> Path:
    lines = ['subject = "b"', "[loop]", f"rate_hz = {rate_hz}", "[zenoh]", 'mode = "peer"', "listen = []",
             "[calibration]", "on_start = false", "[record]", f"enabled = {str(record).lower()}"]
    for s in SEGMENTS:
        lines += ["[[isp]]", f'segment = "{s}"', f'port = "{ports}/{s}"', "baud = 921600"]
    path.write_text("\n".join(lines) + "\n")
    return path


def make_recording(tmp: Path, seconds: float) -> Path:
    sim = subprocess.Popen([str(BIN / "isptrack"), "sim", "--dir", str(tmp / "ports"), "--rate", "1000",
                            "--motion", "walk"], stderr=subprocess.DEVNULL)
    try:
        while not all((tmp / "ports" / s).exists() for s in SEGMENTS):
            time.sleep(0.05)
        cfg = write_cfg(tmp / "record.toml", tmp / "ports", 240, True)
        d = subprocess.Popen([str(BIN / "isptrackd"), "--config", str(cfg), "--log-level", "WARNING"],
                             env=dict(os.environ, STATE_DIRECTORY=str(tmp / "state")), stderr=subprocess.DEVNULL)
        time.sleep(seconds + 2.0)
        d.send_signal(signal.SIGTERM)
        d.wait(30)
    finally:
        sim.terminate()
        sim.wait(10)
    return sorted((tmp / "state" / "recordings").glob("*.isprec"))[0]


def span_s(path: Path) -> tuple[float, int]:
    """The recording's span of receive times (s) and its samples."""
    lo = hi = None
    n = 0
    with open(path, "rb") as f:
        for r in recording.read(f):
            if r.get("k") == "s":
                lo = r["rx"] if lo is None else min(lo, r["rx"])
                hi = r["rx"] if hi is None else max(hi, r["rx"])
                n += len(r["t_us"])
    return (hi - lo) / 1e9, n


def compile_tree(root: Path) -> None:
    """The tree's bytecode, as pip writes it when it installs the package."""
    subprocess.run([sys.executable, "-m", "compileall", "-q", "-j", "0", str(root / "isptrack"), str(root / "service")],
                   check=True, stdout=subprocess.DEVNULL)


def replay(base: Path | None, rec: Path, cfg: Path, out: Path, state: Path) -> float:
    env = dict(os.environ, STATE_DIRECTORY=str(state))
    if base is None:
        cmd = [str(BIN / "isptrackd")]
    else:
        cmd = ([sys.executable, "-m", "service.isptrackd"] if (base / "service" / "isptrackd.py").exists() else
               [sys.executable, "-c", "from service.daemon import main; main()"])     # (releases before it)
        env["PYTHONPATH"] = str(base)
    t = time.monotonic()
    subprocess.run(cmd + ["--replay", str(rec), "--fast", "--config", str(cfg), "--frames-out", str(out),
                          "--log-level", "WARNING"], env=env, check=True, cwd=str(base) if base else None,
                   stderr=subprocess.DEVNULL)
    return time.monotonic() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--recording", type=Path, help="replay this raw recording instead of making one")
    ap.add_argument("--record-s", type=float, default=30.0, help="the recording's length when making one")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--base", type=Path, help="a checkout of the previous release: the same replays, alternately")
    a = ap.parse_args()
    print(__doc__.strip().splitlines()[0])
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        rec = a.recording or make_recording(tmp, a.record_s)
        span, n = span_s(rec)
        short = tmp / "start.isprec"          # the start alone: the header and about half a second of records
        with open(rec, "rb") as f:
            short.write_bytes(f.read(max(1, int(rec.stat().st_size * 0.5 / max(span, 0.5)))))
        print(f"recording: {span:.1f} s, {n} samples ({n / max(span, 1e-9):.0f} a second)")
        print(f"{'tree':>6} {'loop':>5} | {'wall s':>7} {'start s':>7} | {'x real time':>11} {'x without start':>15}"
              f" | frames")
        trees = [("this", None)] + ([("base", a.base)] if a.base else [])
        for _, root in trees:
            compile_tree(root or Path(__file__).resolve().parent.parent)
        for hz in (240, 100):
            cfg = write_cfg(tmp / f"replay{hz}.toml", tmp / "ports", hz, False)
            outs: dict[str, bytes] = {}
            for _ in range(a.rounds):
                for name, base in trees:
                    out = tmp / f"{name}{hz}.bin"
                    wall = replay(base, rec, cfg, out, tmp / "replay-state")
                    start = replay(base, short, cfg, tmp / "short.bin", tmp / "replay-state")
                    data = out.read_bytes()
                    same = "" if name == "this" else ("identical to this tree's" if data == outs.get("this")
                                                      else "differ from this tree's")
                    if name == "this" and "this" in outs and outs["this"] != data:
                        same = "differ between rounds!"
                    outs[name] = data
                    print(f"{name:>6} {hz:>5} | {wall:7.2f} {start:7.2f} | {span / wall:11.1f} "
                          f"{span / max(wall - start, 1e-9):15.1f} | {same}")


if __name__ == "__main__":
    main()
