"""Progress bars on stderr that ``--quiet`` (or a non-terminal) silences."""

from __future__ import annotations

import sys
from contextlib import contextmanager


@contextmanager
def bar(total: int, desc: str, quiet: bool, unit: str = "img"):
    """Yield ``advance(n)``; draws a tqdm bar unless ``quiet``."""
    if quiet or total <= 0:
        yield lambda n=1: None
        return
    from tqdm import tqdm

    with tqdm(total=total, desc=desc, unit=unit, file=sys.stderr, leave=False,
              dynamic_ncols=True) as t:
        yield t.update


def say(message: str, quiet: bool = False) -> None:
    """A line for the user on stderr (stdout is left for results)."""
    if not quiet:
        print(message, file=sys.stderr)



@contextmanager
def working(desc: str, quiet: bool = False, every_s: float = 1.0):
    """Say what a long step without countable parts is doing (TensorFlow's start-up, a
    model load, a TFLite conversion) and how long it has taken: redrawn each second on a
    terminal, a line every 15 s in a log, a final line with the time either way."""
    import threading
    import time

    if quiet:
        yield
        return
    tty = sys.stderr.isatty()
    start = time.monotonic()
    done = threading.Event()

    def tick() -> None:
        last = start
        while not done.wait(every_s):
            now = time.monotonic()
            if tty:
                print(f"\r{desc} ... {now - start:.0f} s", end="", file=sys.stderr, flush=True)
            elif now - last >= 15:
                print(f"{desc} ... {now - start:.0f} s", file=sys.stderr, flush=True)
                last = now

    print(f"{desc} ...", end="" if tty else "\n", file=sys.stderr, flush=True)
    thread = threading.Thread(target=tick, daemon=True)
    thread.start()
    try:
        yield
    finally:
        done.set()
        thread.join()
        end = "\r" if tty else ""
        print(f"{end}{desc}: done in {time.monotonic() - start:.1f} s", file=sys.stderr,
              flush=True)
