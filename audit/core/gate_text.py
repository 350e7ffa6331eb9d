"""How a gate outcome is said in one line (the terminal, the report and the archive say
it the same way)."""

from __future__ import annotations


def summary_line(outcome: dict, prefix: str = "gate") -> str:
    """``gate: FAIL (3 passed, 2 failed, 1 warnings, 4 skipped; no rule could be evaluated)``."""
    c = outcome["counts"]
    why = "; ".join(outcome.get("fail_reasons") or [])
    sep = " " if prefix.endswith("would") else ": "
    return (f"{prefix}{sep}{outcome['status'].upper()} ({c['pass']} passed, {c['fail']} failed, "
            f"{c['warn']} warnings, {c['skipped']} skipped{'; ' + why if why else ''})")


def verdict_line(gate: dict) -> str:
    """``gate: FAIL (...)`` when enforced, ``not gated: would FAIL (...)`` otherwise."""
    if gate.get("enforced", True):
        return summary_line(gate)
    return summary_line(gate, prefix="not gated: would")
