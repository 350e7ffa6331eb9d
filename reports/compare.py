"""Two audits side by side: which headline metrics changed beyond their noise.

Which way is better comes from one table, :data:`audit.core.metrics.CATALOGUE`
(higher, lower, or none for settings, fitted parameters and counts of items);
timings are listed apart and never called better or worse.

A change is a regression (or an improvement) only when it is beyond its noise:

- metrics computable from the item records (accuracy, per-class recall and
  precision, the fairness gaps, corruption accuracies, ECE, review coverage,
  the arm's misroute rate and energy per pick) get a 95 % bootstrap interval of
  B - A: a **paired** bootstrap over the shared items when both audits scored
  the same items (same data fingerprint and item paths), else independent
  resamples of each audit. The interval is centred on the reported change, so
  it always matches the numbers in the two results.json files;
- the change is significant when that interval excludes 0;
- other metrics (maxima, counts of violations, AUROC) have no interval; a
  change counts when it exceeds :data:`TOLERANCE` and 5 % of A, and is marked
  "no interval".

Whether two audits can be compared at all is asked first (:func:`differences`): another
corruption grid makes every robustness number another measurement (those rows are marked
"not comparable" and never a regression); other data, another seed, another model input
size or a section only one audit has are said above the table.
"""

from __future__ import annotations

import numpy as np

from audit.core.metrics import catalogue, format_value, label_for, lookup
from audit.core.paths import metric_values

TOLERANCE = 0.005
RELATIVE_TOLERANCE = 0.05
N_RESAMPLES = 1000
_ECE_BINS = 15


def _leaves(results: dict) -> dict[str, float]:
    return {p: v for p, v in metric_values(results).items() if lookup(p).compare}


class _Items:
    """Per-item arrays of one audit's evaluation items (what the metrics recompute from)."""

    def __init__(self, results: dict, order: list[str] | None = None) -> None:
        classes = results["model"]["classes"]
        items = [i for i in results.get("items", []) if i.get("split") == "eval"]
        if order is not None:
            by_path = {i["path"]: i for i in items}
            items = [by_path[p] for p in order]
        self.paths = [i["path"] for i in items]
        self.classes = classes
        self.y = np.array([classes.index(i["true"]) for i in items], np.int64)
        self.pred = np.array([classes.index(i["pred"]) for i in items], np.int64)
        self.top2 = np.array([classes.index(i["true"]) in np.argsort(i["proba"])[-2:]
                              for i in items], bool)
        self.conf = np.array([i["confidence"] for i in items])
        self.conf_cal = np.array([i["confidence_calibrated"] for i in items])
        self.conf_review = np.array([i.get("confidence_review", i["confidence_calibrated"])
                                     for i in items])
        cal = results["checks"]["calibration"] or {}  # null in a label-free audit
        self.threshold = cal.get("reject_threshold")
        self.corrupted = {}
        for name in (results["checks"]["robustness"] or {}).get("corruption_names", []):
            rows = [[classes.index(c) for c in i.get("corrupted", {}).get(name, [])]
                    for i in items]
            if rows and all(len(r) == len(rows[0]) for r in rows):
                self.corrupted[name] = np.array(rows, np.int64).T  # (severities, n)
        moves = ((results.get("sim") or {}).get("moves")) or []
        by_id = {m["item_id"]: m for m in moves}
        ids = [i["id"] for i in items]
        self.sim = None
        if moves and all(k in by_id for k in ids):
            ms = [by_id[k] for k in ids]
            self.sim = {"misrouted": np.array([m["misrouted"] for m in ms], float),
                        "energy": np.array([m["energy_j"] for m in ms], float),
                        "duration": np.array([m["duration_s"] for m in ms], float)}

    def metrics(self, w: np.ndarray) -> dict[str, np.ndarray]:
        """Every item-computable headline metric under weights ``w`` of shape (R, n)."""
        import warnings

        # A resample without items of some class gives NaN there (dropped by the caller).
        with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            total = w.sum(1)
            correct = (self.pred == self.y).astype(float)
            out = {"performance.accuracy": w @ correct / total,
                   "performance.top2_accuracy": w @ self.top2.astype(float) / total}
            recalls, precisions = [], []
            for j, c in enumerate(self.classes):
                t, p = self.y == j, self.pred == j
                r = (w[:, t] @ correct[t]) / w[:, t].sum(1)
                pr = (w[:, p] @ correct[p]) / w[:, p].sum(1)
                out[f"per_class.{c}.recall"], out[f"per_class.{c}.precision"] = r, pr
                out[f"per_class.{c}.f1"] = 2 * pr * r / (pr + r)
                recalls.append(r)
                precisions.append(pr)
            rec = np.stack(recalls, 1)
            prec = np.stack(precisions, 1)
            out["performance.balanced_accuracy"] = np.nanmean(rec, 1)
            out["performance.macro_f1"] = np.nanmean(2 * prec * rec / (prec + rec), 1)
            for name, m in (("recall", rec), ("precision", prec)):
                lo, hi = np.nanmin(m, 1), np.nanmax(m, 1)
                out[f"fairness.{name}_difference"], out[f"fairness.{name}_ratio"] = hi - lo, lo / hi
            out["fairness.worst_recall"] = np.nanmin(rec, 1)
            means = []
            for name, pred in self.corrupted.items():
                acc = np.stack([w @ (p == self.y).astype(float) / total for p in pred], 1)
                out[f"robustness.{name}.mean_accuracy"] = acc.mean(1)
                means.append(acc.mean(1))
            if means:
                out["robustness.mean_corruption_accuracy"] = np.mean(means, 0)
            out["calibration.ece"] = _ece(w, self.conf, correct)
            out["calibration.ece_after"] = _ece(w, self.conf_cal, correct)
            if self.threshold is not None:
                keep = (self.conf_review >= self.threshold).astype(float)
                out["calibration.coverage_at_threshold"] = w @ keep / total
                out["calibration.accuracy_at_threshold"] = (w @ (keep * correct)) / (w @ keep)
            if self.sim is not None:
                out["sim.misroute_rate"] = w @ self.sim["misrouted"] / total
                out["sim.energy_per_pick_j"] = w @ self.sim["energy"] / total
                out["sim.cycle_time_s"] = w @ self.sim["duration"] / total
        return out


