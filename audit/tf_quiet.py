"""Import TensorFlow with its C++ start-up chatter hidden."""

from __future__ import annotations

import os
import sys


def import_tensorflow():
    """Import and return TensorFlow, muting what it writes to fd 2 while loading.

    absl, oneDNN and the CUDA stubs print to file descriptor 2 before any
    setting can stop them, drowning the one-line messages users need. Python
    exceptions still propagate. ``--debug`` (WASTE_AUDIT_DEBUG=1) shows it all.
    """
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "3")
    if "tensorflow" in sys.modules or os.environ.get("WASTE_AUDIT_DEBUG"):
        import tensorflow

        return tensorflow
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), 2)
            import tensorflow
    finally:
        os.dup2(saved, 2)
        os.close(saved)
    return tensorflow
