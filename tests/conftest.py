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