def _ece(w: np.ndarray, conf: np.ndarray, correct: np.ndarray) -> np.ndarray:
    from audit.core.stats import confidence_bin

    which = confidence_bin(conf, _ECE_BINS)  # the calibration check's own bins
    onehot = np.eye(_ECE_BINS)[which]  # (n, bins)
    gap = w @ (onehot * (conf - correct)[:, None])
    return np.abs(gap).sum(1) / w.sum(1)


def _paired(a: dict, b: dict) -> list[str] | None:
    pa = [i["path"] for i in a.get("items", []) if i.get("split") == "eval"]
    pb = [i["path"] for i in b.get("items", []) if i.get("split") == "eval"]
    same_data = a["data"]["eval"]["fingerprint"] == b["data"]["eval"]["fingerprint"]
    return sorted(pa) if pa and same_data and sorted(pa) == sorted(pb) else None


def delta_intervals(a: dict, b: dict, seed: int = 0, n_resamples: int = N_RESAMPLES
                    ) -> tuple[dict[str, tuple[float, float]], str]:
    """Bootstrap spread of (B - A) for item-computable metrics, and the method used.

    Returns intervals of the *deviation* of the bootstrapped change from its
    centre (2.5 and 97.5 percentiles); add the reported change to get the
    interval of the change.
    """
    order = _paired(a, b)
    try:
        ia, ib = _Items(a, order), _Items(b, order)
    except (KeyError, ValueError, TypeError):
        return {}, "none (the item records are incomplete)"
    if not len(ia.y) or not len(ib.y):
        return {}, "none (no item records)"
    rng = np.random.default_rng(seed)
    wa = rng.poisson(1.0, (n_resamples, len(ia.y))).astype(float)
    wb = wa if order is not None else rng.poisson(1.0, (n_resamples, len(ib.y))).astype(float)
    ma, mb = ia.metrics(wa), ib.metrics(wb)
    out = {}
    for key in set(ma) & set(mb):
        d = mb[key] - ma[key]
        d = d[np.isfinite(d)]
        if len(d) >= n_resamples // 2:
            centre = float(np.mean(d))
            lo, hi = np.percentile(d - centre, [2.5, 97.5])
            out[key] = (float(lo), float(hi))
    method = (f"paired bootstrap over {len(ia.y)} shared items" if order is not None else
              f"independent bootstraps of {len(ia.y)} and {len(ib.y)} items")
    return out, f"{method}, {n_resamples} resamples"


