"""The second hostile round: nothing a user owns is deleted, no exit 3, every input bounded,
and no signal leaves anything behind."""

from __future__ import annotations

import hashlib
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from audit import status_codes
from audit.cli import main
from tests.conftest import AUDIT_TF_PROBE, audit_until_staged, make_folder, write_image
from tests.test_bad_input import FAST, ROOT, one_line_error, run_cli


@pytest.fixture
def folder(tmp_path):
    return make_folder(tmp_path / "data", per_class=6, seed=7)


def test_an_out_folder_with_a_users_files_is_refused_and_kept(folder, tiny_model_file,
                                                               tmp_path):
    out = tmp_path / "o"
    (out / "data").mkdir(parents=True)
    (out / "results.json").write_text("{}")
    (out / "thesis.txt").write_text("three years")
    (out / "data" / "x.jpg").write_bytes(b"mine")
    rc, _, err = run_cli("run", "--model", str(tiny_model_file), "--data", str(folder),
                         "--out", str(out), *FAST)
    one_line_error(rc, err, "not an audit folder written by waste-audit")
    assert (out / "thesis.txt").read_text() == "three years"
    assert (out / "data" / "x.jpg").read_bytes() == b"mine"


def test_an_earlier_audit_is_replaced_but_a_file_added_to_it_is_not(folder, tiny_model_file,
                                                                     tmp_path):
    out = tmp_path / "o"
    args = ["run", "--model", str(tiny_model_file), "--data", str(folder), "--out", str(out),
            "--gate", "--rules", str(ROOT / "audit" / "default" / "smoke-rules.toml"),
            "--junit", str(out / "gate.xml"), *FAST]
    assert run_cli(*args)[0] in (0, 1)
    assert run_cli(*args)[0] in (0, 1)  # its own JUnit file inside --out is the audit's
    (out / "assets" / "notes.md").write_text("mine")
    rc, _, err = run_cli(*args)
    one_line_error(rc, err, "'assets/notes.md', which no audit wrote")
    assert (out / "assets" / "notes.md").read_text() == "mine"
    rc, _, err = run_cli("run", "--model", str(tiny_model_file), "--data", str(folder),
                         "--out", str(folder.parent), *FAST)
    one_line_error(rc, err, "is inside --out")


def test_degenerate_features_degrade_to_not_run_with_the_reason():
    from audit.checks import feature_ood
    from audit.config import Config
    from audit.pipeline.calibrate import fit_feature_ood

    same = np.ones((6, 8))
    labels = np.array([0, 0, 1, 1, 2, 2])
    with pytest.raises(ValueError, match="too few distinct"):
        feature_ood.fit(same, labels, 3, 2)
    params, rule, record, warnings, _ = fit_feature_ood(
        Config(), same, labels, np.zeros((6, 3)), {"review_temperature": 1.0}, 3)
    assert params is None and record["status"] == "not_run"
    assert "too few distinct" in record["reason"] and rule["score"] == "msp"
    # Duplicated rows (a folder of copies): the covariance is singular without a floor.
    rows = np.repeat(np.random.default_rng(0).normal(size=(4, 30)), 3, axis=0)
    fitted = feature_ood.fit(rows, np.repeat([0, 1, 0, 1], 3), 2, 2)
    assert np.all(np.isfinite(feature_ood.mahalanobis_score(fitted, rows)))
    cross = feature_ood.mahalanobis_cross_scores(rows, np.repeat([0, 1, 0, 1], 3), 2)
    assert np.all(np.isfinite(cross))


def test_a_crash_under_debug_exits_3_not_1(monkeypatch, capsys):
    import audit.commands.gate as gate_command

    def boom(args):
        raise RuntimeError("injected")

    monkeypatch.setattr(gate_command, "run", boom)
    assert main(["--debug", "gate", "x"]) == status_codes.UNKNOWN_ERROR
    err = capsys.readouterr().err
    assert "Traceback" in err and "internal error" in err


@pytest.fixture(scope="module")
def small_audit(shared_audit):
    """The shared small audit (read-only: tests copy it before changing it)."""
    return shared_audit()


