"""Compiled per-tick kernels, with the numpy code they replace kept as their reference.

At 15 segments every numpy call costs about a microsecond of interpreter overhead whatever it computes,
and one tick of the daemon makes some 130 of them, a Kalman step another 100. The steps that make most
of them are compiled here with numba (an optional dependency: ``pip install 'isptrack[jit]'``), one call each:

- :func:`zhu_orientation`: the [g; H] filter's orientation propagated to the tick's instant
  (``Zhu2004.matrix``: transitions, then TRIAD), and :func:`zhu_tick_orientation`, the same with the
  tick's validity, mount calibration and calibration window around it (``Tracker.tick``);
- :func:`chain_transitions`: the gyro prediction over held samples (``Zhu2004.transition``);
- :func:`pose`: quaternions, joint rotations, axis-angle pairs, swing/twist, limits and forward
  kinematics of the body (``BodyModel.pose``);
- :func:`zhu_step` and :func:`zhu_gather`: the Kalman step of every [g; H] filter variant
  (``Zhu2004._step``) and the gathering of several samples into one step (``Zhu2004.update_many``), and
  :func:`zhu_update`, the two in one call from the tracker's rows (``Zhu2004.update_rows``);
- :func:`feet_scan`, :func:`watch_step` and :func:`field_watch`: the tracker's scans of a tick's samples,
  for contacts (``Tracker._foot_energy``), for a lost track (``Tracker._watch``, with its bookkeeping up to
  its 20 ms gate) and for disturbed fields
  (``Tracker._hold_heading``), and :func:`heading_turns` and :func:`zhu_turn_heading`, the knees' heading
  hold (``Tracker._turn_headings``, ``Zhu2004.turn_heading``);
- :func:`axis_add`: a tick's share of the functional calibration's joint statistics (``AxisStats.add``);
- :func:`loco_update` and :func:`foot_lock`: a tick of contacts, floors and the root's travel
  (``Locomotion._update``) and the foot lock's two-bone IK of both legs (``Locomotion.lock``), and
  :func:`com`, the pose's centre of mass (``Locomotion.com``);
- :func:`isp_scan`: the binary wire protocol's frame scan and per-sample checks
  (``BinaryDecoder._scan`` and ``_Tracker.convert``), on the reading thread's path;
- :func:`align_feed`, :func:`align_map` and :func:`envelope_line`: the clock alignment's per-sample loops
  (``ClockAligner._scan`` and ``_map``) and its line fit (``lower_envelope_line``), on the same path, and
  :func:`align_reads`, a replay's reads of one device in one call (``ClockAligner.update_reads``);
- :func:`read_rows`: a usual read in one call (the scan, the clock, the rows: ``PortManager._read``'s
  three steps), and :func:`replay_due` and :func:`replay_gather`, a replay's due rows taken each tick
  (``ReplayFeeder.feed``);
- :func:`frame_fill`: a tick's frame written into its msgpack template (``FramePacker.pack``).

Each is the numpy reference's arithmetic written out per segment, in a module named after the one it
mirrors (``kernels.rotations``, ``kernels.zhu2004``, ``kernels.body``, ``kernels.tracker``, ``kernels.locomotion``,
``kernels.functional``, ``kernels.protocol``, ``kernels.align``, ``kernels.reading``, ``kernels.messages``); the
tests hold the two to 1e-12, over every tunable of the filter.
Three ways to run them, chosen once at import (:data:`BACKEND`):

- ``"aot"``: compiled ahead of time into an extension module next to these files (``isptrack kernels
  --build``, which ``make`` and ``deploy/install.sh`` run; service/tools/kernels.py). It needs numpy only:
  numba is not imported, so the process saves about 100 MB and a second at start, calls cost no dispatch,
  and no memory is made executable (it runs under systemd's ``MemoryDenyWriteExecute``). Its name carries
  a hash of these sources and of numpy's version (:func:`aot_module_name`): a module built from other
  sources is never loaded.
- ``"jit"``: numba compiles them at first use (about a second each) and caches them on disk next to these
  files or in ``NUMBA_CACHE_DIR``; numba checks at import that memory may be made executable.
- ``None``: the numpy reference (numba missing or refused, or ``ISPTRACK_JIT=0``).

``ISPTRACK_AOT=0`` skips the ahead-of-time module (the JIT then runs); ``ISPTRACK_NUMBA=0`` never imports
numba (the ahead-of-time module, else numpy: the I/O process, whose decoder is a kernel, runs so).
:data:`ENABLED` says whether compiled kernels are used, :func:`status` which and why not. Each object (filter,
body model, tracker) chooses once, when it is made: its ``compiled`` argument, by default ``ENABLED`` at that
moment, so a test may build one of each.
"""

