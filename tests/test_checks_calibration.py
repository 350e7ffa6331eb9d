"""Calibration metrics, temperature scaling and the review threshold."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import log_loss

from audit.checks import calibration
from audit.checks import confidence as cal


def test_ece_hand_case():
    # Two items at 0.9 confidence (one right), two at 0.6 (both right), 15 bins.
    proba = np.array([[0.9, 0.1], [0.9, 0.1], [0.6, 0.4], [0.6, 0.4]])
    y = np.array([0, 1, 0, 0])
    # bin of 0.9: acc 0.5, conf 0.9 -> gap 0.4; bin of 0.6: acc 1, conf 0.6 -> 0.4
    assert cal.expected_calibration_error(y, proba) == pytest.approx(0.4)
    assert cal.maximum_calibration_error(y, proba) == pytest.approx(0.4)
    bins = cal.reliability_bins(y, proba)
    assert len(bins) == 15 and sum(b["count"] for b in bins) == 4


def test_ece_is_near_zero_for_a_calibrated_predictor():
    rng = np.random.default_rng(0)
    n = 40_000
    conf = rng.uniform(0.5, 1.0, n)
    correct = rng.uniform(size=n) < conf
    y = np.where(correct, 0, 1)
    proba = np.stack([conf, 1 - conf], axis=1)
    assert cal.expected_calibration_error(y, proba) < 0.015
    # and clearly non-zero for an over-confident one
    over = np.stack([np.minimum(conf + 0.2, 1.0), 1 - np.minimum(conf + 0.2, 1.0)], axis=1)
    assert cal.expected_calibration_error(y, over) > 0.1


def test_temperature_scaling_recovers_a_known_temperature():
    rng = np.random.default_rng(3)
    logits = rng.normal(0, 4, (20_000, 5))
    true_t = 2.5
    p = cal.softmax(logits, true_t)
    y = np.array([rng.choice(5, p=row) for row in p])
    assert cal.fit_temperature(logits, y) == pytest.approx(true_t, rel=0.05)


def test_brier_and_nll_against_hand_and_sklearn():
    proba = np.array([[0.7, 0.2, 0.1], [0.1, 0.1, 0.8]])
    y = np.array([0, 1])
    expected = ((0.3**2 + 0.2**2 + 0.1**2) + (0.1**2 + 0.9**2 + 0.8**2)) / 2
    assert cal.brier_score_loss(y, proba) == pytest.approx(expected)
    assert cal.negative_log_likelihood(y, proba) == pytest.approx(log_loss(y, proba,
                                                                            labels=[0, 1, 2]))


def test_classwise_ece_perfect_one_hot_is_zero():
    y = np.array([0, 1, 2, 1])
    assert cal.classwise_calibration_error(y, np.eye(3)[y]) == pytest.approx(0.0)


def test_risk_coverage_and_threshold():
    conf = np.array([0.99, 0.95, 0.9, 0.8, 0.7, 0.6])
    right = np.array([1, 1, 1, 0, 1, 0], bool)
    y = np.where(right, 0, 1)
    proba = np.stack([conf, 1 - conf], axis=1)
    rc = cal.risk_coverage(y, proba)
    assert rc["coverage"] == pytest.approx([1 / 6, 2 / 6, 3 / 6, 4 / 6, 5 / 6, 1.0])
    assert rc["risk"] == pytest.approx([0, 0, 0, 0.25, 0.2, 2 / 6])
    rec = cal.recommend_threshold(y, proba, target_accuracy=0.8)
    assert rec == {"threshold": 0.7, "target_accuracy": 0.8, "reached": True}
    applied = cal.apply_threshold(y, proba, 0.7)
    assert applied == {"coverage": pytest.approx(5 / 6), "accuracy": pytest.approx(0.8),
                       "n_review": 1}
    assert cal.recommend_threshold(y, proba, 1.0)["threshold"] == 0.9


def test_calibration_report_before_after_and_small_split_warning():
    rng = np.random.default_rng(5)
    logits = rng.normal(0, 6, (400, 3))  # over-confident: true T is 3
    y = np.array([rng.choice(3, p=row) for row in cal.softmax(logits, 3.0)])
    r = calibration.calibration_report(logits[:200], y[:200], logits[200:], y[200:])
    assert r["temperature"] > 1.5
    assert r["after"]["ece"] < r["before"]["ece"]
    assert r["after"]["nll"] < r["before"]["nll"]
    assert r["warnings"] == []
    small = calibration.calibration_report(logits[:20], y[:20], logits[200:], y[200:])
    assert "only 20 items" in small["warnings"][0]