@pytest.mark.parametrize("change, column", [
    (lambda f: f.drop(columns=["true"]), "'true'"),
    (lambda f: f.rename(columns={"pred": "prediction"}), "'pred'"),
    (lambda f: f.assign(id=f["id"].astype(str)), "'id' holds string"),
    (lambda f: f.assign(pred="banana"), "'pred' holds ['banana']"),
])
def test_an_altered_item_table_is_named_not_a_traceback(small_audit, tmp_path, change, column):
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(small_audit, out)
    table = out / "items.parquet"
    change(pd.read_parquet(table)).to_parquet(table)
    res = json.loads((out / "results.json").read_text())
    res["items_table"]["sha256"] = hashlib.sha256(table.read_bytes()).hexdigest()
    (out / "results.json").write_text(json.dumps(res))
    rc, _, err = run_cli("report", str(out / "results.json"), "--out", str(tmp_path / "r.html"))
    # The aggregates still render; the per-item views are left out, and the column named.
    assert rc == 0 and "Traceback" not in err
    assert "item table unavailable" in err and column in err
    assert column in (tmp_path / "r.html").read_text(encoding="utf-8").replace("&#39;", "'")
    rc, _, err = run_cli("sim", "--results", str(out / "results.json"), "--out",
                         str(tmp_path / "sim"))
    one_line_error(rc, err, column)


@pytest.mark.parametrize("key, value", [("speed_factor", "fast"), ("mode", "bogus"),
                                        ("workers", 0), ("layout", 3)])
def test_a_bad_sim_setting_in_a_results_file_is_exit_2(small_audit, tmp_path, key, value):
    """`audit sim` reads [sim] from the results.json it replays: validated as a settings
    file is (issue 44), one line naming the file and the setting, never exit 3."""
    import shutil

    out = tmp_path / "copy"
    shutil.copytree(small_audit, out)
    res = json.loads((out / "results.json").read_text())
    res["config"]["sim"][key] = value
    (out / "results.json").write_text(json.dumps(res))
    rc, _, err = run_cli("sim", "--results", str(out / "results.json"), "--out",
                         str(tmp_path / "sim"))
    one_line_error(rc, err, key)
    assert "results.json [sim]" in err


def test_every_item_is_accounted_for_once_in_every_split(tiny_model_file, tmp_path):
    data = make_folder(tmp_path / "data", per_class=8, seed=11)
    good = (data / "glass" / "glass_1.jpg").read_bytes()
    for k, cls in enumerate(("glass", "metal", "paper")):
        for i in range(3):  # a valid header, a truncated body: found only when decoded
            (data / cls / f"cut_{i}.jpg").write_bytes(good[: len(good) // 3 + k + i])
    out = tmp_path / "o"
    assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                 str(out), "--skip-bad", *FAST]) == 0
    res = json.loads((out / "results.json").read_text())
    ev = res["data"]["eval"]
    acc = ev["accounting"]
    assert acc["listed"] == 8 * 3 + 9 == ev["n_items"] + ev["n_bad_files"]
    assert acc["listed"] == (acc["bad"] + acc["excluded_leakage"] + acc["evaluated"]
                             + acc["calibration"] + acc["not_selected"])
    assert acc["bad"] == 9 and {b["path"].split("/")[1][:4] for b in ev["bad_files"]} == {"cut_"}
    table = pd.read_parquet(out / "items.parquet")
    assert len(table) == acc["evaluated"] + acc["calibration"] == ev["n_items"]


def test_file_uris_in_a_manifest_are_the_files_they_name(folder, tiny_model_file, tmp_path):
    rows = [{"path": p.resolve().as_uri(), "label": p.parent.name}
            for p in sorted(folder.rglob("*.*"))]
    manifest = tmp_path / "m.csv"
    pd.DataFrame(rows).to_csv(manifest, index=False)
    assert main(["run", "--model", str(tiny_model_file), "--manifest", str(manifest),
                 "--out", str(tmp_path / "o"), *FAST]) == 0
    res = json.loads((tmp_path / "o" / "results.json").read_text())
    assert res["data"]["eval"]["n_bad_files"] == 0 and res["data"]["eval"]["n_items"] == 18


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
def test_non_finite_rule_limits_are_refused(tmp_path, value):
    rules = tmp_path / "r.toml"
    rules.write_text(f'[[rule]]\nmetric = "performance.accuracy"\nop = ">="\nvalue = {value}\n')
    rc, _, err = run_cli("gate", "nothing.json", "--rules", str(rules))
    one_line_error(rc, err, "finite")
    rules.write_text(f'[[rule]]\nmetric = "performance.accuracy"\nmax_drop = {value}\n')
    rc, _, err = run_cli("gate", "nothing.json", "--rules", str(rules))
    one_line_error(rc, err, "finite")


