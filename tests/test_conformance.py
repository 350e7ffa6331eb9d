"""Conformance: every headline number recomputed from results.json and its item table
with the field's reference implementation (scikit-learn, SciPy, Fairlearn where the dev
extras installed it), so a change that drifts from their definitions fails CI.

One small real audit (TensorFlow, real files) with everything on: a manifest with site
and camera groups and their intersection, OOD images, and an earlier audit as the drift
reference; then nothing but results.json and items.parquet is read.
"""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from audit.cli import main
from tests.conftest import FAST

SITES, CAMERAS = ("north", "south"), ("cam1", "cam2")


@pytest.fixture(scope="module")
def audit(tmp_path_factory):
    """The embedded model on the embedded TrashNet images (real errors to measure), listed
    in a manifest with site and camera columns; OOD noise; a brightened copy as the drift
    reference (audited first)."""
    from PIL import ImageEnhance

    from audit.config import DEFAULT_DIR, DEFAULT_MODEL

    tmp = tmp_path_factory.mktemp("conformance")
    images = DEFAULT_DIR / "images"
    rows = sorted(p.relative_to(images).as_posix() for p in images.glob("*/*.jpg"))
    manifest = pd.DataFrame({"path": [str(images / r) for r in rows],
                             "label": [r.split("/")[0] for r in rows],
                             "site": [SITES[k % 2] for k in range(len(rows))],
                             "camera": [CAMERAS[(k // 2) % 2] for k in range(len(rows))]})
    manifest.to_csv(tmp / "items.csv", index=False)
    ood = tmp / "ood"
    ood.mkdir()
    rng = np.random.default_rng(5)
    for k in range(30):
        Image.fromarray(rng.integers(0, 255, (64, 48, 3), dtype=np.uint8)).save(
            ood / f"noise_{k}.png")
    bright = tmp / "bright"
    for r in rows[::2]:
        (bright / r).parent.mkdir(parents=True, exist_ok=True)
        ImageEnhance.Brightness(Image.open(images / r)).enhance(1.4).save(bright / r)
    cfg = tmp / "c.toml"
    cfg.write_text('[fairness]\ngroups = ["site", ["site", "camera"]]\nmin_group_items = 10\n'
                   "min_cell_items = 3\nbootstrap = 4000\n"
                   '[robustness]\ncorruptions = ["gaussian_noise"]\nseverities = [1]\n')
    ref = tmp / "ref"
    assert main(["run", "--model", str(DEFAULT_MODEL), "--data", str(bright), "--out",
                 str(ref), *FAST]) == 0
    out = tmp / "out"
    assert main(["run", "--config", str(cfg), "--model", str(DEFAULT_MODEL), "--manifest",
                 str(tmp / "items.csv"), "--ood", str(ood), "--reference", str(ref),
                 "--out", str(out), *FAST]) == 0
    results = json.loads((out / "results.json").read_text())
    table = pd.read_parquet(out / "items.parquet")
    return results, table


def _split(table, name):
    return table[table["split"] == name]


def _labels(results, rows):
    classes = results["model"]["classes"]
    index = {c: i for i, c in enumerate(classes)}
    return (rows["true"].map(index).to_numpy(), rows["pred"].map(index).to_numpy(),
            np.stack(rows["proba"].to_numpy()), classes)


def test_performance_and_per_class_agree_with_scikit_learn(audit):
    from sklearn import metrics

    results, table = audit
    y, pred, _, classes = _labels(results, _split(table, "eval"))
    perf = results["checks"]["performance"]
    assert perf["accuracy"] == pytest.approx(metrics.accuracy_score(y, pred), abs=1e-12)
    assert perf["balanced_accuracy"] == pytest.approx(
        metrics.balanced_accuracy_score(y, pred), abs=1e-12)
    assert perf["macro_f1"] == pytest.approx(
        metrics.f1_score(y, pred, average="macro", labels=range(len(classes))), abs=1e-12)
    assert perf["confusion_matrix"]["counts"] == metrics.confusion_matrix(
        y, pred, labels=range(len(classes))).tolist()
    p, r, f, s = metrics.precision_recall_fscore_support(y, pred, labels=range(len(classes)),
                                                         zero_division=np.nan)
    for j, c in enumerate(classes):
        row = results["checks"]["per_class"][c]
        assert row["support"] == s[j]
        for name, ref in (("precision", p[j]), ("recall", r[j]), ("f1", f[j])):
            assert (row[name] is None and np.isnan(ref)) or row[name] == pytest.approx(ref)


def test_calibration_scores_agree_with_scikit_learn(audit):
    from sklearn.metrics import log_loss

    results, table = audit
    y, _, proba, classes = _labels(results, _split(table, "eval"))
    before = results["checks"]["calibration"]["before"]
    assert before["nll"] == pytest.approx(log_loss(y, proba, labels=range(len(classes))),
                                          rel=1e-9)
    onehot = np.eye(len(classes))[y]
    assert before["brier"] == pytest.approx(np.mean(np.sum((proba - onehot) ** 2, axis=1)))
    # ECE by its definition (Guo et al. 2017), 15 equal-width bins, right-closed
    conf, hit = proba.max(axis=1), proba.argmax(axis=1) == y
    bins = np.clip(np.ceil(conf * 15).astype(int) - 1, 0, 14)
    ece = sum(np.sum(bins == b) / len(y) * abs(hit[bins == b].mean() - conf[bins == b].mean())
              for b in range(15) if np.any(bins == b))
    assert before["ece"] == pytest.approx(ece, abs=1e-9)  # the counts are fixed-point


def test_ood_auroc_and_fpr_at_95_agree_with_roc_curve_on_every_stored_score(audit):
    from sklearn.metrics import roc_auc_score, roc_curve

    results, table = audit
    ood = results["checks"]["ood"]
    ev, od = _split(table, "eval"), _split(table, "ood")
    names = [n for n in ("msp", "energy", "mahalanobis", "knn")
             if (ood.get(n) or {}).get("auroc") is not None]
    assert {"msp", "energy"} <= set(names)
    for name in names:
        a, b = ev[f"score.{name}"].to_numpy(float), od[f"score.{name}"].to_numpy(float)
        assert not np.isnan(a).any() and not np.isnan(b).any(), name
        y, s = np.r_[np.ones(len(a)), np.zeros(len(b))], np.r_[a, b]
        assert ood[name]["auroc"] == pytest.approx(roc_auc_score(y, s), abs=1e-12), name
        fpr, tpr, _ = roc_curve(y, s, drop_intermediate=False)
        assert ood[name]["fpr_at_95_tpr"] == fpr[np.argmax(tpr >= 0.95)], name


def test_every_row_kind_has_every_score_and_the_review_threshold_is_re_derived(audit):
    results, table = audit
    for split in ("eval", "calibration", "ood", "reference"):
        rows = _split(table, split)
        assert len(rows), split
        for name in ("msp", "energy"):
            assert rows[f"score.{name}"].notna().all(), (split, name)
        assert rows["ood_score"].notna().all(), split
    review = results["checks"]["ood"]["review"]
    scores = np.sort(_split(table, "calibration")["ood_score"].to_numpy(float))
    k = int(np.ceil(review["coverage"] * len(scores) - 1e-9))
    assert review["threshold"] == scores[len(scores) - k]


def test_drift_statistics_agree_with_scipy_on_the_stored_reference_rows(audit):
    from scipy.stats import ks_2samp, wasserstein_distance

    results, table = audit
    drift = results["checks"]["drift"]
    ev, ref = _split(table, "eval"), _split(table, "reference")
    assert len(ref) == drift["n_reference"]
    for prop, v in drift["properties"].items():
        a, b = ref[f"prop.{prop}"].to_numpy(float), ev[f"prop.{prop}"].to_numpy(float)
        test = ks_2samp(a, b)
        assert v["ks"] == pytest.approx(test.statistic, abs=1e-12), prop
        assert v["p_value"] == pytest.approx(test.pvalue, rel=1e-9), prop
        if v["wasserstein_normed"] is not None:
            assert v["wasserstein_normed"] == pytest.approx(
                wasserstein_distance(a, b) / np.std(a)), prop
        assert v["decision"]["drifted"] == (v["p_value"] < drift["alpha"]
                                            and v["ks"] >= drift["thresholds"]["min_ks"])


def test_group_metrics_and_disparity_intervals_agree_with_fairlearn(audit):
    fairlearn = pytest.importorskip("fairlearn.metrics")
    from sklearn.metrics import accuracy_score

    results, table = audit
    ev = _split(table, "eval")
    y, pred, _, _ = _labels(results, ev)
    for column, features in (("site", ev["meta.site"]),
                             ("site+camera", ev["meta.site"] + "|" + ev["meta.camera"])):
        entry = results["checks"]["groups"][column]
        mf = fairlearn.MetricFrame(metrics=accuracy_score, y_true=y, y_pred=pred,
                                   sensitive_features=features.to_numpy(), n_boot=1000,
                                   ci_quantiles=[0.025, 0.975], random_state=0)
        for group, value in mf.by_group.items():
            assert entry[group]["accuracy"] == pytest.approx(value, abs=1e-12), group
        assert entry["accuracy_difference"] == pytest.approx(mf.difference(), abs=1e-12)
        assert entry["accuracy_ratio"] == pytest.approx(mf.ratio(), abs=1e-12)
        # Both are bootstrap percentiles (Poisson weights here, row resampling there).
        # Fairlearn's own endpoints at 1000 resamples move by up to 0.029 between seeds on
        # the four site+camera groups of about 25 items (upper difference 0.4227, 0.4514,
        # 0.4468 for seeds 0-2); at 8000 resamples it gives [0.0702, 0.4431] and ratio
        # [0.4665, 0.9000], the audit (4000) [0.0762, 0.4478] and [0.4588, 0.8929]: within
        # 0.008 of the converged intervals (measured). The tolerance is Fairlearn's noise.
        for key, method in (("accuracy_difference_ci", "difference_ci"),
                            ("accuracy_ratio_ci", "ratio_ci")):
            theirs = [float(v) for v in getattr(mf, method)()]
            assert entry[key] == pytest.approx(theirs, abs=0.03), (column, key)
    assert len([g for g in results["checks"]["groups"]["site+camera"]
                if "|" in g]) == 4  # the intersection's four groups, each scored


def test_class_disparity_intervals_agree_with_fairlearn(audit):
    fairlearn = pytest.importorskip("fairlearn.metrics")
    from sklearn.metrics import accuracy_score

    results, table = audit
    y, pred, _, classes = _labels(results, _split(table, "eval"))
    fair = results["checks"]["fairness"]
    # Class recall as a group metric: accuracy among the items of each true class.
    mf = fairlearn.MetricFrame(metrics=accuracy_score, y_true=y, y_pred=pred,
                               sensitive_features=y, n_boot=1000,
                               ci_quantiles=[0.025, 0.975], random_state=0)
    assert fair["recall_difference"] == pytest.approx(mf.difference(), abs=1e-12)
    assert fair["recall_ratio"] == pytest.approx(mf.ratio(), abs=1e-12)
    for ours, theirs in ((fair["recall_difference_ci"], mf.difference_ci()),
                         (fair["recall_ratio_ci"], mf.ratio_ci())):
        assert ours[0] == pytest.approx(float(theirs[0]), abs=0.02)
        assert ours[1] == pytest.approx(float(theirs[1]), abs=0.02)


def test_likely_label_issues_are_recomputed_from_the_table(audit):
    from audit.checks.labels import find_label_issues

    results, table = audit
    ev = _split(table, "eval")
    y, _, proba, _ = _labels(results, ev)
    issues = results["checks"]["labels"]["likely_issues"]
    found = find_label_issues(y, proba, keys=ev["item_id"].to_numpy())
    assert issues["n_issues"] == int(found["mask"].sum())
    assert [i["path"] for i in issues["items"]] == ev["item_id"].to_numpy()[
        found["ranked"][:len(issues["items"])]].tolist()
    thresholds = results["checks"]["labels"]["thresholds"]
    for j, c in enumerate(results["model"]["classes"]):
        assert thresholds[c] == pytest.approx(proba[y == j, j].mean(), rel=1e-12)
