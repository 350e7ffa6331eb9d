"""The check registry: finds every check module and lists the checks in order.

A :class:`Check` (:mod:`audit.core.check`, the plug-in API) says, in one place,
everything the rest of the tool needs to know about one section of ``results["checks"]``:
its name and title, whether it needs labels and why it may be absent, its catalogue
entries, how it accumulates over the stream and merges (or that it runs after it), how its
result is computed, its verdict flags, findings and terminal rows, its report partial and
that partial's context, and its JSON Schema. The gate's sections, the schema's section
list, the verdict, the summary, the findings and the report's navigation are all read
from :func:`checks`.

Each module of :mod:`audit.checks` ends with ``register(Check(...))``. The registry
loads that package the first time it is asked (:func:`checks`): the ground package
imports nothing above it statically, and the checks package is its one plug-in,
loaded by name. No check imports this module (nor the catalogue, which asks it), so
that loading never loops back (``tests/test_layering.py``).
"""

from __future__ import annotations

import importlib
import pkgutil

# The plug-in API lives in audit.core.check (a check module imports that, never this
# loader); named here too for plug-ins written against it.
from audit.core.check import (  # noqa: F401
    _GENERATION,
    _REGISTRY,
    Accumulator,
    Check,
    Context,
    fragment,
    register,
)

#: The package whose modules declare the checks.
CHECKS_PACKAGE = "audit.checks"


_LOADED = False


def generation() -> int:
    """Changes whenever the registry does (after loading it)."""
    _load()
    return _GENERATION[0]


def _load() -> None:
    global _LOADED
    if _LOADED:
        return
    _LOADED = True
    package = importlib.import_module(CHECKS_PACKAGE)
    for info in pkgutil.iter_modules(package.__path__):
        if not info.name.startswith("_"):
            importlib.import_module(f"{CHECKS_PACKAGE}.{info.name}")


def checks() -> list[Check]:
    """Every registered check, in order."""
    _load()
    return sorted(_REGISTRY.values(), key=lambda c: (c.order, c.section))


def get(section: str) -> Check | None:
    _load()
    return _REGISTRY.get(section)


def compute_order() -> tuple[Check, ...]:
    """The checks in an order where each comes after the sections it ``needs`` (display
    order among the rest); a need that is not registered, or a cycle, is an error of the
    checks' declarations."""
    done: list[Check] = []
    placed: set[str] = set()
    pending = list(checks())
    known = {c.section for c in pending}
    for c in pending:
        missing = [n for n in c.needs if n not in known]
        if missing:
            raise RuntimeError(f"check {c.section} needs unregistered sections {missing}")
    while pending:
        ready = [c for c in pending if set(c.needs) <= placed]
        if not ready:
            raise RuntimeError(f"checks need each other: {[c.section for c in pending]}")
        done.append(ready[0])
        placed.add(ready[0].section)
        pending.remove(ready[0])
    return tuple(done)


def sections() -> tuple[str, ...]:
    """The section names of ``results["checks"]``, in order."""
    return tuple(c.section for c in checks())
