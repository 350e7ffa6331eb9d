"""What a new user meets: a nightly gate that never goes green on a failing model, items that
are the same however they are listed, labels that match the numbers, fast refusals and
progress on long work."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from audit import status_codes
from audit.cli import main
from tests.conftest import AUDIT_TF_PROBE, make_folder
from tests.test_bad_input import FAST, ROOT, one_line_error, run_cli

FAILING = '[[rule]]\nmetric = "performance.accuracy"\nop = ">="\nvalue = 1.01\n' \
          '[[rule]]\nmetric = "performance.n_items"\nop = ">="\nvalue = 1\n'


def test_if_changed_restates_a_failing_archived_verdict(tmp_path, tiny_model_file):
    data = make_folder(tmp_path / "data", per_class=6, seed=7)
    rules = tmp_path / "rules.toml"
    rules.write_text(FAILING)
    base = ["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
            str(tmp_path / "o"), "--archive", str(tmp_path / "arch"), "--gate", "--rules",
            str(rules), *FAST]
    assert main(base) == status_codes.GATE_FAILED
    junit = tmp_path / "skip.xml"
    rc, out, _ = run_cli(*base, "--if-changed", "--junit", str(junit))
    assert rc == status_codes.GATE_FAILED, out
    assert "skipped" in out and "000001-" in out and "FAIL" in out
    assert 'failures="1"' in junit.read_text()
    assert len(list((tmp_path / "arch").glob("0*"))) == 1  # not audited again
    # Without --gate it still only says so (exit 0), never a pass on its own.
    assert run_cli(*base[:-6], *FAST, "--if-changed")[0] == 0


@pytest.fixture(scope="module")
def listed_three_ways(tmp_path_factory, tiny_model_file):
    import random

    tmp = tmp_path_factory.mktemp("listing")
    data = make_folder(tmp / "data", per_class=8, seed=21)
    files = sorted(p for p in data.rglob("*.*"))
    rel = tmp / "data" / "rel.csv"
    rel.write_text("path,label\n" + "".join(
        f"{p.relative_to(data).as_posix()},{p.parent.name}\n" for p in files))
    shuffled = files[:]
    random.Random(3).shuffle(shuffled)
    absolute = tmp / "abs.csv"
    absolute.write_text("path,label\n" + "".join(f"{p},{p.parent.name}\n" for p in shuffled))
    cfg = tmp / "c.toml"
    cfg.write_text('[robustness]\ncorruptions = ["gaussian_noise", "occlusion"]\n'
                   "severities = [1, 3]\n")
    out = {}
    for name, source in (("folder", ["--data", str(data)]),
                         ("relative", ["--manifest", str(rel)]),
                         ("absolute", ["--manifest", str(absolute)]),
                         ("beam", ["--manifest", str(absolute), "--runner", "beam"])):
        if name == "beam":
            pytest.importorskip("apache_beam")
        assert main(["run", "--config", str(cfg), "--model", str(tiny_model_file), *source,
                     "--out", str(tmp / name), *FAST]) == 0
        out[name] = json.loads((tmp / name / "results.json").read_text())
    out["_dir"] = tmp
    return out


@pytest.mark.parametrize("name", ["relative", "absolute", "beam"])
def test_a_folder_and_a_manifest_of_the_same_files_agree(listed_three_ways, name):
    folder, other = listed_three_ways["folder"], listed_three_ways[name]
    for section in ("performance", "per_class", "fairness", "slices", "robustness",
                    "calibration", "ood"):
        assert json.dumps(other["checks"][section], sort_keys=True) == \
            json.dumps(folder["checks"][section], sort_keys=True), section
    assert other["data"]["eval"]["n_calibration"] == folder["data"]["eval"]["n_calibration"]


def test_compare_html_names_every_class(listed_three_ways, tmp_path):
    a, b = (listed_three_ways["_dir"] / n / "results.json" for n in ("folder", "relative"))
    html = tmp_path / "c.html"
    assert main(["compare", str(a), str(b), "--html", str(html)]) in (0, 1)
    text = html.read_text()
    assert "&lt;class&gt;" not in text and "<class>" not in text and "&lt;corruption" not in text
    assert "recall of glass" in text and "gaussian noise mean accuracy" in text


def _fresh(tmp_path: Path, name: str, content: bytes) -> Path:
    path = tmp_path / name
    path.write_bytes(content)
    return path


@pytest.mark.parametrize("make, needle", [
    (lambda d, m: ["--model", str(_fresh(d, "m.keras", b"hello"))], "not a loadable Keras"),
    (lambda d, m: ["--model", str(_fresh(d, "m.h5", b"hello"))], "not an HDF5 model file"),
    (lambda d, m: ["--model", str(_fresh(d, "m.tflite", b"hello world"))], "TFL3"),
    (lambda d, m: ["--model", str(_fresh(d, "m.keras", m.read_bytes()[:2000]))],
     "truncated or not a zip"),
    (lambda d, m: ["--model", str(d)], "is a folder"),
])
def test_a_bad_model_file_is_refused_in_under_two_seconds(tmp_path, tiny_model_file, make,
                                                          needle):
    data = make_folder(tmp_path / "data", per_class=2, seed=5)
    args = make(tmp_path, tiny_model_file)
    # Refused before TensorFlow is imported (the two seconds: bench/bench_fail_fast.py).
    refused_before_tensorflow(subprocess.run(
        [sys.executable, "-c", AUDIT_TF_PROBE, "run", *args, "--data", str(data), "--out",
         str(tmp_path / "o"), *FAST], cwd=ROOT, capture_output=True, text=True), needle)


@pytest.mark.parametrize("damage, needle", [
    (lambda d: (d / "banana").mkdir() or (d / "banana" / "b.jpg").write_bytes(b""),
     "classes the model does not know"),
    (lambda d: (d / "glass" / "notes.txt").write_text("not an image"), "notes.txt"),
    (lambda d: _cut(next((d / "glass").glob("*.jpg"))), "truncated"),
    (lambda d: _cut(next((d / "paper").glob("*.png"))), "truncated"),
])
def test_data_problems_are_refused_before_tensorflow(tmp_path, tiny_model_file, damage,
                                                     needle):
    data = make_folder(tmp_path / "data", per_class=2, seed=5)
    damage(data)
    refused_before_tensorflow(subprocess.run(
        [sys.executable, "-c", AUDIT_TF_PROBE, "run", "--model", str(tiny_model_file),
         "--data", str(data), "--out", str(tmp_path / "o"), *FAST], cwd=ROOT,
        capture_output=True, text=True), needle)


def _cut(path: Path) -> None:
    """Cut a file at half its bytes, as an interrupted copy leaves it."""
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])


def test_export_onnx_without_its_check_folder_is_refused_before_tensorflow(tmp_path):
    from audit.config import DEFAULT_MODEL

    refused_before_tensorflow(subprocess.run(
        [sys.executable, "-c", AUDIT_TF_PROBE, "export", str(DEFAULT_MODEL), "--onnx",
         str(tmp_path / "m.onnx")], cwd=ROOT, capture_output=True, text=True),
        "--calibration")


def refused_before_tensorflow(proc: subprocess.CompletedProcess, needle: str) -> None:
    """A child run under AUDIT_TF_PROBE: one error line naming ``needle``, TensorFlow
    never imported."""
    lines = proc.stderr.splitlines()
    assert lines and lines[-1] == "TF=0", proc.stderr
    one_line_error(proc.returncode, "\n".join(lines[:-1]), needle)


def test_the_review_threshold_says_which_confidence_it_reads(tmp_path, tiny_model_file):
    from bs4 import BeautifulSoup

    from reports.render import render_report

    data = make_folder(tmp_path / "data", per_class=6, seed=7)
    out = tmp_path / "o"
    assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                 str(out), "--quiet", "--no-sim"]) == 0
    res = json.loads((out / "results.json").read_text())
    for kind, expect in (("raw", "raw confidence"), ("calibrated", "(calibrated confidence)")):
        res["checks"]["calibration"]["review_confidence"] = kind
        text = BeautifulSoup(render_report(res, out), "html.parser").find(
            "section", id="calibration").get_text(" ")
        assert expect in text
        assert ("calibrated confidence" in text) == (kind == "calibrated")


def test_a_small_replay_shows_progress(tmp_path, tiny_model_file):
    data = make_folder(tmp_path / "data", per_class=2, seed=5)
    proc = subprocess.run([sys.executable, "-m", "audit", "run", "--model",
                           str(tiny_model_file), "--data", str(data), "--out",
                           str(tmp_path / "o"), "--no-report"], cwd=ROOT,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    for step in ("starting TensorFlow", "loading the model", "arm cycles"):
        assert step in proc.stderr, step
    assert "INFO: Created TensorFlow Lite" not in proc.stderr


def test_junit_without_gate_and_mistyped_flags(tmp_path):
    rc, _, err = run_cli("run", "--junit", str(tmp_path / "j.xml"))
    one_line_error(rc, err, "--junit")
    rc, _, err = run_cli("run", "--skip_bad")
    assert rc == status_codes.INPUT_ERROR and "did you mean --skip-bad" in err
    assert len(err.strip().splitlines()) == 2


def test_archive_show_by_number_and_its_approval(tmp_path, tiny_model_file):
    data = make_folder(tmp_path / "data", per_class=6, seed=7)
    arch = tmp_path / "arch"
    assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                 str(tmp_path / "o"), "--archive", str(arch), *FAST]) == 0
    rc, out, _ = run_cli("archive", "show", str(arch), "1")
    assert rc == 0 and "approval: not approved" in out
    shutil.rmtree(arch)


def test_debug_does_not_leak_into_the_callers_environment(tmp_path):
    import os

    assert main(["--debug", "gate", str(tmp_path / "missing.json")]) == \
        status_codes.INPUT_ERROR
    assert "WASTE_AUDIT_DEBUG" not in os.environ


def test_a_copied_default_config_runs_from_any_folder(tmp_path, monkeypatch):
    """`cp audit/default/audit.toml ./audit.toml && audit run`: the copy names the shipped
    model and images wherever it lies, and says the same audit as the default."""
    from audit.config import DEFAULT_CONFIG, load_config
    from audit.core.identity import content_sha256

    copy = tmp_path / "audit.toml"
    shutil.copy(DEFAULT_CONFIG, copy)
    monkeypatch.chdir(tmp_path)
    mine, shipped = load_config("audit.toml"), load_config(DEFAULT_CONFIG)
    assert mine == shipped
    assert Path(mine.model.path).is_file() and Path(mine.data.eval).is_dir()
    assert content_sha256(mine.model.path) == content_sha256(DEFAULT_CONFIG.parent / "model"
                                                             / "tiny.keras")
