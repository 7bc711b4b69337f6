"""Compiled per-tick kernels, with the numpy code they replace kept as their reference.

At 15 segments every numpy call costs about a microsecond of interpreter overhead whatever it computes,
and one tick of the daemon makes some 130 of them, a Kalman step another 100. The steps that make most
of them are compiled here with numba (an optional dependency: ``pip install 'isptrack[jit]'``), one call each:

- :func:`zhu_orientation`: the [g; H] filter's orientation propagated to the tick's instant
  (``Zhu2004.matrix``: transitions, then TRIAD);
- :func:`chain_transitions`: the gyro prediction over held samples (``Zhu2004.transition``);
- :func:`pose`: quaternions, joint rotations, axis-angle pairs, swing/twist, limits and forward
  kinematics of the body (``BodyModel.pose``);
- :func:`zhu_step` and :func:`zhu_gather`: the Kalman step of every [g; H] filter variant
  (``Zhu2004._step``) and the gathering of several samples into one step (``Zhu2004.update_many``).

Each is the numpy reference's arithmetic written out per segment, in a module named after the one it
mirrors (``kernels.rotations``, ``kernels.zhu2004``, ``kernels.body``, ``kernels.tracker``); the tests hold
the two to 1e-12, over every tunable of the filter.
``ENABLED`` says whether the compiled kernels are used: numba is installed, ``ISPTRACK_JIT`` is not
``0``, memory may be made executable (not under systemd's ``MemoryDenyWriteExecute``: numba checks at
import, see docs/deployment.md). :func:`status` says why not. Each object (filter, body model,
tracker) chooses once, when it is made: its ``compiled`` argument, by default ``ENABLED`` at that moment,
so a test may build one of each. Functions compile on first use (about a second each) and are cached on
disk next to these files or in ``NUMBA_CACHE_DIR``.
"""

from __future__ import annotations

import os

import numpy as np

REASON = ""
numba = None
if os.environ.get("ISPTRACK_JIT", "1").lower() in ("0", "no", "false", "off"):
    REASON = "disabled by ISPTRACK_JIT"
else:
    try:
        import numba
    except ImportError:            # the numpy reference runs instead
        REASON = "numba is not installed (pip install 'isptrack[jit]')"
    except OSError as e:           # numba checks at import that it may make memory executable
        REASON = f"no executable memory for compiled code (systemd's MemoryDenyWriteExecute?): {e.strerror or e}"

ENABLED = numba is not None
_EPS = 1e-12


def status() -> dict:
    """For health reports: whether the compiled kernels run, and why not."""
    return {"compiled": ENABLED, "numba": getattr(numba, "__version__", None), "reason": REASON or None}


def use(compiled: bool | None = None) -> bool:
    """Whether an object being made runs the compiled kernels: ``compiled`` if given (never where numba
    cannot run), else :data:`ENABLED` now."""
    return ENABLED if compiled is None else bool(compiled) and numba is not None


def arg(a, dtype=np.float64) -> np.ndarray:
    """An array argument for a kernel: C-contiguous, writeable, of ``dtype``. numba compiles one version
    per layout, so a strided or read-only view would cost a compilation at its first use (seconds, in the
    middle of the loop); this copies such views, which are small."""
    return np.require(a, dtype, ["C", "W"])


def _jit(f):
    if numba is None:
        return f
    try:
        return numba.njit(cache=True, nogil=True)(f)
    except RuntimeError:           # no writable cache location: compile at every start instead
        return numba.njit(cache=False, nogil=True)(f)


# the kernels, by the module they mirror (imported after _jit, which they use)
from isptrack.kernels.body import pose  # noqa: E402
from isptrack.kernels.tracker import queue_push, queue_take  # noqa: E402
from isptrack.kernels.zhu2004 import chain_transitions, zhu_batch, zhu_gather, zhu_orientation, zhu_step  # noqa: E402

__all__ = ["ENABLED", "REASON", "status", "use", "arg", "pose", "queue_push", "queue_take", "chain_transitions",
           "zhu_batch", "zhu_gather", "zhu_orientation", "zhu_step"]
