"""The archive's index.html: a table of every audit and trend charts."""

from __future__ import annotations

from reports import charts


def render_index(rows: list[dict], root: str) -> str:
    """HTML for the archive index (rows from ``Archive.write_index``)."""
    from reports.render import _environment

    trend = None
    whole = [r for r in rows if not r.get("damaged")]
    if whole:
        trend = charts.trend([r["created_at"] for r in whole], {
            "accuracy": [r["accuracy"] for r in whole],
            "worst-class recall": [r["worst_recall"] for r in whole],
            "ECE": [r["ece"] for r in whole]})
    return _environment().get_template("index.html.jinja2").render(rows=rows, root=root,
                                                                   trend=trend)
