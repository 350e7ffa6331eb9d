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
    assert len(fields) > 6 and "--if-changed" in line and "%" not in line  # cron's newline
    assert all(f.replace("*", "").replace("/", "").isdigit() or f == "*" for f in fields[:5])


@pytest.mark.parametrize("status", [0, 1, 2])
def test_the_crontab_job_prints_only_when_the_audit_fails(tmp_path, status):
    """cron mails whatever a job prints: the shipped line is silent on exit 0 and prints
    the exit status and the log otherwise. Its shell runs as cron runs it, with the audit
    replaced by a stand-in that prints like one and exits ``status``."""
    import subprocess

    line = next(ln for ln in (EXAMPLES / "crontab.txt").read_text().splitlines()
                if ln and not ln.startswith("#"))
    command = line.split(None, 5)[5]
    fake = tmp_path / ".venv" / "bin" / "audit"
    fake.parent.mkdir(parents=True)
    fake.write_text(f"#!/bin/sh\necho 'summary table'\nexit {status}\n")
    fake.chmod(0o755)
    command = command.replace("/srv/sorting-cell", str(tmp_path)).replace(
        "/var/tmp/", f"{tmp_path}/")
    proc = subprocess.run(["/bin/sh", "-c", command], capture_output=True, text=True)
    printed = proc.stdout + proc.stderr
    if status == 0:
        assert printed == ""
    else:
        assert f"exited {status}" in printed and "summary table" in printed


def _steps(name: str) -> list[str]:
    import yaml

    wf = yaml.safe_load((EXAMPLES / "github" / name).read_text())
    return [s["run"] for job in wf["jobs"].values() for s in job["steps"] if "run" in s]


def _local(step: str, remote: Path) -> str:
    """A workflow step as it runs here: GitHub's expressions replaced by local values."""
    import re

    step = step.replace('"https://x-access-token:${{ github.token }}@github.com/'
                        '${{ github.repository }}"', str(remote))
    step = step.replace("${{ secrets.AUDIT_ATTESTATION_KEY }}", "")
    assert "${{" not in step, step
    return re.sub(r"\s*\n\s*", " ", step.strip())


def test_scheduled_reaudit_runs_twice_with_the_baseline_carried_over(tmp_path,
                                                                     tiny_model_file):
    """The scheduled workflow's own steps, run twice against a local git remote: the
    archive survives between runs (on its branch), a reviewer's signed approval made in
    between is the second run's baseline, and the archive verifies."""
    import json
    import os
    import shutil
    import subprocess
    import sys

    from tests.conftest import make_folder, make_key

    repo = tmp_path / "model-repo"
    data = make_folder(repo / "data", per_class=6, seed=7)
    shutil.copy(tiny_model_file, repo / "m.keras")
    shutil.copy(str(tiny_model_file) + ".json", repo / "m.keras.json")
    shutil.copy(EXAMPLES / "github" / "archive-branch.sh", repo / "archive-branch.sh")
    (repo / "audit.toml").write_text(
        f'seed = 0\n[model]\npath = "m.keras"\n[data]\neval = "{data.name}"\n'
        '[sim]\nenabled = false\n[report]\nenabled = false\n')
    (repo / "audit-rules.toml").write_text(
        '[[rule]]\nmetric = "performance.n_items"\nop = ">="\nvalue = 1\n'
        '[[rule]]\nmetric = "performance.accuracy"\nmax_drop = 1.0\n')
    reviewer, line = make_key(tmp_path / "reviewer", "reviewer")
    (repo / "allowed_signers").write_text(line + "\n")
    ci_key, _ = make_key(tmp_path / "ci", "ci")
    remote = tmp_path / "remote.git"
    subprocess.run(["git", "init", "--quiet", "--bare", str(remote)], check=True)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}:{os.environ['PATH']}",
           "RUNNER_TEMP": str(tmp_path / "runner"), "KEY": ci_key.read_text()}
    steps = [_local(s, remote) for s in _steps("scheduled-reaudit.yml")
             if not s.startswith("pip install")]

    def job() -> None:
        shutil.rmtree(repo / "audit-archive", ignore_errors=True)  # a fresh runner
        shutil.rmtree(repo / "audit-out", ignore_errors=True)
        (tmp_path / "runner").mkdir(exist_ok=True)
        for step in steps:
            proc = subprocess.run(["bash", "-c", step], cwd=repo, env=env,
                                  capture_output=True, text=True)
            assert proc.returncode == 0, (step, proc.stdout, proc.stderr)

    job()
    # Between runs a reviewer signs the first audit off, from their own clone.
    review = tmp_path / "review"
    subprocess.run(["git", "clone", "--quiet", "--branch", "audit-archive", str(remote),
                    str(review)], check=True)
    from audit.cli import main

    assert main(["archive", "approve", str(review / "archive"), "latest", "--key",
                 str(reviewer), "--allowed-signers", str(repo / "allowed_signers")]) == 0
    subprocess.run(["bash", str(repo / "archive-branch.sh"), "save", str(review)],
                   check=True, env=env)
    # The model is retrained (a new seed stands in): the second run audits it again.
    (repo / "audit.toml").write_text((repo / "audit.toml").read_text().replace(
        "seed = 0", "seed = 1"))
    job()
    results = json.loads((repo / "audit-out" / "results.json").read_text())
    gate = results["gate"]
    assert gate["baseline"] is not None and "approved by reviewer@example.org" in \
        gate["baseline_note"]
    assert any(r["kind"] == "change" and r["status"] == "pass" for r in gate["rules"])
    assert (repo / "audit-out" / "attestation.intoto.json").is_file()
    entries = sorted(p.name for p in (repo / "audit-archive" / "archive").glob("0*"))
    assert len(entries) == 2
    # Nothing changed: the third run skips, and what it uploads is the archived audit it
    # re-judged (its gate's JUnit file is this run's).
    job()
    archive = repo / "audit-archive" / "archive"
    assert sorted(p.name for p in archive.glob("0*")) == entries
    assert (repo / "audit-out" / "results.json").read_bytes() == (
        archive / entries[-1] / "results.json").read_bytes()
    assert (repo / "audit-out" / "gate.xml").is_file()


def test_the_custom_cell_example_is_a_valid_layout_in_reach():
    import math

    from audit.config import load_config
    from sim.layouts import layout_from_config

    config = load_config(EXAMPLES / "sim-custom.toml")
    classes = ["cardboard", "glass", "metal", "paper", "plastic", "trash"]
    layout = layout_from_config(config.to_dict()["sim"], classes)
    assert layout.name == "custom"
    assert all(math.hypot(*xy) < 0.855 for xy in layout.bins_m().values())
