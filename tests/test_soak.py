"""The soak (bench/soak.py) for 15 s: the daemon, its I/O process, ptys written by the soak, consumers in
their own processes, under random faults (unplugs, swaps, garbage, kill -9 of the I/O process, record
start and stop, calibration queries, a full tmpfs where it may mount one), its invariants checked all the
while. The 30-minute run is `python bench/soak.py`."""

import subprocess
import sys
import warnings

import pytest

from tests.conftest import ROOT

# timing-sensitive (real-time streams, recovery times): run in one worker after the others (Makefile)
pytestmark = pytest.mark.serial


def test_a_short_soak_keeps_every_invariant():
    # bytes, decoded leniently: a stray binary write (once seen, starting 0xa5, an ISP frame's first byte)
    # must not fail the soak's report; the soak says where it came from when it is the daemon's
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "soak.py"), "--minutes", "0.25", "--every", "0.6",
                        "--seed", "3"], capture_output=True, timeout=400, cwd=ROOT)
    r.stdout, r.stderr = (x.decode("utf-8", "backslashreplace") for x in (r.stdout, r.stderr))
    for ln in r.stdout.splitlines():
        if ln.startswith("NOTE:"):
            warnings.warn(ln, stacklevel=1)
    assert r.returncode == 0 and "PASS" in r.stdout, r.stdout[-3000:] + r.stderr[-2000:]
    injected = {ln.split()[0]: int(ln.split()[1]) for ln in r.stdout.splitlines()[2:] if ln.split()[1:2] and
                ln.split()[1].isdigit()}
    assert sum(injected.values()) >= 10, r.stdout
