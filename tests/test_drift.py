"""Drift against a reference audit: found between a folder and its brightness-shifted copy,
not between two random halves of one set."""

from __future__ import annotations

import json

import numpy as np
import pytest

from audit import status_codes
from audit.checks import drift
from audit.cli import main
from tests.conftest import FAST


def test_mmd_keeps_halves_of_one_set_and_rejects_a_shift():
    """Over several seeds, random halves of one sample pass at alpha = 0.05 (most of
    them: a level-0.05 test rejects 5 % of the time), a shifted sample never does."""
    passed = 0
    for seed in range(6):
        rng = np.random.default_rng(seed)
        x = rng.normal(size=(120, 16))
        half = rng.permutation(120)
        p = drift.mmd_test(x[half[:60]], x[half[60:]], permutations=200, seed=seed)["p_value"]
        passed += p > 0.05
        shifted = drift.mmd_test(x[:60], rng.normal(size=(60, 16)) + 0.8, permutations=200,
                                 seed=seed)
        assert shifted["p_value"] < 0.05, seed
    assert passed >= 5
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(200, 8)), rng.normal(size=(200, 8))
    assert drift.domain_auroc(a, b) < 0.65 < drift.domain_auroc(a, b + 1.0)


def test_property_psi_and_class_mix():
    rng = np.random.default_rng(1)
    ref = {"brightness": rng.normal(120, 10, 300)}
    same = drift.property_drift(ref, {"brightness": rng.normal(120, 10, 300)})["brightness"]
    moved = drift.property_drift(ref, {"brightness": rng.normal(160, 10, 300)})["brightness"]
    assert same["p_value"] > 0.01 and same["psi"] < 0.1
    assert moved["p_value"] < 1e-6 and moved["psi"] > 0.25 and moved["ks"] > 0.8
    mix = drift.class_mix({"a": 50, "b": 50, "c": 0}, {"a": 90, "b": 10, "c": 0})
    assert mix["p_value"] < 1e-6 and mix["classes"] == ["a", "b"]


@pytest.fixture(scope="module")
def reference_audit(tmp_path_factory):
    from audit.config import DEFAULT_DIR, DEFAULT_MODEL

    tmp = tmp_path_factory.mktemp("drift")
    out = tmp / "ref"
    assert main(["run", "--model", str(DEFAULT_MODEL), "--data", str(DEFAULT_DIR / "images"),
                 "--out", str(out), *FAST]) == 0
    return tmp, out


@pytest.fixture(scope="module")
def shifted_images(reference_audit):
    """The embedded images at half their brightness."""
    from PIL import Image, ImageEnhance

    from audit.config import DEFAULT_DIR

    shifted = reference_audit[0] / "shifted"
    for p in sorted((DEFAULT_DIR / "images").rglob("*.jpg")):
        dst = shifted / p.parent.name / p.name
        dst.parent.mkdir(parents=True, exist_ok=True)
        ImageEnhance.Brightness(Image.open(p).convert("RGB")).enhance(0.5).save(dst)
    return shifted


def test_a_brightness_shifted_copy_drifts(reference_audit, shifted_images):
    from audit.config import DEFAULT_MODEL

    tmp, ref = reference_audit
    shifted = shifted_images
    out = tmp / "cur"
    assert main(["run", "--model", str(DEFAULT_MODEL), "--data", str(shifted), "--reference",
                 str(ref / "results.json"), "--out", str(out), *FAST]) == 0
    results = json.loads((out / "results.json").read_text())
    d = results["checks"]["drift"]
    # Every image property moves; the tiny model's 64-d features are nearly invariant to
    # brightness (its embedding test is not asserted: measured p = 0.16 here).
    assert set(d["drifted"]["properties"]) >= {"brightness", "contrast"}
    assert d["properties"]["brightness"]["psi"] > 0.25
    assert d["embedding"]["status"] == "complete" and 0 < d["embedding"]["p_value"] <= 1
    assert "property_drift" in {f["code"] for f in results["flags"]}
    rules = tmp / "rules.toml"
    rules.write_text('[[rule]]\nmetric = "drift.properties.brightness.p_value"\nop = ">="\n'
                     'value = 0.05\n')
    assert main(["gate", str(out / "results.json"), "--rules", str(rules)]) == 1


