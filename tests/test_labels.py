"""Label quality: identical images under different labels, and likely label issues by
confident learning (Northcutt et al. 2021)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from audit.checks.labels import (
    ThresholdCounts,
    calibrate_joint,
    confident_joint,
    find_label_issues,
    label_conflicts,
)
from audit.cli import main
from tests.conftest import FAST, WITH_REPORT, follow_user_paths, make_folder


def test_conflicts_group_identical_files_with_different_labels_only():
    sha = ["a", "a", "b", "b", "c", "c", ""]
    labels = np.array([0, 1, 2, 2, 0, -1, 1])
    rep = label_conflicts(sha, labels, ["g/1", "p/1", "m/1", "m/2", "g/2", "u/1", "x"],
                          ["glass", "plastic", "metal"])
    assert rep["n_groups"] == 1 and rep["n_items"] == 2 and rep["exclude"] == [0, 1]
    assert rep["groups"] == [{"sha256": "a", "items": [{"path": "g/1", "label": "glass"},
                                                        {"path": "p/1", "label": "plastic"}]}]


def _noisy(n=600, k=4, flip=0.1, seed=0):
    rng = np.random.default_rng(seed)
    truth = rng.integers(0, k, n)
    alpha = np.ones((n, k))
    alpha[np.arange(n), truth] = 12.0
    proba = np.array([rng.dirichlet(a) for a in alpha])
    given = truth.copy()
    flipped = rng.uniform(size=n) < flip
    given[flipped] = (truth[flipped] + rng.integers(1, k, flipped.sum())) % k
    return given, proba, flipped


def test_confident_learning_finds_planted_label_flips():
    given, proba, flipped = _noisy()
    found = find_label_issues(given, proba)
    mask = found["mask"]
    precision = (mask & flipped).sum() / mask.sum()
    recall = (mask & flipped).sum() / flipped.sum()
    assert precision > 0.8 and recall > 0.7, (precision, recall)
    assert not np.any(mask & (proba.argmax(1) == given))  # agreeing items never listed
    # ranked: flagged items, lowest probability of the given label first
    p_given = proba[found["ranked"], given[found["ranked"]]]
    assert sorted(found["ranked"].tolist()) == np.flatnonzero(mask).tolist()
    assert np.all(np.diff(p_given) >= 0)
    # noise rates near the planted 10 %
    assert np.nanmean(found["noise_rate"]) == pytest.approx(flipped.mean(), abs=0.05)


def test_hand_case_thresholds_joint_and_calibration():
    y = np.array([0, 0, 0, 1, 1])
    p = np.array([[0.9, 0.1], [0.7, 0.3], [0.2, 0.8], [0.4, 0.6], [0.1, 0.9]])
    t = ThresholdCounts(2).add(y, p).thresholds()
    np.testing.assert_allclose(t, [0.6, 0.75])  # mean p0 over label 0; mean p1 over label 1
    joint, y_star = confident_joint(y, p, t)
    # item 2 (label 0) reaches t1 = 0.75 only; item 3 (label 1) reaches neither
    assert y_star.tolist() == [0, 0, 1, -1, 1]
    assert joint.tolist() == [[2, 1], [0, 1]]
    np.testing.assert_allclose(calibrate_joint(joint, np.array([3, 2])), [[2, 1], [0, 2]])
    found = find_label_issues(y, p)
    # Q[0, 1] = 1/5: round(5 * 0.2) = 1 item labelled 0 with the largest p1 - p0: item 2
    assert np.flatnonzero(found["mask"]).tolist() == [2]


def test_thresholds_merge_over_any_partition():
    given, proba, _ = _noisy(n=200, seed=3)
    whole = ThresholdCounts(4).add(given, proba)
    parts = [ThresholdCounts(4).add(given[s], proba[s])
             for s in (slice(0, 17), slice(17, 150), slice(150, 200))]
    merged = parts[0].merge(parts[1]).merge(parts[2])
    np.testing.assert_allclose(merged.thresholds(), whole.thresholds(), rtol=1e-12)
    assert (merged.counts == whole.counts).all()


def test_identical_image_under_two_labels_is_flagged_listed_and_left_out(tmp_path,
                                                                         tiny_model_file):
    data = make_folder(tmp_path / "data", per_class=8, seed=3)
    first = sorted((data / "glass").iterdir())[0]
    shutil.copy(first, data / "metal" / "copy_of_glass.png")
    out = tmp_path / "out"
    # The whole path a user takes: the report rendered (it once crashed on a conflict),
    # `audit report`, `audit compare`, the archive.
    assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                 str(out), "--archive", str(tmp_path / "archive"), *WITH_REPORT]) == 0
    follow_user_paths(out, "labels", "1 identical image carries different labels (2 items)",
                      tmp_path)
    assert "copy_of_glass.png" in (out / "report.html").read_text(encoding="utf-8")
    res = json.loads((out / "results.json").read_text())
    conflicts = res["checks"]["labels"]["conflicts"]
    assert conflicts["n_groups"] == 1 and conflicts["excluded"] == 2
    assert {i["path"] for i in conflicts["groups"][0]["items"]} == {
        f"glass/{first.name}", "metal/copy_of_glass.png"}
    assert any(f["code"] == "label_conflicts" and "left out" in f["message"]
               for f in res["flags"])
    acc = res["data"]["eval"]["accounting"]
    assert acc["excluded_label_conflicts"] == 2
    assert acc["listed"] == (acc["bad"] + acc["excluded_leakage"]
                             + acc["excluded_label_conflicts"] + acc["evaluated"]
                             + acc["calibration"] + acc["not_selected"])
    import pandas as pd

    table = pd.read_parquet(out / "items.parquet")
    assert not set(table["item_id"]) & {f"glass/{first.name}", "metal/copy_of_glass.png"}
    issues = res["checks"]["labels"]["likely_issues"]
    assert issues["status"] == "complete" and issues["n"] == res["checks"]["performance"][
        "n_items"]

    cfg = tmp_path / "keep.toml"
    cfg.write_text('[data]\nlabel_conflicts = "flag"\n')
    out2 = tmp_path / "out2"
    assert main(["run", "--config", str(cfg), "--model", str(tiny_model_file), "--data",
                 str(data), "--out", str(out2), *FAST]) == 0
    res2 = json.loads((out2 / "results.json").read_text())
    assert res2["checks"]["labels"]["conflicts"]["excluded"] == 0
    assert any(f["code"] == "label_conflicts" and "wrong label" in f["message"]
               for f in res2["flags"])


def test_a_copy_of_a_training_image_under_another_class_is_a_label_conflict(tmp_path,
                                                                           tiny_model_file):
    meta = json.loads(tiny_model_file.with_name(tiny_model_file.name + ".json").read_text())
    train_dir = tiny_model_file.parent / "data"
    first = meta["data"]["split"]["paths"]["train"][0]  # e.g. glass/glass_3.png
    other = next(c for c in ("glass", "metal", "paper") if c != first.split("/")[0])
    data = make_folder(tmp_path / "data", per_class=8, seed=9)
    shutil.copy(train_dir / first, data / other / "relabelled.png")
    out = tmp_path / "out"
    assert main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                 str(out), *FAST]) == 0
    res = json.loads((out / "results.json").read_text())
    leak = res["checks"]["leakage"]
    assert leak["counts"]["exact_train_relabelled"] == 1
    record = next(r for r in leak["exact_train"] if r.get("train_label"))
    assert record == {"path": f"{other}/relabelled.png", "split": record["split"],
                      "matches": first, "label": other, "train_label": first.split("/")[0]}
    assert any(f["code"] == "training_label_conflicts" and "excluded as leaked" in f["message"]
               for f in res["flags"])


@pytest.mark.parametrize("seed", range(12))
def test_the_list_is_cleanlabs(seed):
    """The same items as cleanlab's find_label_issues (defaults) on noisy-label problems
    of 2-7 classes, ties and rounding included (1000 problems: bench_label_issues.py)."""
    cleanlab = pytest.importorskip("cleanlab.filter")
    import warnings

    rng = np.random.default_rng(seed + 100)
    n, k = int(rng.integers(50, 600)), int(rng.integers(2, 8))
    given, proba, _ = _noisy(n=n, k=k, flip=float(rng.uniform(0.02, 0.3)), seed=seed)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        theirs = cleanlab.find_label_issues(given, proba, n_jobs=1)
    np.testing.assert_array_equal(find_label_issues(given, proba)["mask"], theirs)


def test_label_conflicts_groups_as_a_dict_of_lists_would():
    """The array grouping against the plain definition (every hash's labelled items; a
    group conflicts when its labels differ), on random small cases with blanks,
    unlabelled items and ties in the paths' order."""
    import random

    rng = random.Random(0)
    for _ in range(300):
        n = rng.randint(0, 40)
        sha = [rng.choice(["", "a", "b", "c", "d"]) for _ in range(n)]
        labels = np.array([rng.randint(-1, 2) for _ in range(n)], np.int64)
        paths = [f"p{rng.randint(0, 50)}_{k}" for k in range(n)]
        by_hash: dict[str, list[int]] = {}
        for k, (h, y) in enumerate(zip(sha, labels)):
            if h and y >= 0:
                by_hash.setdefault(h, []).append(k)
        want = sorted((sorted(ix, key=lambda k: paths[k]) for ix in by_hash.values()
                       if len({int(labels[k]) for k in ix}) > 1), key=lambda ix: paths[ix[0]])
        rep = label_conflicts(sha, labels, paths, ["x", "y", "z"], max_listed=100)
        assert [[i["path"] for i in g["items"]] for g in rep["groups"]] == \
            [[paths[k] for k in ix] for ix in want]
        assert rep["exclude"] == sorted(k for ix in want for k in ix)
