"""Numbers said the same way everywhere (report, terminal, flags, findings): shares in
percent, plain numbers at 4 significant digits, intervals, and the shape of a flag."""

from __future__ import annotations

from audit.core.units import format_value


def pct(x) -> str:
    """A share (0-1) in percent, one decimal ("n/a" for None)."""
    return "n/a" if x is None else f"{100 * x:.1f} %"


def num(x) -> str:
    """A plain number at 4 significant digits at most (the report's rule)."""
    return "n/a" if x is None else f"{x:.4g}"


def interval(ci) -> str:
    """A share's interval, "lo – hi" in percent ("" when there is none)."""
    if not ci or ci[0] is None:
        return ""
    return f"{pct(ci[0])} – {pct(ci[1])}"


def share(x) -> str:
    """A share through the metric catalogue's format (as the terminal prints it)."""
    return format_value(x, "fraction")


def counted(n: int, word: str, plural: str | None = None) -> str:
    """``n`` and the word, plural unless n is 1: "1 pair", "3 pairs"."""
    return f"{n} {word if n == 1 else plural or word + 's'}"


def flag(code: str, section: str, message: str, severity: str = "warn") -> dict:
    """A sanity flag shown where the verdict is (``results["flags"]``)."""
    return {"code": code, "severity": severity, "section": section, "message": message}


def gate_limit(results: dict, prefix: str, op: str = ">=") -> float | None:
    """The limit of the first gate rule on a metric under ``prefix`` with ``op`` (the
    gate's floor for that check), or None when no such rule was evaluated."""
    for rule in (results.get("gate") or {}).get("rules") or []:
        if str(rule.get("metric", "")).startswith(prefix) and rule.get("op") == op \
                and rule.get("kind", "absolute") == "absolute":
            return rule.get("limit")
    return None


#: Longest text kept in results.json: a user's value (a manifest cell, a label, a path) is
#: cut beyond it, with a marker and a hash, so one input cannot grow every reader's work.
MAX_TEXT = 4096


def cut_text(text: str, limit: int = MAX_TEXT) -> str:
    """``text`` itself, or its start, its length and a short hash (distinct values stay
    distinct) when it is longer than ``limit``."""
    if len(text) <= limit:
        return text
    import hashlib

    digest = hashlib.sha256(text.encode("utf-8", "surrogatepass")).hexdigest()[:8]
    marker = f"…[{len(text)} chars, sha256 {digest}]"
    return text[:max(limit - len(marker), 8)] + marker
