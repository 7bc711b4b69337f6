"""One read of the reading path, as the I/O process makes some 1,900 a second at 15 ISPs x 1 kHz: a port's
bytes (8 SAMPLE frames: a 1 kHz ISP read every 8 ms) read from a real pipe, decoded, clock-aligned, made
rows and handed to the I/O process's cycle store (``PortManager._read``). Prints microseconds per read,
best of three runs of 6,000, with the compiled kernels and with numpy only (a second process with
ISPTRACK_JIT=0) in the same run. What the daemon pays is more: its caches are shared with the loop, the
simulator and the consumers (docs/daemon.md: the I/O process's CPU in bench_daemon.py).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time

import numpy as np


def per_read_us(reads: int = 18000) -> float:
    from isptrack import protocol as P
    from isptrack.config import IspConfig
    from service.ioproc import _CycleStore
    from service.ports import PortManager
    pm = PortManager([IspConfig(segment="head", port="/dev/null-bench", baud=921600)], segments=["head"])
    pm.store = _CycleStore(["head"])
    p = pm.ports[0]
    r, w = os.pipe()
    os.set_blocking(r, False)
    p.fd = r
    rng = np.random.default_rng(0)
    chunks = [P.encode_samples(0, np.arange(k * 8, k * 8 + 8), np.arange(k * 8, k * 8 + 8) * 1000,
                               rng.integers(-3000, 3000, (8, 9))) for k in range(reads)]
    os.write(w, P.encode_info(P.Info(0, "BENCH", 1, 0, 1000, *P.REFERENCE_LSB)))
    pm._read(p, 1)
    best, per = np.inf, reads // 3
    for rep in range(3):
        spent = 0
        for k in range(rep * per, (rep + 1) * per):
            os.write(w, chunks[k])
            t0 = time.perf_counter_ns()
            pm._read(p, 10**9 + k * 8_000_000 + 500_000)
            spent += time.perf_counter_ns() - t0
            pm.store.rows[0].clear()
        best = min(best, spent / per / 1e3)
    assert list(p.devices.values())[0].samples == 8 * reads
    return best


def main():
    if "--one" in sys.argv[1:]:
        print(f"{per_read_us():.2f}")
        return
    from isptrack import kernels
    print(__doc__.strip().splitlines()[0])
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, PYTHONPATH=here + os.pathsep + os.environ.get("PYTHONPATH", ""))
    out = {}
    for label, extra in (("compiled", {}), ("numpy", {"ISPTRACK_JIT": "0"})):
        if label == "compiled" and not kernels.ENABLED:
            continue
        r = subprocess.run([sys.executable, __file__, "--one"], capture_output=True, text=True,
                           env=dict(env, **extra), timeout=300)
        out[label] = float(r.stdout.strip().splitlines()[-1]) if r.returncode == 0 else float("nan")
    for label, us in out.items():
        print(f"  {label:<9} {us:7.2f} us a read   {1875 * us / 1e4:5.2f} % of a core at 15 ISPs x 1 kHz "
              f"(1,875 reads/s)")


if __name__ == "__main__":
    main()
