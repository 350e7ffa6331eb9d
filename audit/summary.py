"""The short summary table printed at the end of a run."""

from __future__ import annotations


def _pct(x) -> str:
    return "n/a" if x is None else f"{100 * x:.1f}%"


def summary_table(results: dict) -> str:
    """A few headline numbers, read from results.json only."""
    c = results["checks"]
    perf, fair, cal, rob = c["performance"], c["fairness"], c["calibration"], c["robustness"]
    ci = perf["ci"].get("accuracy") or [None, None]
    rows = [
        ("items evaluated", str(perf["n_items"])),
        ("accuracy", f"{_pct(perf['accuracy'])} (95% CI {_pct(ci[0])}-{_pct(ci[1])})"),
        ("balanced accuracy", _pct(perf["balanced_accuracy"])),
        ("macro-F1", _pct(perf["macro_f1"])),
        ("worst-class recall", f"{fair['worst_class']} {_pct(fair['worst_recall'])}"),
        ("recall ratio (min/max)", f"{fair['recall_ratio']:.3f}" if fair["recall_ratio"]
         is not None else "n/a"),
        ("ECE before / after T", f"{cal['ece']:.3f} / {cal['ece_after']:.3f} "
         f"(T={cal['temperature']:.2f})"),
        ("review threshold", f"{cal['reject_threshold']:.3f} -> coverage "
         f"{_pct(cal['coverage_at_threshold'])}, accuracy {_pct(cal['accuracy_at_threshold'])}"),
        ("mean corruption acc.", _pct(rob["mean_corruption_accuracy"])),
    ]
    if c.get("ood"):
        rows.append(("OOD AUROC (MSP)", f"{c['ood']['auroc']:.3f}"))
    if results.get("sim"):
        s = results["sim"].get("summary", {})
        rows.append(("arm violations", str(s.get("violations"))))
        rows.append(("energy per pick", f"{s['energy_per_pick_j']:.1f} J" if
                     s.get("energy_per_pick_j") is not None else "n/a"))
    leak = c.get("leakage") or {}
    if leak.get("status") in ("complete", "partial"):
        n = leak["counts"]
        rows.append(("leakage", f"{n['excluded']} training images excluded, "
                                f"{n['exact_val']} validation copies, {n['near_items']} "
                                "near-duplicates flagged"))
    if results.get("gate"):
        rows.append(("verdict", verdict_line(results["gate"])))
    width = max(len(k) for k, _ in rows)
    lines = [f"  {k:<{width}}  {v}" for k, v in rows]
    lines += [f"  {f['severity']}: {f['message']}" for f in results.get("flags") or []]
    return "\n".join(lines)


def verdict_line(gate: dict) -> str:
    """``gate: FAIL (...)`` when enforced, ``not gated: would FAIL (...)`` otherwise."""
    from audit.gate import summary_line

    if gate.get("enforced", True):
        return summary_line(gate)
    return summary_line(gate, prefix="not gated: would")
