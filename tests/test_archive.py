"""The reviewer archive: append order, manifests, an append-only log, crashes, damage."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from audit import status_codes
from audit.cli import main
from reports.archive import CRASH_ENV, STEPS, Archive

ROOT = Path(__file__).resolve().parents[1]


def fake_audit(folder: Path, accuracy: float = 0.9, stamp: str = "2026-12-14T05:00:00Z") -> dict:
    """A minimal audit folder: results.json, report.html and one asset."""
    results = {
        "created_at": stamp,
        "model": {"file": "m.keras", "sha256": "ab" * 32},
        "data": {"eval": {"fingerprint": "cd" * 32, "root": "data"}},
        "checks": {"performance": {"accuracy": accuracy},
                   "fairness": {"worst_class": "glass", "worst_recall": 0.8},
                   "calibration": {"ece": 0.05, "ece_after": 0.03}},
        "sim": None, "gate": {"status": "pass", "enforced": True},
    }
    (folder / "assets").mkdir(parents=True, exist_ok=True)
    (folder / "results.json").write_text(json.dumps(results))
    (folder / "report.html").write_text("<html>report</html>")
    (folder / "assets" / "a.jpg").write_bytes(b"\xff\xd8jpeg")
    return results


@pytest.fixture
def archive(tmp_path):
    audit = tmp_path / "audit"
    results = fake_audit(audit)
    arch = Archive(tmp_path / "arch")
    for _ in range(3):
        arch.add(audit, results)
    return arch, audit, results


def verify(arch: Archive, *extra) -> tuple[int, str]:
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["archive", "verify", str(arch.root), *extra])
    return rc, buf.getvalue()


def test_intact_archive_verifies_and_prints_its_head(archive):
    arch, _, _ = archive
    rc, text = verify(arch)
    assert rc == 0 and "3 entries" in text
    head = arch.head()
    assert f"head {head}" in text
    assert verify(arch, "--head", head)[0] == 0


@pytest.mark.parametrize("edit, expect", [
    (lambda e: (e / "report.html").write_text("<html>changed</html>"), "report.html was changed"),
    (lambda e: (e / "assets" / "a.jpg").write_bytes(b"\xff\xd8other"), "assets/a.jpg was changed"),
    (lambda e: (e / "assets" / "a.jpg").unlink(), "assets/a.jpg is missing"),
    (lambda e: (e / "extra.txt").write_text("x"), "extra.txt was added"),
    (lambda e: _edit_json(e / "entry.json", lambda d: d["summary"].update(accuracy=1.0)),
     "entry.json was changed"),
    (lambda e: (e / "entry.json").write_text('{"summ'), "entry.json was changed"),
    (lambda e: (e / "results.json").unlink(), "results.json is missing"),
])
def test_every_edit_to_an_entry_is_named(archive, edit, expect):
    arch, _, _ = archive
    second = arch.entries()[1]
    edit(second)
    rc, text = verify(arch)
    assert rc == status_codes.GATE_FAILED
    assert f"{second.name}: {expect}" in text


def _edit_json(path: Path, change) -> None:
    data = json.loads(path.read_text())
    change(data)
    path.write_text(json.dumps(data))


def test_results_edited_with_manifest_recomputed_is_caught_by_the_log(archive):
    from audit.core.provenance import sha256_file

    arch, _, _ = archive
    last = arch.entries()[-1]
    _edit_json(last / "results.json", lambda d: d["checks"]["performance"].update(accuracy=1.0))
    _edit_json(last / "manifest.json",
               lambda d: d["files"].update({"results.json": sha256_file(last / "results.json")}))
    rc, text = verify(arch)
    assert rc == 1 and "manifest.json was edited" in text


def test_last_entry_deleted_and_log_line_removed_is_caught_by_head(archive):
    arch, _, _ = archive
    head = arch.head()
    last = arch.entries()[-1]
    shutil.rmtree(last)
    lines = arch.log_path.read_text().splitlines(keepends=True)
    arch.log_path.write_text("".join(lines[:-1]))
    assert verify(arch)[0] == 0  # consistent from inside: only an outside head catches it
    rc, text = verify(arch, "--head", head)
    assert rc == 1 and "is not in chain.jsonl" in text


def test_deleted_last_entry_stays_detected_after_another_append(archive):
    arch, audit, results = archive
    shutil.rmtree(arch.entries()[-1])
    rc, text = verify(arch)
    assert rc == 1 and "entry folder is missing" in text
    arch.add(audit, results)
    rc, text = verify(arch)
    assert rc == 1 and "entry folder is missing" in text


def test_log_edits_are_caught(archive):
    arch, _, _ = archive
    lines = arch.log_path.read_text().splitlines(keepends=True)
    # re-order
    arch.log_path.write_text(lines[1] + lines[0] + lines[2])
    assert "does not link" in verify(arch)[1]
    # edit a field
    rec = json.loads(lines[1])
    rec["entry"] = rec["entry"].replace("000002", "000009")
    arch.log_path.write_text(lines[0] + json.dumps(rec) + "\n" + lines[2])
    text = verify(arch)[1]
    assert "link hash does not match" in text and "not in chain.jsonl" in text
    # a middle line removed
    arch.log_path.write_text(lines[0] + lines[2])
    text = verify(arch)[1]
    assert "sequence number 3" in text
    # an entry folder copied in by hand
    arch.log_path.write_text("".join(lines))
    shutil.copytree(arch.entries()[0], arch.root / "000004-forged")
    assert "000004-forged: entry folder not in chain.jsonl" in verify(arch)[1]


def test_four_concurrent_appends_all_land_in_a_valid_chain(tmp_path):
    audit = tmp_path / "audit"
    fake_audit(audit)
    code = ("import json, sys; from reports.archive import Archive; "
            "Archive(sys.argv[1]).add(sys.argv[2], json.load(open(sys.argv[2] + "
            "'/results.json')))")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "arch"), str(audit)],
                              cwd=ROOT) for _ in range(4)]
    assert [p.wait(timeout=120) for p in procs] == [0, 0, 0, 0]
    arch = Archive(tmp_path / "arch")
    assert [e.name[:6] for e in arch.entries()] == ["000001", "000002", "000003", "000004"]
    assert arch.verify() == []


@pytest.mark.parametrize("step", STEPS)
def test_a_kill_at_any_step_leaves_a_consistent_archive(archive, step):
    arch, audit, results = archive
    code = ("import json, sys; from reports.archive import Archive; "
            "Archive(sys.argv[1]).add(sys.argv[2], json.load(open(sys.argv[2] + "
            "'/results.json')))")
    env = {**os.environ, CRASH_ENV: step}
    proc = subprocess.run([sys.executable, "-c", code, str(arch.root), str(audit)], cwd=ROOT,
                          env=env, timeout=120)
    assert proc.returncode == -9  # SIGKILL
    assert arch.verify() == [], step
    n = len(arch.entries())
    assert n == (3 if step == "entry_written" else 4)
    arch.add(audit, results)
    assert arch.verify() == []
    assert len(arch.entries()) == n + 1
    assert not [p for p in arch.root.iterdir() if p.name.startswith(".tmp")]


def test_damage_is_reported_and_list_still_lists(archive, capsys, tmp_path):
    from tests.conftest import make_key

    arch, _, _ = archive
    first, second, _ = arch.entries()
    key, line = make_key(tmp_path / "keys", "rev")
    (tmp_path / "signers").write_text(line + "\n")
    assert main(["archive", "init", str(arch.root), "--allowed-signers",
                 str(tmp_path / "signers")]) == 0
    assert main(["archive", "approve", str(arch.root), first.name, "--key", str(key)]) == 0
    (second / "entry.json").write_text('{"trunc')
    shutil.rmtree(first)
    capsys.readouterr()
    assert main(["archive", "list", str(arch.root)]) == 0
    out = capsys.readouterr().out
    assert "DAMAGED" in out and "approval cannot be trusted" in out
    rc, text = verify(arch)
    assert rc == 1 and f"approved entry {first.name}: its manifest is missing" in text
    assert f"{second.name}: entry.json was changed" in text


def test_a_legacy_archive_is_verified_then_converted_once(tmp_path, capsys):
    # The format before the log: <time>-<sha8>/ folders, entry.json linking by name.
    from audit.core.files import atomic_write_json
    from audit.core.provenance import sha256_file
    from reports.archive import summarise

    root = tmp_path / "arch"
    audit = tmp_path / "audit"
    results = fake_audit(audit)
    prev = None
    for k in range(2):
        e = root / f"20261214T05000{k}Z-abababab"
        shutil.copytree(audit, e)
        atomic_write_json(e / "entry.json", {
            "entry": e.name, "results_sha256": sha256_file(e / "results.json"),
            "previous": prev.name if prev else None,
            "previous_results_sha256": sha256_file(prev / "results.json") if prev else None,
            "summary": summarise(results)})
        prev = e
    atomic_write_json(root / "chain.json", {"head": prev.name, "count": 2,
                                            "head_results_sha256": sha256_file(
                                                prev / "results.json")})
    arch = Archive(root)
    assert arch.verify() == []
    arch.add(audit, results)
    assert "converted 2 entries" in capsys.readouterr().out
    assert [e.name for e in arch.entries()][:2] == [
        "20261214T050000Z-abababab", "20261214T050001Z-abababab"]
    assert arch.verify() == [] and len(arch.entries()) == 3
    arch.add(audit, results)
    assert "converted" not in capsys.readouterr().out


def test_a_tampered_legacy_archive_is_not_converted(tmp_path):
    from reports.archive import ArchiveError

    root = tmp_path / "arch"
    audit = tmp_path / "audit"
    results = fake_audit(audit)
    (root / "20261214T050000Z-abababab").mkdir(parents=True)
    (root / "20261214T050000Z-abababab" / "entry.json").write_text("{broken")
    (root / "chain.json").write_text("{}")
    assert any("unreadable" in p for p in Archive(root).verify())
    with pytest.raises(ArchiveError, match="cannot be converted"):
        Archive(root).add(audit, results)


def test_a_damaged_entry_does_not_stop_the_next_append(archive):
    arch, audit, results = archive
    (arch.entries()[0] / "entry.json").write_text("{")
    arch.add(audit, results)  # index.html is regenerated with the damaged row marked
    assert "DAMAGED" in (arch.root / "index.html").read_text()
    assert len(arch.entries()) == 4


def test_append_to_an_archive_whose_log_was_deleted_is_refused(archive):
    from reports.archive import ArchiveError

    arch, audit, results = archive
    arch.log_path.unlink()
    assert verify(arch)[0] == 1
    with pytest.raises(ArchiveError, match="not in chain.jsonl"):
        arch.add(audit, results)
    assert len(list(arch.root.glob("0*"))) == 3