def test_one_huge_cell_and_many_groups_stay_bounded(folder, tiny_model_file, tmp_path):
    files = sorted(folder.rglob("*.*"))
    rows = [{"path": str(p), "label": p.parent.name, "site": f"site-{i}",
             "camera": "x" * 1_000_000 if i == 0 else "cam"} for i, p in enumerate(files)]
    rows[1]["camera"] = "\u202e" + "evil"
    manifest = tmp_path / "m.csv"
    pd.DataFrame(rows).to_csv(manifest, index=False)
    cfg = tmp_path / "c.toml"
    cfg.write_text('[fairness]\ngroups = ["site", "camera"]\nmin_group_items = 2\n'
                   '[robustness]\ncorruptions = ["occlusion"]\nseverities = [1]\n')
    out = tmp_path / "o"
    # Its time (once a 2-minute limit here) is measured by bench/bench_fail_fast.py.
    assert main(["run", "--config", str(cfg), "--model", str(tiny_model_file), "--manifest",
                 str(manifest), "--out", str(out), "--quiet", "--no-sim"]) == 0
    assert (out / "results.json").stat().st_size < 2_000_000
    groups = json.loads((out / "results.json").read_text())["checks"]["groups"]
    from audit.core.paths import GROUP_SUMMARY_KEYS

    site = groups["site"]
    assert site["n_too_small"] >= 10 and len(site["too_small"]) <= 20
    listed = sum(1 for k in site if k not in GROUP_SUMMARY_KEYS)
    assert site["n_unlisted"] == site["n_groups"] - listed
    assert all(len(k) <= 64 for k in groups["camera"])
    html = (out / "report.html").read_text(encoding="utf-8")
    assert "\u202e" not in html
    table = pd.read_parquet(out / "items.parquet")  # the full value stays in the table
    assert table["meta.camera"].str.len().max() == 1_000_000


def test_many_bad_files_are_refused_before_tensorflow(tmp_path, tiny_model_file):
    data = make_folder(tmp_path / "data", per_class=2, seed=3)
    for i in range(3000):
        (data / "glass" / f"z{i:05d}.jpg").write_bytes(b"")
    proc = subprocess.run([sys.executable, "-c", AUDIT_TF_PROBE,
        "run", "--model", str(tiny_model_file), "--data", str(data), "--out",
        str(tmp_path / "o"), *FAST], cwd=ROOT, capture_output=True, text=True)
    assert proc.returncode == status_codes.INPUT_ERROR, proc.stderr
    assert "TF=0" in proc.stderr and "z0" in proc.stderr  # its time: bench/bench_fail_fast.py


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_signal_mid_audit_leaves_nothing_behind(folder, tiny_model_file, tmp_path, sig,
                                                  code):
    out = tmp_path / "o"
    proc = audit_until_staged(tiny_model_file, folder, out)
    time.sleep(0.3)
    proc.send_signal(sig)
    proc.wait(timeout=120)
    if proc.returncode == 0:
        pytest.skip("the audit finished before the signal landed")
    assert proc.returncode == code, proc.stderr.read()
    time.sleep(0.5)
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".o")], \
        list(tmp_path.iterdir())


