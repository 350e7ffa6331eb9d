"""What each workbench page shows, as plain data for its template: built from results.json
and the item table only (:class:`reports.workbench.Workbench`), every number the report
prints beside a link to the items behind it."""

from __future__ import annotations

import time
from pathlib import Path
from urllib.parse import quote, urlencode

from audit.core.text import pct
from audit.core.units import GROUP_SUMMARY_KEYS
from reports.workbench import Entry, NotFound, Workbench, near_pairs

#: How long an archive's verify result is reused by the timeline (it hashes every file).
VERIFY_TTL_S = 30.0
#: archive root -> (the log's size and mtime, when verified, the problems): one per archive.
_VERIFIED: dict[str, tuple[tuple, float, list[str]]] = {}


def items_link(entry: str, **filters) -> str:
    """The items page of ``entry`` filtered by ``filters`` (keys with dots: ``meta__site``
    for ``meta.site``, ``min__prop__brightness`` for ``min.prop.brightness``)."""
    pairs = [(k.replace("__", "."), str(v)) for k, v in filters.items() if v is not None]
    return f"/audits/{quote(entry)}/items" + (f"?{urlencode(pairs)}" if pairs else "")


def _verify(bench: Workbench) -> list[str]:
    archive = bench.archive
    try:
        st = archive.log_path.stat()
        stamp = (st.st_size, st.st_mtime_ns)
    except OSError:
        stamp = (None, None)
    hit = _VERIFIED.get(str(archive.root))
    if hit and hit[0] == stamp and time.monotonic() - hit[1] < VERIFY_TTL_S:
        return hit[2]
    problems = archive.verify(allowed_signers=bench.allowed_signers)
    _VERIFIED[str(archive.root)] = (stamp, time.monotonic(), problems)
    return problems


def timeline(bench: Workbench, chart: bool = True) -> dict:
    """Every entry (verdict, model, data, key numbers and their change from the entry
    before), its sign-offs as the signed log says, and ``archive verify``'s result."""
    from reports.archive import summarise

    approvals: dict[str, list[dict]] = {}
    approval = {"entry": None, "by": None, "problems": [], "signers": None}
    verify: dict = {"ran": False, "problems": []}
    if bench.archive is not None:
        from reports.approvals import approval_state

        state = approval_state(bench.archive, bench.allowed_signers)
        for line, rec in sorted({**state.approvals, **state.invalid}.items()):
            signer = rec.get("signer") if isinstance(rec.get("signer"), dict) else {}
            approvals.setdefault(str(rec.get("entry")), []).append({
                "line": line, "by": signer.get("identity"),
                "fingerprint": signer.get("fingerprint"), "at": rec.get("at"),
                "note": rec.get("note"), "revoked": line in state.revoked,
                "valid": line in state.approvals})
        approval = {"entry": state.entry if state.valid else None, "by": state.approved_by,
                    "problems": list(state.problems), "signers": state.signers_source}
        verify = {"ran": True, "problems": _verify(bench)}
    rows, before, summaries = [], None, []
    for name in bench.names():
        try:
            entry = bench.entry(name)
        except NotFound as exc:  # a damaged or altered entry is listed as such
            rows.append({"name": name, "damaged": exc.message[:300]})
            continue
        s = summarise(entry.results)
        row = {"name": name, "damaged": None, "created_at": s["created_at"],
               "model": s["model"], "model_sha256": s["model_sha256"][:12],
               "data": s["data_fingerprint"][:12], "verdict": s["verdict"] or "no gate",
               "accuracy": pct(s["accuracy"]), "worst": s["worst_class"],
               "worst_recall": pct(s["worst_recall"]),
               "ece": "n/a" if s["ece"] is None else f"{s['ece']:.3f}",
               "trend": _trend(before, s), "approvals": approvals.get(name, []),
               "approved": approval["entry"] == name,
               "approve_command": None}
        if bench.archive is not None and not any(a["valid"] and not a["revoked"]
                                                 for a in row["approvals"]):
            row["approve_command"] = (f"audit archive approve {bench.root} {name} "
                                      "--key ~/.ssh/id_ed25519 --note \"...\"")
        rows.append(row)
        before = s
        summaries.append(s)
    return {"entries": rows, "approval": approval, "verify": verify,
            "kind": "archive" if bench.archive is not None else "audit folder",
            "trend": _trend_chart(summaries) if chart else None}


def _trend_chart(summaries: list[dict]):
    """The archive index's trend chart (the same function) of these entries; None for one."""
    if len(summaries) < 2:
        return None
    from reports import charts

    return charts.trend([s["created_at"] for s in summaries], {
        "accuracy": [s["accuracy"] for s in summaries],
        "worst-class recall": [s["worst_recall"] for s in summaries],
        "ECE": [s["ece"] for s in summaries]})


def _trend(before: dict | None, now: dict) -> dict:
    out = {}
    for key in ("accuracy", "worst_recall"):
        a, b = (before or {}).get(key), now.get(key)
        out[key] = None if a is None or b is None else f"{100 * (b - a):+.1f} pp"
    return out


