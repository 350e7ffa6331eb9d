"""Performance and fairness metrics against hand computations and scikit-learn."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn import metrics as skm

from audit.checks.fairness import fairness_report
from audit.checks.performance import (
    bootstrap_index,
    confusion_matrices,
    performance_report,
    top_k_accuracy,
)
from audit.core.errors import AuditError
from audit.core.stats import imbalance_ratio

CLASSES = ["glass", "metal", "paper"]


def _onehotish(pred, k=3, conf=0.8):
    p = np.full((len(pred), k), (1 - conf) / (k - 1))
    p[np.arange(len(pred)), pred] = conf
    return p


def test_hand_computed_case():
    # true: g g g m m p ; pred: g g m m p p
    y = np.array([0, 0, 0, 1, 1, 2])
    pred = np.array([0, 0, 1, 1, 2, 2])
    r = performance_report(y, _onehotish(pred), CLASSES, n_resamples=0)
    assert r["accuracy"] == pytest.approx(4 / 6)
    assert r["per_class"]["glass"]["recall"] == pytest.approx(2 / 3)
    assert r["per_class"]["metal"]["recall"] == pytest.approx(1 / 2)
    assert r["per_class"]["paper"]["recall"] == pytest.approx(1.0)
    assert r["per_class"]["paper"]["precision"] == pytest.approx(1 / 2)
    assert r["balanced_accuracy"] == pytest.approx((2 / 3 + 1 / 2 + 1) / 3)
    assert r["confusion_matrix"]["counts"] == [[2, 1, 0], [0, 1, 1], [0, 0, 1]]
    assert r["confusion_matrix"]["row_normalised"][1] == [0.0, 0.5, 0.5]
    # metal: FN = 1 of 2; FP = 1 (a glass) of the 4 non-metal items
    assert r["per_class"]["metal"]["false_negative_rate"] == pytest.approx(0.5)
    assert r["per_class"]["metal"]["false_positive_rate"] == pytest.approx(0.25)


def test_matches_sklearn_on_random_predictions():
    rng = np.random.default_rng(0)
    y = rng.integers(0, 3, 300)
    proba = rng.dirichlet(np.ones(3), 300)
    pred = proba.argmax(1)
    r = performance_report(y, proba, CLASSES, n_resamples=0)
    assert r["accuracy"] == pytest.approx(skm.accuracy_score(y, pred))
    assert r["balanced_accuracy"] == pytest.approx(skm.balanced_accuracy_score(y, pred))
    assert r["macro_f1"] == pytest.approx(skm.f1_score(y, pred, average="macro"))
    assert r["top2_accuracy"] == pytest.approx(skm.top_k_accuracy_score(y, proba, k=2))
    p, rc, f, s = skm.precision_recall_fscore_support(y, pred)
    for j, c in enumerate(CLASSES):
        assert r["per_class"][c]["precision"] == pytest.approx(p[j])
        assert r["per_class"][c]["recall"] == pytest.approx(rc[j])
        assert r["per_class"][c]["f1"] == pytest.approx(f[j])
        assert r["per_class"][c]["support"] == s[j]
    assert r["confusion_matrix"]["counts"] == skm.confusion_matrix(y, pred).tolist()


def test_bootstrap_intervals_contain_point_and_are_seeded():
    rng = np.random.default_rng(1)
    y = rng.integers(0, 3, 200)
    proba = rng.dirichlet(np.ones(3) * 0.5, 200)
    a = performance_report(y, proba, CLASSES, n_resamples=500, seed=7)
    b = performance_report(y, proba, CLASSES, n_resamples=500, seed=7)
    assert a["ci"] == b["ci"]
    for name in ("accuracy", "balanced_accuracy", "macro_f1"):
        lo, hi = a["ci"][name]
        assert lo <= a[name] <= hi and hi - lo > 0
    for c in CLASSES:
        lo, hi = a["per_class"][c]["recall_ci"]
        assert lo <= a["per_class"][c]["recall"] <= hi


def test_batched_confusion_equals_one_by_one():
    rng = np.random.default_rng(2)
    y, p = rng.integers(0, 4, 50), rng.integers(0, 4, 50)
    idx = bootstrap_index(50, 5, seed=0)
    stack = confusion_matrices(y, p, 4, idx)
    for b in range(5):
        np.testing.assert_array_equal(stack[b], skm.confusion_matrix(y[idx[b]], p[idx[b]],
                                                                     labels=range(4)))


def test_class_without_items_is_undefined_not_zero():
    y = np.array([0, 0, 1, 1])
    r = performance_report(y, _onehotish(np.array([0, 1, 1, 1])), CLASSES, n_resamples=0)
    assert r["per_class"]["paper"]["recall"] is None
    assert r["per_class"]["paper"]["support"] == 0
    assert r["balanced_accuracy"] == pytest.approx((0.5 + 1.0) / 2)
    fair = fairness_report(r["per_class"], {"glass": 2, "metal": 2, "paper": 0})
    assert fair["undefined"]["recall"] == ["paper"]
    assert fair["worst_class"] == "glass"


def test_top_k():
    proba = np.array([[0.5, 0.3, 0.2], [0.1, 0.2, 0.7], [0.4, 0.35, 0.25]])
    assert top_k_accuracy(np.array([1, 0, 2]), proba, 2) == pytest.approx(1 / 3)


@pytest.mark.parametrize(
    "y, proba, message",
    [
        (np.array([0, 1]), np.array([[0.5, 0.5]]), "y_true has 2 items but y_prob has 1 rows"),
        (np.array([0, 3]), np.array([[0.5, 0.5], [0.5, 0.5]]), "class index 3"),
        (np.array([0, 1]), np.array([[0.9, 0.5], [0.5, 0.5]]), "row 0 sums to 1.4000"),
        (np.array([0, 1]), np.array([[np.nan, 0.5], [0.5, 0.5]]), "row 0 sums to nan"),
        (np.array([], int), np.zeros((0, 2)), "no items"),
    ],
)
def test_validator_messages(y, proba, message):
    with pytest.raises(AuditError, match=message.replace("(", r"\(")):
        performance_report(y, proba, ["a", "b"], n_resamples=0)


def test_fairness_differences_and_ratios():
    per_class = {
        "glass": {"recall": 0.9, "precision": 0.8, "f1": 0.85, "false_negative_rate": 0.1,
                  "false_positive_rate": 0.05},
        "trash": {"recall": 0.6, "precision": 0.4, "f1": 0.48, "false_negative_rate": 0.4,
                  "false_positive_rate": 0.01},
    }
    f = fairness_report(per_class, {"glass": 40, "trash": 10}, {"glass": 300, "trash": 75})
    assert f["recall_difference"] == pytest.approx(0.3)
    assert f["recall_ratio"] == pytest.approx(0.6 / 0.9)
    assert f["precision_ratio"] == pytest.approx(0.5)
    assert f["worst_class"] == "trash" and f["worst_recall"] == 0.6
    assert f["eval_imbalance_ratio"] == 4.0 and f["train_imbalance_ratio"] == 4.0
    assert imbalance_ratio({"a": 0, "b": 5, "c": 10}) == 2.0
