"""The catalogue of metrics results.json can hold: label, unit, direction.

One table (:func:`catalogue`: the arm simulation's entries below and every check's own,
declared in its module through :mod:`audit.core.registry`), read by the gate (a rule's
metric is checked against it before any value is read), by ``audit compare`` (which way
is better; timings apart) and by the terminal and report tables (values in their unit).

Patterns are dotted paths whose segments may hold placeholders: ``<class>``
(any class name), ``<corruption>`` (a corruption name), ``<s>`` (a severity,
1-5), ``<column>`` and ``<group>`` (a metadata column and one of its values).
A rule may write ``*`` where a pattern has a placeholder.

Directions: ``higher`` (higher is better), ``lower`` (lower is better),
``none`` (settings, counts of items, fitted parameters: a change is neither).
Kind ``timing`` marks host facts (seconds of wall time, speed-ups): listed
apart by compare and never called better or worse.
"""

from __future__ import annotations

import difflib
import functools

from audit.core.errors import ConfigError
from audit.core.units import (
    _PLACEHOLDER,
    Formats,
    Metric,
    _matches,
    _segment_regex,
    display_name,
    finite_number,
    format_change,
    format_value,
    metric,
)

__all__ = ["Formats", "Metric", "catalogue", "check_metric_path", "display_name",
           "finite_number", "format_change", "format_metric", "format_value", "label_for",
           "lookup", "metric", "section_absent", "text_metrics", "type_problems"]


_m = metric


BASE: tuple[Metric, ...] = (
    # arm simulation (its summary); each check declares its own (audit.checks)
    _m("sim.items", "items replayed", "count", "none"),
    _m("sim.energy_total_j", "energy, all picks", "J", "lower"),
    _m("sim.energy_per_pick_j", "energy per pick", "J", "lower", True),
    _m("sim.seed_proxy_per_pick", "seed proxy per pick (0.8 x distance)", "1", "lower"),
    _m("sim.seed_<class>_proxy", "seed proxy of the paper's <class> bin", "1", "none"),
    _m("sim.cycle_time_s", "cycle time", "s", "lower", True),
    _m("sim.picks_per_minute", "picks per minute", "/min", "higher", True),
    _m("sim.tcp_path_per_pick_m", "TCP path per pick", "m", "lower"),
    _m("sim.peak_tcp_speed", "peak TCP speed", "m/s", "lower"),
    _m("sim.peak_joint_speed_ratio", "peak joint speed / limit", "ratio", "lower", True),
    _m("sim.peak_joint_torque_ratio", "peak joint torque / limit", "ratio", "lower", True),
    _m("sim.max_reach_error_m", "largest reach error", "m", "lower"),
    _m("sim.violations", "safety-limit violations", "count", "lower", True),
    _m("sim.violations_at_extremes", "violations with the heaviest item at the farthest "
       "pick point", "count", "lower", True),
    _m("sim.energy_per_pick_j_p95", "energy per pick, 95th percentile of items", "J", "lower"),
    _m("sim.collisions", "collisions", "count", "lower", True),
    _m("sim.failed_moves", "failed moves", "count", "lower", True),
    _m("sim.misrouted", "misrouted items", "count", "lower"),  # compare: misroute_rate
    _m("sim.misroute_rate", "misroute rate", "fraction", "lower", True),
    _m("sim.landed_in_bin_rate", "items that landed in their bin", compare=True),
    _m("sim.sim_time_s", "simulated time", "s", "none"),
    _m("sim.wall_s", "simulation wall time", "s", "none", True, "timing"),
    _m("sim.real_time_factor", "simulation speed (x real time)", "1", "none", True,
       "timing"),)

#: Paths of the arm's summary that hold text, not numbers (checks declare theirs).
BASE_TEXT: dict[str, str] = {}

#: Why the checks that need labels are not run in a label-free audit.
LABEL_FREE = ("label-free audit: the evaluation items have no labels (a manifest without a "
              "label column), so only drift and out-of-distribution checks run")