def audit_view(bench: Workbench, name: str) -> dict:
    """An audit's sections, each number with its items link."""
    entry = bench.entry(name)
    r = entry.results
    c = r["checks"]
    perf = c.get("performance") or {}
    cm = perf.get("confusion_matrix") or {}
    labels = cm.get("labels") or []
    matrix = [{"true": t, "cells": [{"n": n, "link": items_link(name, split="eval", true=t,
                                                                  pred=p)}
                                     for p, n in zip(labels, row)]}
              for t, row in zip(labels, cm.get("counts") or [])]
    per_class = [{"cls": k, "recall": pct(v.get("recall")), "precision": pct(v.get("precision")),
                  "support": v.get("support"),
                  "recall_link": items_link(name, split="eval", true=k),
                  "wrong_link": items_link(name, split="eval", true=k, correct="false"),
                  "precision_link": items_link(name, split="eval", pred=k)}
                 for k, v in (c.get("per_class") or {}).items() if isinstance(v, dict)]
    groups = []
    for column, g in (c.get("groups") or {}).items():
        if not isinstance(g, dict) or "+" in column:  # an intersection: its parts' pages
            continue
        for value, rec in g.items():
            if value in GROUP_SUMMARY_KEYS or not isinstance(rec, dict):
                continue
            where = {f"meta__{column}": value}
            groups.append({"column": column, "group": value, "n": rec.get("n"),
                           "accuracy": pct(rec.get("accuracy")),
                           "link": items_link(name, split="eval", **where),
                           "classes": [{"cls": k, "recall": pct(v.get("recall")),
                                        "n": v.get("n"),
                                        "link": items_link(name, split="eval", true=k, **where)}
                                       for k, v in (rec.get("per_class") or {}).items()
                                       if isinstance(v, dict)]})
    rob = c.get("robustness") or {}
    corruptions = []
    for cname in rob.get("corruption_names") or []:
        for sev, rec in sorted((rob.get(cname) or {}).items()):
            if isinstance(rec, dict) and sev.startswith("severity_"):
                s = sev.removeprefix("severity_")
                corruptions.append({"corruption": cname, "severity": s,
                                    "accuracy": pct(rec.get("accuracy")),
                                    "flip_rate": pct(rec.get("flip_rate")),
                                    "link": items_link(name, split="eval",
                                                       flipped=f"{cname}.{s}")})
    slices = [{"property": s["property"], "lo": f"{s['lo']:.4g}", "hi": f"{s['hi']:.4g}",
               "n": s.get("n"), "accuracy": pct(s.get("accuracy")),
               "link": items_link(name, split="eval", **{
                   f"min__prop__{s['property']}": repr(float(s["lo"])),
                   f"max__prop__{s['property']}": repr(float(s["hi"]))})}
              for s in (c.get("slices") or {}).get("slices") or []
              if isinstance(s, dict) and s.get("lo") is not None]
    lists = [(label, items_link(name, **{key: "true"}), len(entry.sets.get(key, ())))
             for key, label in (("label_issue", "likely label issues"),
                                ("label_conflict", "label conflicts"),
                                ("near_duplicate", "near-duplicates"))]
    report = "report.html" in (entry.manifest or {})
    return {"name": name, "results": r, "accuracy": pct(perf.get("accuracy")),
            "n_items": perf.get("n_items"), "labels": labels, "matrix": matrix,
            "per_class": per_class, "groups": groups, "corruptions": corruptions,
            "slices": slices, "lists": lists, "flags": r.get("flags") or [],
            "gate": (r.get("gate") or {}).get("status"),
            "all_items": items_link(name), "wrong_items": items_link(name, split="eval",
                                                                     correct="false"),
            "report": f"/audits/{quote(name)}/files/report.html" if report else None,
            "others": [n for n in bench.names() if n != name]}


#: Columns the items page shows (the rest are in the JSON and on the item's page).
PAGE_COLUMNS = ("id", "item_id", "split", "true", "pred", "confidence",
                "confidence_calibrated", "ood_score")


def items_view(bench: Workbench, name: str, params: list[tuple[str, str]], page: dict) -> dict:
    """The items page: the rows as the report prints numbers (4 significant digits), the
    filters in force, a form whose fields hold them, and the pages before and after."""
    entry = bench.entry(name)
    params = [(k, v) for k, v in params if v != ""]  # a blank field filters nothing
    kept = [(k, v) for k, v in params if k != "offset"]
    meta = [c for c in entry.columns if c.startswith("meta.")]
    fields = [*meta, "true", "min.confidence"]  # the form's own fields

    def at(offset: int) -> str:
        return f"/audits/{quote(name)}/items?" + urlencode([*kept, ("offset", str(offset))])

    def shown(value):
        return f"{value:.4g}" if isinstance(value, float) else value

    columns = [c for c in PAGE_COLUMNS if c in entry.columns]
    nxt = page["offset"] + page["limit"]
    return {"name": name, "columns": columns,
            "page": {**page, "rows": [{c: shown(r.get(c)) for c in columns}
                                      for r in page["rows"]]},
            "filters": [{"key": k, "value": v} for k, v in params
                        if k not in ("limit", "offset", "sort")],
            "hidden": [{"key": k, "value": v} for k, v in kept if k not in fields],
            "values": {f: next((v for k, v in params if k == f), "") for f in fields},
            "meta": meta, "classes": (entry.results.get("model") or {}).get("classes") or [],
            "next": at(nxt) if nxt < page["total"] else None,
            "previous": at(max(0, page["offset"] - page["limit"])) if page["offset"] else None,
            "json": f"/api/audits/{quote(name)}/items?" + urlencode(params)}


