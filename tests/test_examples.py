"""The shipped workflow examples parse as YAML and run the commands that exist."""

from __future__ import annotations

from pathlib import Path

import pytest

from audit.commands import COMMANDS

EXAMPLES = Path(__file__).resolve().parents[1] / "examples"


@pytest.mark.parametrize("name", ["gate-pull-request.yml", "scheduled-reaudit.yml"])
def test_workflow_parses_and_uses_real_commands(name):
    import yaml

    wf = yaml.safe_load((EXAMPLES / "github" / name).read_text())
    triggers = wf.get("on", wf.get(True))  # YAML 1.1 reads a bare `on` key as True
    assert triggers and wf["jobs"]
    runs = [s["run"] for job in wf["jobs"].values() for s in job["steps"] if "run" in s]
    audit_lines = [r for r in runs if r.strip().startswith("audit ")]
    assert audit_lines
    for line in audit_lines:
        assert line.split()[1] in COMMANDS
    if name == "scheduled-reaudit.yml":
        assert "schedule" in triggers and "push" in triggers
        assert any("--if-changed" in r for r in runs)


def test_crontab_line_has_five_time_fields():
    line = next(ln for ln in (EXAMPLES / "crontab.txt").read_text().splitlines()
                if ln and not ln.startswith("#"))
    fields = line.split()
    assert len(fields) > 6 and "--if-changed" in line
    assert all(f.replace("*", "").replace("/", "").isdigit() or f == "*" for f in fields[:5])
