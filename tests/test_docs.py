"""What the docs copy from the code is current: README's settings table and the published
schema are regenerated from the declarations (scripts/build_docs.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_generated_docs_are_current():
    proc = subprocess.run([sys.executable, "scripts/build_docs.py", "--check"], cwd=ROOT,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_readme_is_a_guide_of_at_most_about_300_lines():
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    assert len(text.splitlines()) <= 320
    for heading in ("## Two commands", "## Four ways", "## Commands", "## Configuration"):
        assert heading in text
    for link in ("docs/design.md", "docs/checks.md", "docs/classifier.md",
                 "docs/benchmarks.md", "docs/archive.md"):
        assert (ROOT / link).is_file(), link


def test_every_setting_is_documented_once():
    from audit.config_notes import settings_table

    rows = settings_table().splitlines()[2:]
    assert all(r.count("|") >= 4 and r.split("|")[3].strip() for r in rows)
    assert len(rows) == len({r.split("|")[1] for r in rows})
