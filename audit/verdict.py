"""Sanity flags shown where the verdict is: numbers that may mislead, said plainly.

A pure function over results.json: each flag is a dict ``code``, ``severity``
("warn" or "info"), ``section`` (the report section it belongs to) and
``message``, and every number in a message is read from results.json. Each check
declares its own flags (:mod:`audit.core.registry`); the arm simulation's are here.
"""

from __future__ import annotations

from audit.core.text import flag


def sim_flags(results: dict) -> list[dict]:
    """Safety limits broken by the replay, or by its extremes; a layout not recommended."""
    sim = results.get("sim") or {}
    summary = sim.get("summary") or {}
    out = []
    if summary.get("violations"):
        out.append(flag("arm_violations", "simulation",
                        f"the arm replay broke {summary['violations']} safety limits"))
    if summary.get("violations_at_extremes"):
        out.append(flag("arm_violations_at_extremes", "simulation",
                        f"with the heaviest plausible item at the farthest pick point the arm "
                        f"breaks {summary['violations_at_extremes']} safety limits"))
    layout = sim.get("layout_optimisation") or {}
    if layout and not layout.get("recommended", layout.get("optimised_violations") == 0):
        out.append(flag("layout_not_recommended", "simulation",
                        f"no energy-optimised layout is recommended: the best one's replay "
                        f"broke {layout['optimised_violations']} safety limits"))
    return out


def verdict_flags(results: dict) -> list[dict]:
    """Every sanity flag of an audit: each check's (what inflates every number first),
    then the arm's."""
    from audit.core.registry import checks

    out = []
    for check in sorted(checks(), key=lambda c: (c.flag_rank, c.order)):
        if check.flags is not None:
            out += check.flags(results)
    return out + sim_flags(results)