def test_a_killed_runs_leftovers_are_cleared_by_the_next_run(folder, tiny_model_file,
                                                             tmp_path):
    from audit.core.outdir import Staging

    out = tmp_path / "o"
    # What SIGKILL leaves: a staging folder whose process is gone, a folder moved aside.
    dead = subprocess.run([sys.executable, "-c", (
        "import sys, os; sys.path.insert(0, sys.argv[2]); from audit.core.outdir import Staging; "
        "s = Staging(sys.argv[1]).__enter__(); open(s.path / 'items.parquet', 'w'); "
        "os._exit(0)"), str(out), str(ROOT)], capture_output=True, text=True)
    assert dead.returncode == 0, dead.stderr
    (tmp_path / ".o.waste-audit-old-0123456789ab").mkdir()
    mine = tmp_path / ".o.notes"  # a user's, by its name: never touched
    mine.mkdir()
    with Staging(out) as alive:  # a concurrent run that is still going
        assert main(["run", "--model", str(tiny_model_file), "--data", str(folder), "--out",
                     str(out), *FAST]) == 0
        left = {p.name for p in tmp_path.iterdir() if p.name.startswith(".o")}
        assert left == {".o.notes", alive.path.name}
    assert mine.is_dir()


def test_bidi_controls_in_names_are_stripped_from_the_report(tmp_path, tiny_model_file):
    data = make_folder(tmp_path / "data", per_class=6, seed=12)
    write_image(data / "glass" / "x\u202egpj.exe.jpg", (40, 160, 60), seed=99)
    out = tmp_path / "o"
    assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                 str(out), "--quiet", "--no-sim"]) == 0
    html = (out / "report.html").read_text(encoding="utf-8")
    assert not any(c in html for c in "\u202a\u202b\u202c\u202d\u202e\u2066\u2067\u2068\u2069")


def test_a_poisoned_litert_cache_file_is_removed_and_the_fallback_said(tiny_model_file,
                                                                      private_cache):
    from audit.config import DEFAULT_MODEL
    from model.engines import cache_dir, choose_engine, flatbuffer
    from model.store import load_classifier

    rng = np.random.default_rng(0)
    images = rng.integers(0, 256, (8, 32, 32, 3), dtype=np.uint8)
    clf = load_classifier(tiny_model_file)
    first = choose_engine(clf, "auto", images, 8)
    path = cache_dir() / first.record["flatbuffer"]
    other = load_classifier(DEFAULT_MODEL)
    # Another model's flatbuffer, at the tiny model's input size, with a matching .sha256.
    poison = flatbuffer(_resized(other.model, 32), other.preprocessing, 32, features=True)
    path.write_bytes(poison)
    path.with_suffix(".sha256").write_text(hashlib.sha256(poison).hexdigest())
    engine = choose_engine(clf, "auto", images, 8)
    assert engine.name == "keras" and "was removed" in engine.record["fallback"]
    assert not path.exists()
    assert choose_engine(clf, "auto", images, 8).name == "litert"  # converted afresh


def _resized(model, size: int):
    import keras

    inp = keras.Input((size, size, 3))
    x = keras.layers.Resizing(model.input_shape[1], model.input_shape[2])(inp)
    return keras.Model(inp, model(x))


