import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent


def tool(name: str) -> str:
    """Path of a console script installed beside the running interpreter."""
    p = BIN / name
    return str(p) if p.exists() else name


@pytest.fixture
def clean_env(tmp_path):
    env = dict(os.environ)
    env["STATE_DIRECTORY"] = str(tmp_path / "state")
    env.pop("NOTIFY_SOCKET", None)
    return env


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels():
    """Compile isptrack's kernels once, into their on-disk cache, before any test starts a daemon: its
    own warm-up then loads them instead of compiling (seconds on a fresh clone)."""
    from isptrack.body import SEGMENTS
    from isptrack.fusion import METHODS
    from isptrack.tracker import Tracker
    for method in METHODS:
        Tracker(list(SEGMENTS), method, loop_hz=1000.0, correct_hz=100.0).warm_up()
        Tracker(list(SEGMENTS), method, loop_hz=100.0).warm_up()