SIM_ABSENT = "the arm simulation did not run (--no-sim, or it was skipped: see warnings)"


def catalogue() -> tuple[Metric, ...]:
    """Every entry: each registered check's, then the arm simulation's."""
    from audit.core.registry import generation

    return _catalogue(generation())


@functools.lru_cache(maxsize=4)
def _catalogue(generation: int) -> tuple[Metric, ...]:
    from audit.core.registry import checks

    return tuple(m for c in checks() for m in c.metrics) + BASE


def text_metrics() -> dict[str, str]:
    """Paths that hold text, not numbers (a rule on them is refused with this reason)."""
    from audit.core.registry import checks

    out = dict(BASE_TEXT)
    for c in checks():
        out.update(c.extra.get("text", {}))
    return out


def section_absent(section: str) -> str | None:
    """Why a section can be absent (null) in a results.json, or None when it always runs."""
    from audit.core.registry import get

    if section == "sim":
        return SIM_ABSENT
    check = get(section)
    return check.absent if check is not None and check.absent else None


def check_metric_path(path: str, where: str) -> Metric:
    """The catalogue entry of a rule's metric, or ConfigError saying why there is none.

    The message repeats the value and names at most five close metric paths, so a
    typo in a CI rules file fails the build instead of turning a rule off.
    """
    metric = lookup(path)
    if metric is not None:
        return metric
    text = next((why for p, why in text_metrics().items() if _matches(path, p)), None)
    if text:
        raise ConfigError(f"{where}: metric {path!r} is {text}, not a number",
                          "gate a numeric metric (see `audit gate RESULTS --list-metrics`)")
    inside = [display_name(m.pattern) for m in catalogue()
              if any(_matches(path, ".".join(m.pattern.split(".")[:k]))
                     for k in range(1, m.pattern.count(".") + 1))]
    if inside:
        examples = ", ".join(sorted(set(inside))[:5])
        raise ConfigError(f"{where}: metric {path!r} names a whole section, not a number",
                          f"name one of its metrics, e.g. {examples}")
    names = sorted({display_name(m.pattern) for m in catalogue()})
    close = difflib.get_close_matches(path, names, n=5, cutoff=0.5)
    hint = ("did you mean " + ", ".join(close)) if close else \
        "see `audit gate RESULTS --list-metrics`"
    raise ConfigError(f"{where}: unknown metric {path!r}", hint)


def lookup(path: str) -> Metric | None:
    """The catalogue entry a concrete or wildcard path belongs to, or None."""
    return Formats(catalogue()).lookup(path)


def label_for(path: str) -> str:
    """:meth:`Formats.label` over the whole catalogue."""
    return Formats(catalogue()).label(path)


def format_metric(path: str, value) -> str:
    """:meth:`Formats.value` over the whole catalogue."""
    return Formats(catalogue()).value(path, value)


def type_problems(space: dict, limit: int = 1) -> list[str]:
    """Paths of the catalogue whose value in ``space`` is not a number (or null).

    ``space`` is :func:`audit.gate.metric_namespace` of a results.json. Every reader
    (gate, report, compare) may then do arithmetic on any catalogue metric present.
    """
    problems: list[str] = []

    def walk(node, segments: list[str], where: str) -> None:
        if len(problems) >= limit:
            return
        if not segments:
            ok = node is None or finite_number(node)
            if not ok:
                problems.append(f"{where} must be a number or null, not {str(node)[:40]!r}")
            return
        if node is None:
            return
        if not isinstance(node, dict):
            problems.append(f"{where} must be an object, not {type(node).__name__}")
            return
        seg, rest = segments[0], segments[1:]
        regex = _segment_regex(seg)
        keys = [k for k in node if regex.match(str(k))] if _PLACEHOLDER.search(seg) else (
            [seg] if seg in node else [])
        for k in keys:
            walk(node[k], rest, f"{where}.{k}" if where else str(k))

    for entry in catalogue():
        walk(space, entry.pattern.split("."), "")
    return problems