def test_unused_settings_are_warned(folder, tiny_model_file, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text('[sim]\nlayout = "seed"\n[sim.custom]\nunit_m = 0.1\n'
                   '[run]\nbeam_options = ["direct_num_workers=2"]\n')
    rc, _, err = run_cli("run", "--config", str(cfg), "--model", str(tiny_model_file),
                         "--data", str(folder), "--out", str(tmp_path / "o"), *FAST)
    assert rc == 0, err
    assert "sim.custom is set but not used" in err and "run.beam_options is set but" in err


def test_no_command_writes_over_what_it_reads_or_into_an_archive_entry(small_audit, tmp_path,
                                                                       tiny_model_file):
    """Issue 42: report, gate, compare, attest and sim refuse (exit 2, nothing written) an
    output that is one of their inputs or inside an archive entry."""
    import shutil

    from tests.conftest import make_key

    out = tmp_path / "audit"
    shutil.copytree(small_audit, out)
    results = out / "results.json"
    key, _ = make_key(tmp_path / "keys", "alice")
    arch = tmp_path / "arch"
    assert main(["run", "--model", str(tiny_model_file), "--data",
                 str(small_audit.parent / "data"), "--out", str(tmp_path / "o"), "--archive",
                 str(arch), *FAST]) == 0
    entry = next(arch.glob("0*"))
    model_copy = tmp_path / "model.keras"
    shutil.copy(tiny_model_file, model_copy)
    before = {p: p.read_bytes() for p in (results, out / "items.parquet", model_copy)}
    for args, needle in [
        (["report", str(results), "--out", str(results)], "which this command reads"),
        (["report", str(results), "--out", str(out / "items.parquet")], "which this command"),
        (["gate", str(results), "--junit", str(results)], "which this command reads"),
        (["compare", str(results), str(results), "--html", str(results)], "which this command"),
        (["attest", str(results), "--key", str(key), "--out", str(results)], "which this"),
        (["attest", str(results), "--key", str(key), "--out", str(model_copy)],
         "is not an attestation"),
        (["report", str(entry / "results.json")], "inside the archive entry"),
        (["attest", str(entry / "results.json"), "--key", str(key)], "inside the archive entry"),
        (["sim", "--results", str(out), "--out", str(out)], "the audit it replays"),
        (["sim", "--results", str(entry), "--out", str(entry)], "the audit it replays"),
        (["sim", "--results", str(results), "--out", str(arch / "new")], "inside an archive"),
    ]:
        rc, _, err = run_cli(*args)
        one_line_error(rc, err, needle)
    assert all(p.read_bytes() == b for p, b in before.items())
    assert main(["archive", "verify", str(arch)]) == 0
    # A replay of an archive entry lands in a new folder; the entry stays intact.
    assert main(["sim", "--results", str(entry), "--out", str(tmp_path / "replayed"),
                 "--quiet"]) == 0
    assert json.loads((tmp_path / "replayed" / "results.json").read_text())["sim"]
    assert main(["archive", "verify", str(arch)]) == 0


def test_deeply_nested_json_and_toml_are_one_line_errors(small_audit, tmp_path,
                                                         tiny_model_file):
    """Issue 42: a RecursionError in any reader is exit 2 (a setting) or damage (the
    archive), never exit 3."""
    import shutil

    deep_json = "[" * 200_000 + "]" * 200_000
    cfg = tmp_path / "deep.toml"
    cfg.write_text("x = " + "[" * 200_000 + "]" * 200_000 + "\n")
    rc, _, err = run_cli("run", "--config", str(cfg), "--data", str(small_audit.parent / "data"))
    one_line_error(rc, err, "deep.toml")
    model = tmp_path / "m.keras"
    shutil.copy(tiny_model_file, model)
    (tmp_path / "m.keras.json").write_text(deep_json)
    rc, _, err = run_cli("run", "--model", str(model), "--data",
                         str(small_audit.parent / "data"), "--out", str(tmp_path / "o"), *FAST)
    one_line_error(rc, err, "m.keras.json")
    arch = tmp_path / "arch"
    assert main(["run", "--model", str(tiny_model_file), "--data",
                 str(small_audit.parent / "data"), "--out", str(tmp_path / "o2"), "--archive",
                 str(arch), *FAST]) == 0
    entry = next(arch.glob("0*"))
    (entry / "entry.json").write_text(deep_json)
    (entry / "attestation.intoto.json").write_text(deep_json)
    for cmd in (["verify", str(arch)], ["list", str(arch)], ["show", str(arch), "latest"],
                ["index", str(arch)]):
        rc, out, err = run_cli("archive", *cmd)
        assert rc in (0, status_codes.GATE_FAILED, status_codes.INPUT_ERROR), (cmd, err)
        assert "Traceback" not in err and "internal error" not in err, (cmd, err)
    assert run_cli("archive", "verify", str(arch))[0] == status_codes.GATE_FAILED


def test_compare_says_when_an_item_table_fails_its_check(small_audit, tmp_path):
    import shutil

    out = tmp_path / "b"
    shutil.copytree(small_audit, out)
    table = out / "items.parquet"
    data = bytearray(table.read_bytes())
    data[len(data) // 2] ^= 1
    table.write_bytes(bytes(data))
    rc, _, err = run_cli("compare", str(small_audit), str(out))
    assert rc in (0, status_codes.GATE_FAILED) and "Traceback" not in err
    assert f"{out}: item table unavailable" in err and "sha256" in err
