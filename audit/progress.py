"""Progress bars on stderr that ``--quiet`` (or a non-terminal) silences."""

from __future__ import annotations

import sys
from contextlib import contextmanager


@contextmanager
def bar(total: int, desc: str, quiet: bool):
    """Yield ``advance(n)``; draws a tqdm bar unless ``quiet``."""
    if quiet or total <= 0:
        yield lambda n=1: None
        return
    from tqdm import tqdm

    with tqdm(total=total, desc=desc, unit="img", file=sys.stderr, leave=False,
              dynamic_ncols=True) as t:
        yield t.update


def say(message: str, quiet: bool = False) -> None:
    """A line for the user on stderr (stdout is left for results)."""
    if not quiet:
        print(message, file=sys.stderr)

