"""Import TensorFlow and PyBullet with their C-level start-up chatter hidden."""

from __future__ import annotations

import contextlib
import importlib
import os
import sys
import threading
from collections.abc import Iterator

_LOCK = threading.RLock()


@contextlib.contextmanager
def _silenced(fds: tuple[int, ...]) -> Iterator[None]:
    """File descriptors ``fds`` point at /dev/null inside the block (unless
    WASTE_AUDIT_DEBUG=1). Serialised, since the redirection is process-wide; Python
    exceptions still propagate."""
    if os.environ.get("WASTE_AUDIT_DEBUG"):
        yield
        return
    with _LOCK:
        sys.stdout.flush()
        sys.stderr.flush()
        saved = {fd: os.dup(fd) for fd in fds}
        try:
            with open(os.devnull, "w") as devnull:
                for fd in fds:
                    os.dup2(devnull.fileno(), fd)
                yield
        finally:
            for fd, copy in saved.items():
                os.dup2(copy, fd)
                os.close(copy)


def quiet_call(fn, *args, fds: tuple[int, ...] = (2,), **kwargs):
    """``fn(*args, **kwargs)`` with file descriptors ``fds`` silenced: for C code that
    prints as it starts (LiteRT's "INFO: Created TensorFlow Lite XNNPACK delegate" when
    an interpreter allocates)."""
    with _silenced(fds):
        return fn(*args, **kwargs)


def quiet_import(name: str, fds: tuple[int, ...] = (1, 2)):
    """Import module ``name`` while file descriptors ``fds`` are silenced.

    TensorFlow (absl, oneDNN, CUDA stubs) and PyBullet ("pybullet build time")
    print from C before any setting can stop them, drowning the one-line
    messages users need and polluting stdout. ``audit --debug`` shows everything.
    """
    if name in sys.modules:
        return sys.modules[name]
    with _silenced(fds):
        return importlib.import_module(name)


def import_tensorflow():
    """Import and return TensorFlow quietly."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    return quiet_import("tensorflow")
