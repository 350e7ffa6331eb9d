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
import math
import re
from dataclasses import dataclass

from audit.core.errors import ConfigError


@dataclass(frozen=True)
class Metric:
    pattern: str
    label: str
    unit: str  # fraction (shown as %), count, J, s, m, m/s, ratio, 1, bits, /min
    direction: str = "higher"  # higher | lower | none
    compare: bool = False  # a headline row of `audit compare`
    kind: str = "metric"  # metric | timing
    #: results.json stores its 95 % interval beside it (``<path>_ci``): a gate rule may
    #: read the whole interval (``on = "interval"``).
    interval: bool = False


def metric(pattern, label, unit="fraction", direction="higher", compare=False,
           kind="metric", interval=False) -> Metric:
    """One catalogue entry (checks declare theirs with this)."""
    return Metric(pattern, label, unit, direction, compare, kind, interval)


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


_PLACEHOLDER = re.compile(r"<(class|corruption|s|column|group)>")


def _corruptions() -> str:
    from audit.core.corruptions import CORRUPTIONS

    return "|".join(re.escape(c) for c in CORRUPTIONS)


def _group_regex() -> str:
    """A group value: any segment but the column entry's own summary keys."""
    from audit.core.paths import GROUP_SUMMARY_KEYS

    return "(?!(?:" + "|".join(GROUP_SUMMARY_KEYS) + r")\Z)[^.]+"


def _segment_regex(segment: str) -> re.Pattern:
    parts = []
    pos = 0
    for m in _PLACEHOLDER.finditer(segment):
        parts.append(re.escape(segment[pos:m.start()]))
        value = {"class": r"[^.]+?", "corruption": f"(?:{_corruptions()})",
                 "s": "[1-5]", "column": r"[^.]+", "group": _group_regex()}[m.group(1)]
        parts.append(f"(?P<{m.group(1)}>{value})")
        pos = m.end()
    parts.append(re.escape(segment[pos:]))
    return re.compile("".join(parts) + r"\Z")


def _matches(path: str, pattern: str, wildcard: bool = True) -> bool:
    """Whether ``path`` (segments may be ``*``) fits ``pattern`` segment by segment."""
    a, b = path.split("."), pattern.split(".")
    if len(a) != len(b):
        return False
    for seg, pat in zip(a, b):
        if seg == "*" and wildcard:
            if not _PLACEHOLDER.search(pat):
                return False
        elif not _segment_regex(pat).match(seg):
            return False
    return True


def lookup(path: str) -> Metric | None:
    """The catalogue entry a concrete or wildcard path belongs to, or None."""
    return next((m for m in catalogue() if _matches(path, m.pattern)), None)


def label_for(path: str) -> str:
    """The catalogue label of a concrete path with its placeholders filled in
    (``sim.seed_plastic_proxy`` -> "seed proxy of the paper's plastic bin"); the path
    itself when the catalogue has no entry."""
    metric = lookup(path)
    if metric is None:
        return path
    label = metric.label
    for seg, pat in zip(path.split("."), metric.pattern.split(".")):
        m = _segment_regex(pat).match(seg)
        for name, value in (m.groupdict() if m else {}).items():
            label = label.replace(f"<{name}>", value.replace("_", " "))
    return label


def display_name(pattern: str) -> str:
    return _PLACEHOLDER.sub("*", pattern)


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


def format_value(value, unit: str) -> str:
    """A value in its unit, at most 4 significant digits (percent for fractions)."""
    if value is None:
        return "n/a"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return str(value)
    if unit == "fraction":
        return f"{100 * value:.1f} %"
    if unit in ("count", "bits") and float(value).is_integer():
        return f"{int(value)}"
    if unit == "ratio" and abs(value) < 1000:
        return f"{value:.3f}"  # one width for every ratio: "0.500" beside "0.615"
    suffix = "" if unit in ("1", "ratio", "count", "bits") else f" {unit}"
    return f"{_sig4(value)}{suffix}"


def format_change(value, unit: str) -> str:
    """A difference of two values of ``unit``: fractions in percentage points ("pp")."""
    if value is None:
        return "n/a"
    if unit == "fraction":
        return f"{100 * value:.1f} pp"
    return format_value(value, unit)


def _sig4(value: float) -> str:
    """4 significant digits without an exponent in the range a reader meets
    (41028.7 -> "41030", 0.0123 -> "0.0123"); an exponent only beyond it."""
    if value == 0 or not math.isfinite(value) or not 1e-4 <= abs(value) < 1e9:
        return f"{value:.4g}"
    digits = 3 - math.floor(math.log10(abs(value)))
    rounded = round(value, digits)
    return f"{rounded:.{max(digits, 0)}f}".rstrip("0").rstrip(".") if digits > 0 \
        else f"{rounded:.0f}"


def format_metric(path: str, value) -> str:
    metric = lookup(path)
    return format_value(value, metric.unit if metric else "1")


def finite_number(value) -> bool:
    """Whether ``value`` is an int or float (not a bool) that a float can hold, finitely."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int beyond a float's range (JSON allows 10**400)
        return False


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

    for metric in catalogue():
        walk(space, metric.pattern.split("."), "")
    return problems
