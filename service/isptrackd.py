"""The ``isptrackd`` command. It imports nothing heavy before it looks at its arguments: a fast replay's
read-ahead process (service.replay_reader) is started first, so that its interpreter and imports run beside
the daemon's own (some 0.2 s of a replay's start) instead of after them. Everything else is
:func:`service.daemon.main`."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
from typing import NamedTuple

SOCKET_BYTES = 1 << 20      # the chunks' socket's buffers (where the system allows as much)


def single_threaded_blas() -> None:
    """One thread for numpy's OpenBLAS in this process and the processes it starts (the I/O process, a
    replay's reading process), unless the environment says otherwise; before numpy is imported.

    Every matrix here is 3 x 3 to 9 x 9: BLAS's threads never have work. But OpenBLAS starts one per core at
    numpy's import, and each spins (sched_yield) for some 0.1 s of a core before it sleeps: on two cores
    the daemon's and its reading process's spinners took the core the other process needed. A fast replay
    started in 0.17 s instead of 0.22 s, with 0.20 s of CPU instead of 0.31 (docs/daemon.md)."""
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


class Reader(NamedTuple):
    """A started read-ahead process and the daemon's end of the socket its chunks come down."""
    proc: subprocess.Popen
    sock: socket.socket


def start_reader() -> Reader:
    """The read-ahead process of a fast replay, waiting for its set-up on stdin (service.replay_reader). Its
    stdout is one end of a stream socket pair, not a pipe: its buffers hold the next chunk while the loop
    works through the last, and the loop takes it whole with one ``recv(MSG_WAITALL)`` (a pipe's reads took
    the interpreter lock at each part of a chunk the process had written). Never numba (as the
    I/O process): the ahead-of-time kernels, else numpy, whose clock alignment is the compiled one's bit for
    bit (tests/test_kernels.py)."""
    ours, theirs = socket.socketpair(socket.AF_UNIX, socket.SOCK_STREAM)
    for s, opt in ((ours, socket.SO_RCVBUF), (theirs, socket.SO_SNDBUF)):
        try:
            s.setsockopt(socket.SOL_SOCKET, opt, SOCKET_BYTES)
        except OSError:
            pass
    try:
        proc = subprocess.Popen([sys.executable, "-m", "service.replay_reader"], stdin=subprocess.PIPE,
                                stdout=theirs, env=dict(os.environ, ISPTRACK_NUMBA="0"))
    except BaseException:
        ours.close()
        raise
    finally:
        theirs.close()
    return Reader(proc, ours)


def no_openssl_hashing() -> None:
    """Keep OpenSSL's libcrypto out of the daemon: its 3.3 MB are resident in every process that loads it,
    and nothing here hashes with it. pydantic imports ``secrets``, whose ``hmac`` imports ``hashlib``, which
    loads ``_hashlib`` (OpenSSL's bindings) when it can; without it, ``hashlib`` and ``hmac`` use Python's own
    implementations (md5, sha1, sha2, sha3, blake2), as on a build without OpenSSL. zenoh's TLS is its own
    (rustls, in its extension), and no certificate goes through Python's ``ssl``. Before any import of
    ``hashlib``; not where it is imported already."""
    if "hashlib" not in sys.modules and "_hashlib" not in sys.modules:
        sys.modules["_hashlib"] = None       # an import of it then fails: hashlib's and hmac's fallback


def _fast_replay(argv: list[str]) -> bool:
    return "--fast" in argv and any(a == "--replay" or a.startswith("--replay=") for a in argv)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    single_threaded_blas()
    no_openssl_hashing()
    reader = start_reader() if _fast_replay(argv) else None
    try:
        from service.daemon import main as daemon_main
        return daemon_main(argv, reader=reader)
    finally:
        if reader is not None and reader.proc.poll() is None:     # not taken (a bad argument or configuration)
            reader.proc.kill()
            reader.proc.wait()
            reader.sock.close()


if __name__ == "__main__":
    sys.exit(main())