from __future__ import annotations

import os

import numpy as np

_OFF = ("0", "no", "false", "off")
#: the kernels, by name: the functions this package exports (every backend has each)
KERNELS = ("pose", "queue_push", "queue_take", "chain_transitions", "zhu_batch", "zhu_gather", "zhu_orientation",
           "zhu_step", "isp_scan", "align_feed", "align_map", "envelope_line", "feet_scan", "field_watch",
           "foot_lock", "loco_update", "axis_add", "read_rows", "zhu_update", "align_reads", "heading_turns",
           "zhu_turn_heading", "replay_due", "replay_gather",
           "zhu_tick_orientation", "com", "watch_step", "frame_fill")
_SOURCES = ("align.py", "body.py", "functional.py", "locomotion.py", "messages.py", "protocol.py", "reading.py",
            "rotations.py", "tracker.py", "zhu2004.py")


def aot_module_name() -> str:
    """The ahead-of-time module these sources make, with this numpy: ``_aot_<16 hex digits>``, a CRC-32 and
    an Adler-32 of numpy's version and the sources. (zlib's, not hashlib's: hashlib loads OpenSSL's
    libcrypto, 3.3 MB of resident memory in every process that imports the kernels, the I/O process and
    its spare too; a tag against stale builds needs no cryptographic hash.)"""
    import zlib
    data = [np.__version__.encode()]
    here = os.path.dirname(os.path.abspath(__file__))
    for name in _SOURCES:
        with open(os.path.join(here, name), "rb") as f:
            data.append(f.read())
    blob = b"\0".join(data)
    return f"_aot_{zlib.crc32(blob):08x}{zlib.adler32(blob):08x}"


def _load_aot():
    """(module, None), or (None, why not)."""
    import glob
    import importlib
    name = aot_module_name()
    try:
        return importlib.import_module(f"{__name__}.{name}"), None
    except ImportError as e:
        here = os.path.dirname(os.path.abspath(__file__))
        if not glob.glob(os.path.join(here, name + ".*")):
            built = glob.glob(os.path.join(here, "_aot_*"))
            return None, ("built from other sources: run isptrack kernels --build" if built else
                          "not built ahead of time (isptrack kernels --build)")
        return None, f"ahead-of-time module unusable: {e}"


REASON = ""
numba = None
BACKEND: str | None = None
_aot = None
if os.environ.get("ISPTRACK_JIT", "1").lower() in _OFF:
    REASON = "disabled by ISPTRACK_JIT"
else:
    aot_why = "skipped (ISPTRACK_AOT=0)"
    if os.environ.get("ISPTRACK_AOT", "1").lower() not in _OFF:
        _aot, aot_why = _load_aot()
    if _aot is not None:
        BACKEND = "aot"
    else:
        try:
            if os.environ.get("ISPTRACK_NUMBA", "1").lower() in _OFF:
                raise ImportError("ISPTRACK_NUMBA=0")
            import numba
            BACKEND = "jit"
            REASON = f"ahead-of-time module {aot_why}"
        except ImportError as e:            # the numpy reference runs instead
            REASON = (f"numba is not imported ({e})" if "ISPTRACK_NUMBA" in str(e) else
                      "numba is not installed (pip install 'isptrack[jit]')") + f"; ahead-of-time module {aot_why}"
        except OSError as e:           # numba checks at import that it may make memory executable
            REASON = (f"no executable memory for compiled code (systemd's MemoryDenyWriteExecute?): "
                      f"{e.strerror or e}; ahead-of-time module {aot_why}")

