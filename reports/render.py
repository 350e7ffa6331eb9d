"""Render results.json (and its assets) into one self-contained HTML file."""

from __future__ import annotations

import base64
import mimetypes
import re
from pathlib import Path

from audit.core.files import atomic_write_text

#: Bidirectional controls (embeddings, overrides, isolates, marks): in a user's text (a
#: manifest cell, a file name) they would reorder what the page shows around them.
_BIDI = dict.fromkeys([0x061C, 0x200E, 0x200F, *range(0x202A, 0x202F),
                       *range(0x2066, 0x206A)])


#: The space between a digit and a short unit that follows it.
_UNIT_GAP = re.compile(r"(?<=\d) (?=(?:%|pp|J|s|m|ms|min|/min|bits|MiB|px)(?![\w/]))")


def strip_bidi(value):
    """Every text the templates print, without bidirectional control characters (a
    trusted ``|safe`` fragment stays trusted)."""
    if not isinstance(value, str):
        return value
    from markupsafe import Markup

    clean = value.translate(_BIDI)
    if isinstance(value, Markup):
        return Markup(clean)
    # A number and its unit stay on one line ("81.0 %", "+1.2 pp", "49.5 J"): a
    # no-break space, as a number printed in a narrow table cell needs.
    return _UNIT_GAP.sub("\u00a0", clean)


def _environment():
    from jinja2 import Environment, PackageLoader, StrictUndefined, select_autoescape

    return Environment(loader=PackageLoader("reports", "templates"),
                       autoescape=select_autoescape(enabled_extensions=("jinja2", "html")),
                       undefined=StrictUndefined, finalize=strip_bidi)


def asset_loader(results_dir: Path):
    """Map a path relative to the results folder to a data URI (None if missing)."""
    base = Path(results_dir).resolve()

    def load(rel: str) -> str | None:
        path = (base / rel).resolve()
        if base not in path.parents or not path.is_file():
            return None  # missing, or pointing outside the audit folder
        mime = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
        return f"data:{mime};base64," + base64.b64encode(path.read_bytes()).decode("ascii")

    return load


def render_report(results: dict, results_dir: str | Path) -> str:
    """The HTML text: the context built from ``results`` rendered in one call."""
    from audit.core.itemtable import attach_items
    from reports.context import build_context

    results = attach_items(results, results_dir, missing_ok=True)
    context = build_context(results, asset_loader(Path(results_dir)))
    return _environment().get_template("report.html.jinja2").render(**context)


def write_report(results: dict, results_dir: str | Path, out: str | Path) -> Path:
    """Render and write atomically; returns the path written."""
    return atomic_write_text(out, render_report(results, results_dir))
