"""What a metric is and how its value is said: a catalogue entry (:class:`Metric`), the
path patterns entries match, values in their unit, and :class:`Formats` over any set of
entries (a check formats its own with them; :mod:`audit.core.metrics` the whole
catalogue). Imports nothing of the tool above it: the checks read this, and the
catalogue (which loads the checks) reads it too."""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

#: Keys of a group column's entry in ``checks.groups``; a group may not be called one.
GROUP_SUMMARY_KEYS = ("n_groups", "min_items", "min_cell_items", "accuracy_difference",
                      "accuracy_ratio", "worst_group", "worst_accuracy", "recall_ratio",
                      "recall_difference", "worst_recall_class", "too_small", "labels",
                      "n_too_small", "n_unlisted", "accuracy_difference_ci",
                      "accuracy_ratio_ci", "recall_difference_ci", "recall_ratio_ci")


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


_PLACEHOLDER = re.compile(r"<(class|corruption|s|column|group)>")


def _corruptions() -> str:
    from audit.core.corruptions import CORRUPTIONS

    return "|".join(re.escape(c) for c in CORRUPTIONS)


def _group_regex() -> str:
    """A group value: any segment but the column entry's own summary keys."""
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


def display_name(pattern: str) -> str:
    return _PLACEHOLDER.sub("*", pattern)


class Formats:
    """Labels and values in their unit for the paths of ``metrics`` (a tuple of
    :class:`Metric`): a check's own entries, or the whole catalogue."""

    def __init__(self, metrics) -> None:
        self.metrics = tuple(metrics)

    def lookup(self, path: str) -> Metric | None:
        """The entry a concrete or wildcard path belongs to, or None."""
        return next((m for m in self.metrics if _matches(path, m.pattern)), None)

    def label(self, path: str) -> str:
        """The entry's label with its placeholders filled in (``sim.seed_plastic_proxy`` ->
        "seed proxy of the paper's plastic bin"); the path itself without an entry."""
        metric = self.lookup(path)
        if metric is None:
            return path
        label = metric.label
        for seg, pat in zip(path.split("."), metric.pattern.split(".")):
            m = _segment_regex(pat).match(seg)
            for name, value in (m.groupdict() if m else {}).items():
                label = label.replace(f"<{name}>", value.replace("_", " "))
        return label

    def value(self, path: str, value) -> str:
        """``value`` in the unit of the entry of ``path`` (plain without one)."""
        metric = self.lookup(path)
        return format_value(value, metric.unit if metric else "1")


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


def finite_number(value) -> bool:
    """Whether ``value`` is an int or float (not a bool) that a float can hold, finitely."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return False
    try:
        return math.isfinite(value)
    except OverflowError:  # an int beyond a float's range (JSON allows 10**400)
        return False