def image_path(entry: Entry, row: dict) -> Path | None:
    """Where the audit read an item's image: its data folder (or manifest's) joined with
    the item's path (the caller checks the file's sha256 before using a byte of it)."""
    data = entry.results.get("data") or {}
    split = row.get("split")
    source = {"calibration": "calibration", "ood": "ood", "reference": "reference"}.get(
        split, "eval")
    record = data.get(source) if isinstance(data.get(source), dict) else data.get("eval")
    path = row.get("path")
    if not isinstance(path, str) or not path:
        return None
    if Path(path).is_absolute() or "://" in path:
        return Path(path) if "://" not in path else None
    root = (record or {}).get("root") or (data.get("eval") or {}).get("root")
    return Path(root) / path if isinstance(root, str) else None


def item_view(bench: Workbench, name: str, item_id: int) -> dict:
    entry = bench.entry(name)
    row = bench.item(name, item_id)
    classes = (entry.results.get("model") or {}).get("classes") or []
    proba = row.get("proba") or []
    corrupted = [{"name": k.removeprefix("corrupted."), "pred": v,
                  "flipped": v != row.get("pred")}
                 for k, v in row.items() if k.startswith("corrupted.")]
    listed = entry.manifest or {}
    cams = [a.get("file") for a in ((entry.results.get("checks") or {}).get("saliency") or {})
            .get("items") or [] if isinstance(a, dict) and a.get("id") == item_id]
    assets = [{"what": "Grad-CAM", "link": f"/audits/{quote(name)}/files/{quote(f)}"}
              for f in cams if isinstance(f, str) and f in listed]
    near = [k for k, paths in entry.sets.items() if row.get("path") in paths]
    path = row.get("path")
    partners = [{"path": other, "distance": p["distance"], "exact": p["exact"],
                 "link": items_link(name, path=other)}
                for p in near_pairs(entry.results)
                for mine, other in ((p["path"], p["other"]), (p["other"], p["path"]))
                if mine == path]
    conflicts = [{"path": i.get("path"), "label": i.get("label"),
                  "link": items_link(name, path=i.get("path"))}
                 for g in ((entry.results["checks"].get("labels") or {}).get("conflicts")
                           or {}).get("groups") or []
                 if any(isinstance(i, dict) and i.get("path") == path
                        for i in g.get("items") or [])
                 for i in g.get("items") or [] if isinstance(i, dict) and i.get("path") != path]
    return {"name": name, "row": row, "id": item_id,
            "probabilities": [{"cls": c, "p": f"{p:.4f}"} for c, p in zip(classes, proba)],
            "scores": {k: v for k, v in row.items() if k.startswith(("score.", "prop."))
                       or k in ("confidence", "confidence_calibrated", "confidence_review",
                                "ood_score")},
            "meta": {k: v for k, v in row.items() if k.startswith("meta.")},
            "corrupted": corrupted, "in_lists": near, "partners": partners,
            "conflicts": conflicts,
            "thumb": f"/audits/{quote(name)}/thumb/{item_id}", "assets": assets}


def compare_view(bench: Workbench, a: str, b: str) -> dict:
    """The metric changes as ``audit compare`` computes them (:func:`reports.compare
    .compare`, the same call) and the per-item flips from the two item tables."""
    from audit.core.itemtable import attach_items
    from reports.compare import compare, difference_lines, differences, shown_rows

    ea, eb = bench.entry(a), bench.entry(b)
    if a == b:
        raise NotFound("compare needs two different audits")
    ra, rb = (attach_items(dict(e.results), e.folder, missing_ok=True) for e in (ea, eb))
    rows, method = compare(ra, rb)
    flips = bench.flips(a, b)
    for items in flips["items"].values():
        for it in items:
            it["thumb"] = f"/audits/{quote(b)}/thumb/{it['id_b']}"
            it["link"] = f"/audits/{quote(b)}/items/{it['id_b']}"
    shown = shown_rows(rows)
    return {"a": a, "b": b, "rows": [r for r in shown if r["kind"] != "timing"],
            "method": method, "n_regressions": sum(r["regression"] for r in rows),
            "differences": difference_lines(differences(ra, rb)), "flips": flips}


