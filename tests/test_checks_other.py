"""Robustness, OOD and weak-slice checks, and the corruptions behind them."""

from __future__ import annotations

import numpy as np
import pytest
from sklearn.metrics import roc_auc_score

from audit.checks.ood import fpr_at_tpr, neg_energy_score, ood_report
from audit.checks.robustness import robustness_report
from audit.checks.slices import image_properties, slice_report
from audit.core import corruptions
from audit.core.errors import ConfigError


def test_robustness_hand_case_and_ce():
    y = np.array([0, 0, 1, 1])
    clean = np.array([0, 0, 1, 0])
    noisy = np.array([[0, 0, 1, 0], [0, 1, 0, 0]])  # severity 1, 2
    r = robustness_report(y, clean, {"gaussian_noise": noisy}, ["a", "b"])
    g = r["gaussian_noise"]
    assert r["clean_accuracy"] == 0.75
    assert g["severity_1"]["accuracy"] == 0.75 and g["severity_1"]["flip_rate"] == 0.0
    assert g["severity_2"]["accuracy"] == 0.25 and g["severity_2"]["flip_rate"] == 0.5
    assert g["mean_accuracy"] == 0.5
    assert g["worst_class"] == "b" and g["ce"] is None
    # baseline with errors 0.5 and 1.0 and clean error 0.25
    base = {"clean_accuracy": 0.75, "gaussian_noise": {"severity_1": {"error": 0.5},
                                                        "severity_2": {"error": 1.0}}}
    r2 = robustness_report(y, clean, {"gaussian_noise": noisy}, ["a", "b"], base)
    assert r2["gaussian_noise"]["ce"] == pytest.approx((0.25 + 0.75) / 1.5)
    assert r2["gaussian_noise"]["relative_ce"] == pytest.approx(
        ((0.25 - 0.25) + (0.75 - 0.25)) / ((0.5 - 0.25) + (1.0 - 0.25)))
    assert r2["mce"] == pytest.approx(r2["gaussian_noise"]["ce"])


@pytest.mark.parametrize("name", corruptions.CORRUPTIONS)
def test_corruptions_are_deterministic_and_grow_with_severity(name):
    rng = np.random.default_rng(0)
    images = rng.integers(60, 200, (4, 48, 48, 3)).astype(np.uint8)
    images[:, 10:30, 10:30] = 250  # structure for blur and JPEG to destroy
    changes = []
    for sev in range(1, 6):
        a = corruptions.corrupt(images, name, sev, seed=1)
        b = corruptions.corrupt(images, name, sev, seed=1)
        np.testing.assert_array_equal(a, b)
        assert a.shape == images.shape and a.dtype == np.float32
        assert a.min() >= 0 and a.max() <= 255
        changes.append(float(np.mean(np.abs(a - images))))
    assert all(x < y for x, y in zip(changes, changes[1:])), changes


def test_corruption_seed_changes_random_draws():
    images = np.full((2, 32, 32, 3), 128, np.uint8)
    a = corruptions.corrupt(images, "gaussian_noise", 3, seed=1)
    b = corruptions.corrupt(images, "gaussian_noise", 3, seed=2)
    assert not np.array_equal(a, b)


def test_unknown_corruption_and_severity():
    with pytest.raises(ConfigError, match="Received `corruption='fog'`"):
        corruptions.check_corruptions(["fog"])
    with pytest.raises(ConfigError, match="severity=6"):
        corruptions.corrupt(np.zeros((1, 8, 8, 3)), "contrast", 6, seed=0)


def test_ood_scores():
    id_p = np.array([[0.9, 0.1], [0.8, 0.2], [0.95, 0.05], [0.7, 0.3]])
    ood_p = np.array([[0.55, 0.45], [0.6, 0.4], [0.85, 0.15]])
    r = ood_report(id_p, np.log(id_p), ood_p, np.log(ood_p), reject_threshold=0.65)
    s_id, s_ood = id_p.max(1), ood_p.max(1)
    expected = roc_auc_score(np.r_[np.ones(4), np.zeros(3)], np.r_[s_id, s_ood])
    assert r["msp"]["auroc"] == pytest.approx(expected)
    assert r["caught_by_reject_threshold"] == pytest.approx(2 / 3)
    assert fpr_at_tpr(np.arange(100.0), np.array([3.0, 10.0, 50.0])) == pytest.approx(2 / 3)
    z = np.array([[1.0, 2.0], [0.0, 0.0]])
    np.testing.assert_allclose(neg_energy_score(z), np.log(np.exp(z).sum(1)))


def test_planted_weak_slice_is_flagged():
    rng = np.random.default_rng(0)
    n = 400
    brightness = rng.uniform(0, 255, n)
    correct = rng.uniform(size=n) < 0.9
    dark = brightness < np.quantile(brightness, 0.25)
    correct[dark] = rng.uniform(size=dark.sum()) < 0.4
    props = {"brightness": brightness, "contrast": rng.uniform(0, 50, n)}
    r = slice_report(props, correct)
    weak = [(s["property"], s["bin"]) for s in r["weak_slices"]]
    assert weak == [("brightness", 0)]


def test_image_properties():
    img = np.zeros((2, 32, 32, 3), np.uint8)
    img[1, 8:24, 8:24] = 255
    p = image_properties(img)
    assert p["brightness"][0] == 0 and p["brightness"][1] == pytest.approx(255 / 4, rel=1e-3)
    assert p["object_area"][0] == 0 and p["object_area"][1] == pytest.approx(0.25)
    assert p["sharpness"][1] > p["sharpness"][0]


@pytest.mark.parametrize("n_id", [1, 2, 19, 20, 21, 99, 100, 299, 300, 301, 1000])
def test_fpr_at_95_tpr_is_roc_curves_first_point_reaching_95(n_id):
    """The usual definition (scikit-learn roc_curve, the ood-metrics package): keep
    ceil(0.95 n) in-distribution items; with ties, on raw and on streamed counts."""
    from sklearn.metrics import roc_curve

    from audit.checks.ood import ENERGY_SCALE, ScorePair, detection_from_counts

    rng = np.random.default_rng(n_id)
    for tied in (False, True):
        s_id, s_ood = rng.normal(1, 1, n_id), rng.normal(0, 1, 57)
        if tied:  # on the counts' own grid, so rounding cannot move a score across
            s_id, s_ood = np.round(s_id, 1), np.round(s_ood, 1)
        fpr, tpr, _ = roc_curve(np.r_[np.ones(n_id), np.zeros(57)], np.r_[s_id, s_ood],
                                drop_intermediate=False)
        expected = fpr[np.argmax(tpr >= 0.95)]
        assert fpr_at_tpr(s_id, s_ood) == expected
        pair = ScorePair(ENERGY_SCALE)
        pair.id.add(s_id)
        pair.ood.add(s_ood)
        if tied:
            assert detection_from_counts(pair)["fpr_at_95_tpr"] == expected