def test_a_folder_reference_is_scored_then(reference_audit, shifted_images):
    """A folder of images (the training folder, say) as the reference: its items are
    scored in the same audit, at most max_items of them."""
    from audit.config import DEFAULT_DIR, DEFAULT_MODEL

    out = reference_audit[0] / "vs_folder"
    assert main(["run", "--model", str(DEFAULT_MODEL), "--data", str(shifted_images),
                 "--reference",
                 str(DEFAULT_DIR / "images"), "--out", str(out), *FAST]) == 0
    d = json.loads((out / "results.json").read_text())["checks"]["drift"]
    assert d["reference_kind"] == "folder" and d["n_reference"] == 150
    assert set(d["drifted"]["properties"]) >= {"brightness", "contrast"}
    assert d["embedding"]["status"] == "complete"


def test_the_same_items_do_not_drift(reference_audit):
    from audit.config import DEFAULT_DIR, DEFAULT_MODEL

    tmp, ref = reference_audit
    out = tmp / "same"
    assert main(["run", "--model", str(DEFAULT_MODEL), "--data", str(DEFAULT_DIR / "images"),
                 "--reference", str(ref), "--out", str(out), *FAST]) == 0
    d = json.loads((out / "results.json").read_text())["checks"]["drift"]
    assert not d["drifted"]["embedding"] and not d["drifted"]["properties"]
    assert d["embedding"]["p_value"] > 0.5


def test_a_missing_reference_is_refused_before_any_work(tmp_path, capsys):
    code = main(["run", "--reference", str(tmp_path / "nope.json"), "--out",
                 str(tmp_path / "o"), *FAST])
    assert code == status_codes.INPUT_ERROR
    err = capsys.readouterr().err
    assert "nope.json" in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()


def _unlabelled_manifest(folder, path):
    """A manifest of every image under ``folder`` with no label column."""
    rows = sorted(str(p) for p in folder.rglob("*.jpg"))
    path.write_text("path,site\n" + "".join(f"{r},north\n" for r in rows))
    return path


def test_a_label_free_manifest_gets_a_drift_and_ood_audit_only(reference_audit, shifted_images):
    """No label column: performance checks are null with the reason, drift runs, and the
    OOD review rule is fitted on the reference audit's (labelled) calibration items."""
    from audit.config import DEFAULT_MODEL
    from audit.core.itemtable import load_table

    tmp, ref = reference_audit
    out = tmp / "label_free"
    manifest = _unlabelled_manifest(shifted_images, tmp / "unlabelled.csv")
    assert main(["run", "--model", str(DEFAULT_MODEL), "--manifest", str(manifest),
                 "--reference", str(ref), "--out", str(out), "--quiet", "--no-sim"]) == 0
    results = json.loads((out / "results.json").read_text())
    checks = results["checks"]
    assert results["data"]["eval"]["label_free"] is True
    assert all(checks[k] is None for k in ("performance", "per_class", "fairness",
                                           "robustness", "calibration", "slices"))
    assert "label_free" in {f["code"] for f in results["flags"]}
    assert results["model"]["features"]["fitted_on"] == "the reference audit's calibration items"
    d = checks["drift"]
    assert set(d["drifted"]["properties"]) >= {"brightness", "contrast"}
    u = d["unfamiliar"]
    assert u["status"] == "complete" and u["n"] == 150 and 0 <= u["share"] <= 1
    assert u["fitted_on"] == "the reference audit's calibration items"
    table = load_table(results, out)
    scores = table.loc[table["split"] == "eval", "ood_score"].to_numpy(float)
    # The unfamiliar share recomputes from the item table.
    assert u["share"] == np.mean(scores < u["threshold"])
    assert not [c for c in table.columns if c.startswith("corrupted.")]  # no wasted passes
    html = (out / "report.html").read_text()
    assert "Not run: label-free audit" in html and "unfamiliar items" in html
    # A performance rule is skipped with the reason; a drift rule is evaluated.
    rules = tmp / "label_free_rules.toml"
    rules.write_text('[[rule]]\nmetric = "performance.accuracy"\nop = ">="\nvalue = 0.5\n\n'
                     '[[rule]]\nmetric = "drift.unfamiliar.share"\nop = "<="\nvalue = 1.0\n')
    assert main(["gate", str(out / "results.json"), "--rules", str(rules)]) == 0
    assert main(["gate", str(out / "results.json"), "--rules", str(rules), "--strict"]) == 1