ENABLED = BACKEND is not None
_EPS = 1e-12


def describe(st: dict) -> str:
    """One line for the log, from a :func:`status` (``isptrack health`` prints the same from a report)."""
    if st.get("backend") == "aot":
        return "compiled ahead of time"
    if st.get("compiled"):
        return f"compiled at run time (numba {st.get('numba')}; {st.get('reason')})"
    return f"numpy ({st.get('reason') or 'unknown'})"


def status() -> dict:
    """For health reports: whether compiled kernels run, which (``backend``), and why not the better one."""
    return {"compiled": ENABLED, "backend": BACKEND, "numba": getattr(numba, "__version__", None),
            "reason": REASON or None}


def use(compiled: bool | None = None) -> bool:
    """Whether an object being made runs the compiled kernels: ``compiled`` if given (never where numba
    cannot run), else :data:`ENABLED` now."""
    return ENABLED if compiled is None else bool(compiled) and ENABLED


def arg(a, dtype=np.float64) -> np.ndarray:
    """An array argument for a kernel: C-contiguous, writeable, aligned, of ``dtype``. numba compiles one version
    per layout, so a strided or read-only view would cost a compilation at its first use (seconds, in the
    middle of the loop); this copies such views, which are small. The usual case, an array that is all of
    that already, is checked first (np.require alone costs 0.8 us a call, a dozen calls a tick)."""
    if type(a) is np.ndarray and a.dtype == dtype:
        fl = a.flags
        if fl.c_contiguous and fl.writeable and fl.aligned:
            return a
    return np.require(a, dtype, ["C", "W", "A"])


def _jit(f):
    if numba is None:
        return f
    try:
        return numba.njit(cache=True, nogil=True)(f)
    except RuntimeError:           # no writable cache location: compile at every start instead
        return numba.njit(cache=False, nogil=True)(f)


# the kernels: the ahead-of-time module's functions when it is loaded (the Python sources of the kernels are
# then not imported at all: some 25 ms less at every process's start), else the functions of the modules
# they mirror: imported now for the JIT (after _jit, which they use), and at first use for numpy's (whose
# objects never call them: the numpy-only daemon and its I/O process do without their code and time)
_HOME = {"align_feed": "align", "align_map": "align", "align_reads": "align", "envelope_line": "align", "pose": "body",
         "axis_add": "functional", "com": "locomotion", "foot_lock": "locomotion", "loco_update": "locomotion",
         "frame_fill": "messages", "isp_scan": "protocol", "read_rows": "reading", "replay_due": "reading",
         "replay_gather": "reading", "feet_scan": "tracker", "field_watch": "tracker", "heading_turns": "tracker",
         "watch_step": "tracker", "queue_push": "tracker", "queue_take": "tracker", "chain_transitions": "zhu2004",
         "zhu_batch": "zhu2004", "zhu_gather": "zhu2004", "zhu_step": "zhu2004", "zhu_orientation": "zhu2004",
         "zhu_tick_orientation": "zhu2004", "zhu_turn_heading": "zhu2004", "zhu_update": "zhu2004"}


def _kernel(name: str):
    import importlib
    return getattr(importlib.import_module(f"{__name__}.{_HOME[name]}"), name)


if _aot is not None:
    globals().update({_n: getattr(_aot, _n) for _n in KERNELS})
elif numba is not None:
    globals().update({_n: _kernel(_n) for _n in KERNELS})
else:
    def __getattr__(name: str):
        """A kernel's Python function, imported at its first use (the numpy backend: tests and references)."""
        if name in _HOME:
            f = globals()[name] = _kernel(name)
            return f
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = ["ENABLED", "BACKEND", "REASON", "KERNELS", "status", "describe", "use", "arg", "aot_module_name", *KERNELS]
