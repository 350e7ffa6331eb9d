"""Metric paths into results.json: what a dotted path like ``per_class.*.recall`` resolves
against, and every path to a number an audit holds (the gate, compare, the report and
the schema's type check read results.json through these)."""

from __future__ import annotations

from audit.core.units import GROUP_SUMMARY_KEYS  # noqa: F401 (readers of paths)


def sections() -> tuple[str, ...]:
    """Sections a metric path may start with (every check's, and ``sim``); one that is
    null was not run."""
    from audit.core.registry import sections as check_sections

    return (*check_sections(), "sim")


def metric_namespace(results: dict) -> dict:
    """What metric paths resolve against: the checks, plus ``sim`` = the sim summary."""
    space = dict(results["checks"])
    sim = results.get("sim")
    space["sim"] = sim.get("summary") if isinstance(sim, dict) else None
    return space


def metric_names(space: dict) -> list[str]:
    """Every dotted path to a number, with per-class names folded into ``*``."""
    names: set[str] = set()

    def walk(node, prefix):
        if isinstance(node, bool):
            return
        if isinstance(node, (int, float)):
            names.add(prefix)
        elif isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{prefix}.{k}" if prefix else str(k))

    for section, node in space.items():
        if section == "per_class" and isinstance(node, dict):
            for record in node.values():
                walk(record, "per_class.*")
        elif section in sections():
            walk(node, section)
    return sorted(names)


def resolve(space: dict, path: str) -> list[tuple[str, object]]:
    """Expand ``path`` (with ``*``) into (concrete path, value) pairs.

    Raises KeyError if a component does not exist; values may be None.
    """
    parts = path.split(".")
    found = [("", space)]
    for part in parts:
        nxt = []
        for prefix, node in found:
            if not isinstance(node, dict):
                raise KeyError(path)
            keys = list(node) if part == "*" else [part]
            for k in keys:
                if k not in node:
                    raise KeyError(path)
                nxt.append((f"{prefix}.{k}" if prefix else k, node[k]))
        found = nxt
    return found




def metric_values(results: dict) -> dict[str, float]:
    """Every catalogue metric an audit holds as a finite number, by its concrete path
    (``per_class.glass.recall``): what ``audit compare`` and an MLflow run read."""
    from audit.core.metrics import finite_number, lookup

    space = metric_namespace(results)
    out: dict[str, float] = {}
    for name in metric_names(space):
        for path, value in resolve(space, name):
            if finite_number(value) and lookup(path) is not None:
                out[path] = float(value)
    return out