def test_a_label_free_audit_of_the_reference_items_keeps_the_expected_share(reference_audit):
    """The reference's own items, unlabelled: no drift, and about 1 - coverage of them go to
    review (the rule was fitted on in-distribution items)."""
    from audit.config import DEFAULT_DIR, DEFAULT_MODEL

    tmp, ref = reference_audit
    out = tmp / "label_free_same"
    manifest = _unlabelled_manifest(DEFAULT_DIR / "images", tmp / "same.csv")
    assert main(["run", "--model", str(DEFAULT_MODEL), "--manifest", str(manifest),
                 "--reference", str(ref), "--out", str(out), *FAST]) == 0
    d = json.loads((out / "results.json").read_text())["checks"]["drift"]
    assert not d["drifted"]["properties"] and not d["drifted"]["embedding"]
    assert d["unfamiliar"]["share"] <= 0.2 and not d["drifted"]["unfamiliar"]


def test_a_label_free_audit_with_nothing_to_compare_is_refused(tmp_path, capsys):
    from audit.config import DEFAULT_DIR, DEFAULT_MODEL

    manifest = _unlabelled_manifest(DEFAULT_DIR / "images", tmp_path / "m.csv")
    code = main(["run", "--model", str(DEFAULT_MODEL), "--manifest", str(manifest),
                 "--out", str(tmp_path / "o"), *FAST])
    assert code == status_codes.INPUT_ERROR
    err = capsys.readouterr().err
    assert "m.csv has no labelled items" in err and "--reference" in err
    assert "Traceback" not in err and not (tmp_path / "o").exists()


def test_a_drift_rule_without_a_reference_is_skipped_not_an_error(reference_audit, tmp_path):
    tmp, ref = reference_audit
    rules = tmp_path / "rules.toml"
    rules.write_text('[[rule]]\nmetric = "drift.embedding.p_value"\nop = ">="\nvalue = 0.05\n'
                     '\n[[rule]]\nmetric = "saliency.background_share"\nop = "<="\n'
                     'value = 0.9\n\n[[rule]]\nmetric = "performance.accuracy"\nop = ">="\n'
                     'value = 0.0\n')
    assert main(["gate", str(ref / "results.json"), "--rules", str(rules)]) == 0


def test_a_significant_but_tiny_shift_is_not_drift():
    """At production size a p-value alone rejects anything: the effect decides too."""
    rng = np.random.default_rng(0)
    ref, cur = rng.normal(0, 1, 100_000), rng.normal(0.02, 1, 100_000)
    stats = drift.property_drift({"brightness": ref}, {"brightness": cur})["brightness"]
    assert stats["p_value"] < 1e-3 and stats["ks"] < 0.02
    tiny = drift.decide(stats["p_value"], stats["ks"], 0.1, 0.05, "KS")
    assert tiny["significant"] and not tiny["drifted"] and "KS" in tiny["rule"]
    big = drift.decide(1e-9, 0.3, 0.1, 0.05, "KS")
    assert big["drifted"] and big["rule"] == "p 1e-09 < 0.05 and KS 0.3 >= 0.1"
    assert not drift.decide(0.2, 0.3, 0.1, 0.05, "KS")["drifted"]  # large but not significant
    assert drift.decide(None, None, 0.1, 0.05, "KS")["rule"] == "not run"
    assert drift.psi_band(0.05) == "none" and drift.psi_band(0.2) == "moderate" \
        and drift.psi_band(0.3) == "significant"
