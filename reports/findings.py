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


#: The requirements the report speaks to: (key, title, metric prefixes and report sections
#: of their evidence beyond the checks'). Each check names the requirements it gives
#: evidence for (``Check.requirements``: its rules, its flags, or both).
REQUIREMENTS = [
    ("eu-ai-act-13", "EU AI Act Art. 13 (transparency, instructions for use)", (),
     ("model-card",)),
    ("eu-ai-act-15", "EU AI Act Art. 15 (accuracy, robustness, cybersecurity)", (), ()),
    ("iso-24027", "ISO/IEC TR 24027 (bias in AI systems)", (), ()),
    ("iso-24029-1", "ISO/IEC TR 24029-1 (robustness of neural networks)", (), ()),
    ("iso-10218", "ISO 10218 / ISO/TS 15066 (robot safety limits, as simulated)", ("sim.",),
     ("simulation",)),
]


def requirement_table() -> list[tuple[str, tuple[str, ...], tuple[str, ...]]]:
    """(title, metric prefixes, report sections) of each requirement: :data:`REQUIREMENTS`
    with every check's declared share, in the registry's order."""
    from audit.core.registry import checks

    table = []
    for key, title, prefixes, sections in REQUIREMENTS:
        share = [(c.section, c.requirements[key]) for c in checks() if key in c.requirements]
        table.append((title,
                      (*prefixes, *(f"{s}." for s, kind in share if kind in ("rules", "both"))),
                      (*sections, *(s for s, kind in share if kind in ("flags", "both")))))
    return table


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
    for requirement, prefixes, all_sections in requirement_table():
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
