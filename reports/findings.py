"""What a results.json means, in sentences: the key findings under the verdict, the
one-sentence reading that opens each report section, and the regulatory mapping
with a status per requirement.

Pure functions of results.json (and its gate verdict): every number they quote
is a field there, formatted through the metric catalogue
(:func:`audit.core.metrics.format_metric`), so the report says nothing its data
does not hold.
"""

from __future__ import annotations

from audit.core.metrics import format_metric, format_value, label_for


def key_findings(results: dict) -> list[dict]:
    """The few facts a reviewer needs first, each ``{"text", "section", "level"}`` with
    level ``bad`` / ``warn`` / ``good`` and ``section`` the report anchor it links to:
    every check's (:mod:`audit.core.registry`), then the arm's."""
    from audit.core.registry import checks

    out: list[dict] = []

    def add(text: str, section: str, level: str) -> None:
        out.append({"text": text, "section": section, "level": level})

    for check in checks():
        if check.findings is not None:
            check.findings(results, add)
    sim = (results.get("sim") or {}).get("summary") or {}
    if "violations" in sim:
        n = sim["violations"]
        add(f"Arm: {n} safety-limit violations in {sim.get('items', '?')} picks; "
            f"{format_metric('sim.energy_per_pick_j', sim.get('energy_per_pick_j'))} and "
            f"{format_metric('sim.cycle_time_s', sim.get('cycle_time_s'))} per pick.",
            "simulation", "bad" if n else "good")
    return out


SIM_LEAD = ("What the arm does with these decisions: energy and time per pick, and whether "
            "any move breaks the robot's joint, speed or torque limits.")


def section_leads(results: dict) -> dict[str, str]:
    """One sentence per section: what its numbers mean for a sorting line."""
    from audit.core.registry import checks

    leads = {"simulation": SIM_LEAD}
    for check in checks():
        lead = check.lead(results) if callable(check.lead) else check.lead
        if lead:
            leads[check.section] = lead
    return leads


#: (requirement, metric prefixes of its evidence, report sections).
REQUIREMENTS = [
    ("EU AI Act Art. 13 (transparency, instructions for use)",
     ("performance.", "per_class."), ("model-card", "performance", "leakage")),
    ("EU AI Act Art. 15 (accuracy, robustness, cybersecurity)",
     ("performance.", "robustness.", "calibration.", "ood."),
     ("performance", "robustness", "calibration", "ood")),
    ("ISO/IEC TR 24027 (bias in AI systems)", ("fairness.", "per_class.", "groups."),
     ("fairness", "groups")),
    ("ISO/IEC TR 24029-1 (robustness of neural networks)", ("robustness.", "ood."),
     ("robustness", "ood")),
    ("ISO 10218 / ISO/TS 15066 (robot safety limits, as simulated)", ("sim.",),
     ("simulation",)),
]


def regulatory_status(results: dict) -> list[dict]:
    """Each requirement with ``status`` (met / not met / not assessed) and its evidence:
    the gate rules on its metrics and the flags of its sections.

    Not met: a related rule is broken (a warning rule included) or a related flag is a
    failure. Not assessed: no related rule could be evaluated. Met: every related rule
    evaluated passed."""
    rules = (results.get("gate") or {}).get("rules") or []
    flags = results.get("flags") or []
    # Link only to sections this report has (the groups section exists when groups ran).
    absent = set() if results["checks"].get("groups") else {"groups"}
    out = []
    for requirement, prefixes, all_sections in REQUIREMENTS:
        sections = tuple(s for s in all_sections if s not in absent)
        related = [r for r in rules if str(r.get("metric", "")).startswith(prefixes)]
        evaluated = [r for r in related if r.get("status") not in ("skipped", None)]
        broken = [r for r in evaluated if r["status"] in ("fail", "warn")]
        bad_flags = [f for f in flags if f.get("section") in sections
                     and f.get("severity") == "fail"]
        if broken or bad_flags:
            status = "not met"
        elif evaluated:
            status = "met"
        else:
            status = "not assessed"
        evidence = [f"{label_for(str(r.get('metric', '')))}: "
                    f"{format_value(r.get('value'), r.get('unit', '1'))} "
                    f"({r['status']}, limit {r.get('op', '')} "
                    f"{format_value(r.get('limit'), r.get('unit', '1'))})"
                    for r in (broken + [r for r in evaluated if r not in broken])[:4]]
        if len(evaluated) > 4:
            evidence.append(f"and {len(evaluated) - 4} more rules")
        evidence += [f["message"] for f in bad_flags[:2]]
        if not evaluated:
            skipped = [r for r in related if r.get("status") == "skipped"]
            evidence.append("no gate rule on these checks could be evaluated"
                            + (f" ({skipped[0].get('message')})" if skipped else
                               " (none configured)"))
        out.append({"requirement": requirement, "status": status, "evidence": evidence,
                    "sections": list(sections)})
    return out