def differences(a: dict, b: dict) -> list[dict]:
    """What differs between two audits that bears on comparing them. Each: ``what``,
    ``a``, ``b`` (as text) and ``prefixes``, the metric paths it makes incomparable (empty:
    comparable, and said)."""
    def grid(r: dict) -> str:
        rob = (r.get("config") or {}).get("robustness") or {}
        return (f"{', '.join(rob.get('corruptions') or []) or 'none'} at severities "
                f"{', '.join(str(v) for v in rob.get('severities') or []) or 'none'}")

    def fingerprint(r: dict) -> str:
        return str(((r.get("data") or {}).get("eval") or {}).get("fingerprint"))[:16]

    def sections(r: dict) -> str:
        have = [name for name, there in (("arm replay", r.get("sim")),
                                         ("drift", (r.get("checks") or {}).get("drift")),
                                         ("OOD", ((r.get("checks") or {}).get("ood") or {})
                                          .get("n_ood")),
                                         ("groups", (r.get("checks") or {}).get("groups")))
                if there]
        return ", ".join(have) or "none"

    def cell(r: dict) -> str:
        """The arm's layout and limits: energy and cycle times of two cells do not
        compare."""
        import hashlib
        import json

        sim = r.get("sim") or {}
        if not sim:
            return "none"
        shape = json.dumps([sim.get("layout"), sim.get("limits"), sim.get("robot")],
                           sort_keys=True, default=str)
        return (f"{(sim.get('layout') or {}).get('name', '?')} layout "
                f"({hashlib.sha256(shape.encode()).hexdigest()[:8]})")

    facts = [("corruption grid", grid, ("robustness.",)),
             ("evaluation data (fingerprint)", fingerprint, ()),
             ("seed", lambda r: str(r.get("seed")), ()),
             ("model input size", lambda r: str((r.get("model") or {}).get("image_size")), ()),
             ("classes", lambda r: ", ".join((r.get("model") or {}).get("classes") or []), ()),
             ("optional sections", sections, ("sim.",))]
    if a.get("sim") and b.get("sim"):
        facts.append(("sorting cell (layout, limits, robot)", cell, ("sim.",)))
    return [{"what": what, "a": read(a), "b": read(b), "prefixes": prefixes}
            for what, read, prefixes in facts if read(a) != read(b)]


def compare(a: dict, b: dict) -> tuple[list[dict], str]:
    """Rows for the headline metrics of both audits, and how noise was estimated.

    Each row: ``metric``, ``label``, ``unit``, ``direction``, ``kind``, ``a``,
    ``b``, ``delta`` (b - a), ``interval`` ([lo, hi] of the change, or None),
    ``significant``, ``regression``, ``improvement``.
    """
    la, lb = _leaves(a), _leaves(b)
    spread, method = delta_intervals(a, b)
    apart = tuple(p for d in differences(a, b) for p in d["prefixes"])
    rows = []
    for name in sorted(set(la) | set(lb)):
        metric = lookup(name)
        va, vb = la.get(name), lb.get(name)
        comparable = not name.startswith(apart) if apart else True
        delta = None if va is None or vb is None else vb - va
        interval = None
        if delta is not None and name in spread:
            interval = [delta + spread[name][0], delta + spread[name][1]]
        if delta is None or metric.direction == "none" or metric.kind == "timing" \
                or not comparable:
            significant = False
        elif interval is not None:
            significant = interval[0] > 0 or interval[1] < 0
        else:
            significant = abs(delta) > max(TOLERANCE, RELATIVE_TOLERANCE * abs(va))
        worse = delta is not None and (delta < 0 if metric.direction == "higher" else delta > 0)
        rows.append({"metric": name, "label": label_for(name), "unit": metric.unit,
                     "direction": metric.direction, "kind": metric.kind, "a": va, "b": vb,
                     "delta": delta, "interval": interval, "significant": significant,
                     "comparable": comparable,
                     "regression": significant and worse,
                     "improvement": significant and not worse})
    # What changed first (regressions, then improvements), then in the catalogue's order
    # (performance, fairness, calibration, ... as the report), not alphabetically.
    order = {m.pattern: k for k, m in enumerate(catalogue())}
    rows.sort(key=lambda r: (not r["regression"], not r["improvement"],
                             order.get(getattr(lookup(r["metric"]), "pattern", None),
                                       len(order)), r["metric"]))
    return rows, method


