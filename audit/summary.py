"""The short summary table printed at the end of a run."""

from __future__ import annotations


def summary_table(results: dict) -> str:
    """A few headline numbers, read from results.json only, each with the metric
    catalogue's label, unit and format (:mod:`audit.core.metrics`), as in the report:
    every check's rows (:mod:`audit.core.registry`), then the data, the engine, the arm,
    the verdict and the flags."""
    from audit.core.gate_text import verdict_line
    from audit.core.metrics import format_metric, label_for
    from audit.core.registry import checks

    rows: list[tuple[str, str]] = []
    for check in checks():
        if check.summary is not None:
            rows += check.summary(results)
    ev = results["data"]["eval"]
    if ev.get("n_bad_files"):
        shown = ", ".join(b["path"] for b in ev["bad_files"][:3])
        rows.append(("skipped bad files", f"{ev['n_bad_files']} ({shown}"
                     + (", ..." if ev["n_bad_files"] > 3 else "") + "; listed in results.json "
                     "data.eval.bad_files)"))
    fallback = (results["model"].get("engine") or {}).get("fallback")
    if fallback:
        rows.append(("forward engine", f"keras (LiteRT not used: {fallback})"))
    cache = (results.get("timings") or {}).get("cache")
    if cache:
        looked = cache.get("hits", 0) + cache.get("misses", 0)
        rows.append(("re-audit cache", f"{cache.get('hits', 0)} of {looked} stream results "
                     f"reused, {cache.get('written', 0)} kept, {cache.get('verified', 0)} "
                     "re-scored to check them"
                     + (f", {cache['damaged']} damaged (ignored)" if cache.get("damaged")
                        else "")))
    sim = (results.get("sim") or {}).get("summary")
    if sim:
        rows += [(label_for(f"sim.{k}"), format_metric(f"sim.{k}", sim.get(k)))
                 for k in ("violations", "energy_per_pick_j")]
    if results.get("gate"):
        rows.append(("verdict", verdict_line(results["gate"])))
    width = max(len(k) for k, _ in rows)
    lines = [f"  {k:<{width}}  {v}" for k, v in rows]
    lines += [f"  {f['severity']}: {f['message']}" for f in results.get("flags") or []]
    return "\n".join(lines)
