"""Side-by-side comparison of two audits, with regressions flagged."""

from __future__ import annotations

import re

from audit.gate import metric_names, metric_namespace, resolve

#: Metrics where a rise is bad; every other metric is better when higher.
_LOWER_IS_BETTER = re.compile(
    r"(ece|mce|brier|nll|error|difference|false_|fpr|violation|energy|\.ce$|relative_ce|"
    r"imbalance|gap|risk|aurc|flip|cycle_time|n_review|temperature)")
_HEADLINE = re.compile(
    r"^(performance\.(accuracy|balanced_accuracy|macro_f1|top2_accuracy|train_val_gap)|"
    r"per_class\.[^.]+\.(recall|precision|f1)|fairness\.(recall|precision|f1)_(difference|ratio)|"
    r"fairness\.worst_recall|calibration\.(ece|ece_after|temperature|reject_threshold|"
    r"coverage_at_threshold|accuracy_at_threshold)|robustness\.(clean_accuracy|"
    r"mean_corruption_accuracy|mce|relative_mce|[a-z_]+\.mean_accuracy)|ood\.(auroc|"
    r"caught_by_reject_threshold)|sim\..*)$")
TOLERANCE = 0.005


def _leaves(results: dict) -> dict[str, float]:
    space = metric_namespace(results)
    out = {}
    for name in metric_names(space):
        for path, value in resolve(space, name):
            if isinstance(value, (int, float)) and not isinstance(value, bool) \
                    and _HEADLINE.match(path):
                out[path] = float(value)
    return out


def compare(a: dict, b: dict) -> list[dict]:
    """Rows (metric, a, b, delta, regression) for the headline metrics of both audits.

    ``delta`` is b - a; a regression is a move in the bad direction larger than
    :data:`TOLERANCE` (absolute).
    """
    la, lb = _leaves(a), _leaves(b)
    rows = []
    for name in sorted(set(la) | set(lb)):
        va, vb = la.get(name), lb.get(name)
        delta = None if va is None or vb is None else vb - va
        lower = bool(_LOWER_IS_BETTER.search(name))
        regression = delta is not None and (delta > TOLERANCE if lower else delta < -TOLERANCE)
        improvement = delta is not None and (delta < -TOLERANCE if lower else delta > TOLERANCE)
        rows.append({"metric": name, "a": va, "b": vb, "delta": delta,
                     "lower_is_better": lower, "regression": regression,
                     "improvement": improvement})
    return rows


def format_table(rows: list[dict], a_name: str, b_name: str) -> str:
    def f(x):
        return "n/a" if x is None else f"{x:.4f}"

    width = max([len(r["metric"]) for r in rows] + [6])
    lines = [f"{'metric':<{width}}  {'A':>9}  {'B':>9}  {'delta':>9}",
             f"A = {a_name}", f"B = {b_name}"]
    lines = lines[1:] + [lines[0]]
    for r in rows:
        flag = "  REGRESSION" if r["regression"] else ("  better" if r["improvement"] else "")
        lines.append(f"{r['metric']:<{width}}  {f(r['a']):>9}  {f(r['b']):>9}  "
                     f"{f(r['delta']):>9}{flag}")
    n = sum(r["regression"] for r in rows)
    lines.append(f"{n} regression(s)")
    return "\n".join(lines)


def render_html(rows: list[dict], a_name: str, b_name: str) -> str:
    from reports.render import _environment

    return _environment().get_template("compare.html.jinja2").render(
        rows=rows, a_name=a_name, b_name=b_name, n_regressions=sum(r["regression"] for r in rows))