def _delta_text(r: dict) -> str:
    if r["delta"] is None:
        return "n/a"
    unit = r["unit"]
    if unit == "fraction":
        text = f"{100 * r['delta']:+.1f} pp"
        if r["interval"]:
            text += f" [{100 * r['interval'][0]:+.1f}, {100 * r['interval'][1]:+.1f}]"
        return text
    text = f"{r['delta']:+.4g}"
    if r["interval"]:
        text += f" [{r['interval'][0]:+.3g}, {r['interval'][1]:+.3g}]"
    return text


def verdict_word(r: dict) -> str:
    if r["kind"] == "timing":
        return ""
    if not r.get("comparable", True):
        return "not comparable"
    if r["direction"] == "none":
        return "(no direction)" if r["delta"] else ""
    note = "" if r["interval"] or not r["significant"] else " (no interval)"
    if r["regression"]:
        return "REGRESSION" + note
    if r["improvement"]:
        return "better" + note
    return "within noise" if r["interval"] and r["delta"] else ""


def difference_lines(diffs: list[dict]) -> list[str]:
    """The differences of :func:`differences`, one line each."""
    return [f"differs: {d['what']}: A {d['a']}; B {d['b']}"
            + ("; those rows are not comparable" if d["prefixes"] else "") for d in diffs]


def format_table(rows: list[dict], a_name: str, b_name: str, method: str,
                 diffs: list[dict] = ()) -> str:
    metrics = [r for r in rows if r["kind"] != "timing"]
    timings = [r for r in rows if r["kind"] == "timing"]
    width = max([len(r["metric"]) for r in rows] + [6])
    lines = [f"A = {a_name}", f"B = {b_name}", *difference_lines(list(diffs)),
             f"noise: {method}",
             f"{'metric':<{width}}  {'A':>10}  {'B':>10}  {'B - A [95 % interval]':<26}"]
    for r in metrics:
        lines.append(f"{r['metric']:<{width}}  {format_value(r['a'], r['unit']):>10}  "
                     f"{format_value(r['b'], r['unit']):>10}  {_delta_text(r):<26}  "
                     f"{verdict_word(r)}".rstrip())
    if timings:
        lines.append("timings and host facts (never better or worse):")
        lines += [f"  {r['metric']:<{width}}  {format_value(r['a'], r['unit']):>10}  "
                  f"{format_value(r['b'], r['unit']):>10}" for r in timings]
    n = sum(r["regression"] for r in rows)
    lines.append(f"{n} significant regression(s), {sum(r['improvement'] for r in rows)} "
                 "improvement(s)")
    return "\n".join(lines)


def shown_rows(rows: list[dict]) -> list[dict]:
    """:func:`compare`'s rows with their values, change and verdict as text (the HTML
    comparison and the workbench's compare page show these)."""
    return [{**r, "a_text": format_value(r["a"], r["unit"]),
             "b_text": format_value(r["b"], r["unit"]), "delta_text": _delta_text(r),
             "word": verdict_word(r)} for r in rows]


def render_html(rows: list[dict], a_name: str, b_name: str, method: str,
                diffs: list[dict] = ()) -> str:
    from reports.render import _environment

    shown = shown_rows(rows)
    return _environment().get_template("compare.html.jinja2").render(
        rows=[r for r in shown if r["kind"] != "timing"],
        timings=[r for r in shown if r["kind"] == "timing"], a_name=a_name, b_name=b_name,
        method=method, n_regressions=sum(r["regression"] for r in rows),
        differences=difference_lines(list(diffs)))
