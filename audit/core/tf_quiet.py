"""Import TensorFlow and PyBullet with their C-level start-up chatter hidden."""

from __future__ import annotations

import importlib
import os
import sys
import threading

_LOCK = threading.RLock()


def quiet_call(fn, *args, fds: tuple[int, ...] = (2,), **kwargs):
    """``fn(*args, **kwargs)`` with file descriptors ``fds`` pointing at /dev/null: for C
    code that prints as it starts (LiteRT's "INFO: Created TensorFlow Lite XNNPACK
    delegate" when an interpreter allocates). Serialised, since the redirection is
    process-wide; WASTE_AUDIT_DEBUG=1 shows everything."""
    if os.environ.get("WASTE_AUDIT_DEBUG"):
        return fn(*args, **kwargs)
    with _LOCK:
        sys.stderr.flush()
        saved = {fd: os.dup(fd) for fd in fds}
        try:
            with open(os.devnull, "w") as devnull:
                for fd in fds:
                    os.dup2(devnull.fileno(), fd)
                return fn(*args, **kwargs)
        finally:
            for fd, copy in saved.items():
                os.dup2(copy, fd)
                os.close(copy)


def quiet_import(name: str, fds: tuple[int, ...] = (1, 2)):
    """Import module ``name`` while file descriptors ``fds`` point at /dev/null.

    TensorFlow (absl, oneDNN, CUDA stubs) and PyBullet ("pybullet build time")
    print from C before any setting can stop them, drowning the one-line
    messages users need and polluting stdout. Python exceptions still
    propagate. WASTE_AUDIT_DEBUG=1 (``audit --debug``) shows everything.
    """
    if name in sys.modules or os.environ.get("WASTE_AUDIT_DEBUG"):
        return importlib.import_module(name)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = {fd: os.dup(fd) for fd in fds}
    try:
        with open(os.devnull, "w") as devnull:
            for fd in fds:
                os.dup2(devnull.fileno(), fd)
            return importlib.import_module(name)
    finally:
        for fd, copy in saved.items():
            os.dup2(copy, fd)
            os.close(copy)


def import_tensorflow():
    """Import and return TensorFlow quietly."""
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    return quiet_import("tensorflow")
