"""The short summary table printed at the end of a run."""

from __future__ import annotations


def summary_table(results: dict) -> str:
    """A few headline numbers, read from results.json only, each with the metric
    catalogue's label, unit and format (:mod:`audit.core.metrics`), as in the report."""
    from audit.core.gate_text import verdict_line
    from audit.core.metrics import format_metric, lookup
    from audit.core.paths import metric_namespace

    c = results["checks"]
    space = metric_namespace(results)

    def value(path: str):
        node = space
        for part in path.split("."):
            node = node.get(part) if isinstance(node, dict) else None
        return node

    def value_of(path: str) -> str:
        return format_metric(path, value(path))

    def row(path: str, extra: str = "") -> tuple[str, str]:
        return lookup(path).label, value_of(path) + extra

    perf, fair = c["performance"], c["fairness"]
    if perf is None:
        rows = [("label-free audit", f"{results['data']['eval']['n_unlabelled_eval']} items "
                                     "without labels: drift and OOD checks only")]
    else:
        ci = perf["ci"].get("accuracy") or [None, None]
        rows = [
            row("performance.n_items"),
            row("performance.accuracy",
                f" (95 % CI {format_metric('performance.accuracy', ci[0])}"
                f" - {format_metric('performance.accuracy', ci[1])})"),
            row("performance.balanced_accuracy"),
            row("performance.macro_f1"),
            ("worst-class recall", f"{fair['worst_class']} "
             + format_metric("performance.accuracy", fair["worst_recall"])),
            row("fairness.recall_ratio"),
            ("ECE before / after scaling",
             f"{value_of('calibration.ece')} / {value_of('calibration.ece_after')} "
             f"(T = {value_of('calibration.temperature')})"),
            row("calibration.reject_threshold",
                f" -> {value_of('calibration.coverage_at_threshold')} sorted automatically at "
                f"{value_of('calibration.accuracy_at_threshold')}"),
            row("robustness.mean_corruption_accuracy"),
        ]
    for column, entry in (c.get("groups") or {}).items():
        worst = entry.get("worst_group")
        label = (entry.get("labels") or {}).get(worst, worst)
        rows.append((f"groups by {column}",
                     f"{entry['n_groups']} groups ({entry.get('n_too_small', 0)} too small); "
                     f"worst {label} "
                     f"{format_metric('performance.accuracy', entry.get('worst_accuracy'))}, "
                     "accuracy difference "
                     f"{format_metric('performance.accuracy', entry.get('accuracy_difference'))}"
                     if worst else f"{entry['n_groups']} groups, fewer than two large enough "
                                   "to score"))
    dep = c.get("deployment")
    if dep:
        acc_d = format_metric("deployment.accuracy_deployed", dep["accuracy_deployed"])
        acc_s = format_metric("deployment.accuracy_source", dep["accuracy_source"])
        rows.append(("deployed model", f"{(dep.get('deployed_model') or {}).get('file')}: "
                     f"agrees on {format_metric('deployment.agreement', dep['agreement'])}, "
                     f"{dep['n_flips']} of {dep['n_items']} items flip class, accuracy "
                     f"{acc_d} (source {acc_s})"))
    ev = results["data"]["eval"]
    if ev.get("n_bad_files"):
        shown = ", ".join(b["path"] for b in ev["bad_files"][:3])
        rows.append(("skipped bad files", f"{ev['n_bad_files']} ({shown}"
                     + (", ..." if ev["n_bad_files"] > 3 else "") + "; listed in results.json "
                     "data.eval.bad_files)"))
    fallback = (results["model"].get("engine") or {}).get("fallback")
    if fallback:
        rows.append(("forward engine", f"keras (LiteRT not used: {fallback})"))
    drift = c.get("drift")
    if drift:
        rows += [row("drift.embedding.p_value"), row("drift.domain_auroc")]
        if (drift.get("unfamiliar") or {}).get("share") is not None:
            rows.append(row("drift.unfamiliar.share"))
    if c.get("ood"):
        rows.append(row("ood.auroc"))
    if results.get("sim"):
        rows += [row("sim.violations"), row("sim.energy_per_pick_j")]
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

