"""The paper recipe on real TrashNet images with the real ImageNet weights."""

from __future__ import annotations

import json
import shutil

import pytest

from tests.conftest import TRASHNET, needs_shared


@needs_shared
@pytest.mark.integration
def test_paper_recipe_trains_on_real_trashnet_subset(tmp_path):
    from model.recipes import get_recipe
    from model.training import train_and_save

    subset = tmp_path / "trashnet"
    for cls_dir in sorted(TRASHNET.iterdir()):
        if cls_dir.is_dir():
            (subset / cls_dir.name).mkdir(parents=True)
            for f in sorted(cls_dir.iterdir())[:12]:
                shutil.copy(f, subset / cls_dir.name / f.name)
    recipe = get_recipe("paper").with_overrides(epochs=8, image_size=96)
    meta = train_and_save(subset, recipe, tmp_path / "paper.keras", weights="imagenet")
    assert meta["classes"] == ["cardboard", "glass", "metal", "paper", "plastic", "trash"]
    assert meta["preprocessing"] == "unit"
    assert meta["data"]["split"]["counts"] == {"train": 60, "val": 12, "test": 0}
    assert len(meta["history"]) == 8
    side = json.loads((tmp_path / "paper.keras.json").read_text())
    # Real ImageNet features separate these classes far above chance (1/6) in a few epochs.
    assert side["metrics"]["train"]["accuracy"] > 0.6


@needs_shared
@pytest.mark.integration
def test_audit_run_can_train_its_model_first(tmp_path):
    from audit.cli import main
    from audit.core.results import load_results
    from tests.conftest import make_folder

    data = make_folder(tmp_path / "data", classes=("glass", "metal", "paper"), per_class=10)
    out = tmp_path / "out"
    assert main(["run", "--recipe", "tiny", "--data", str(data), "--out", str(out), "--quiet",
                 "--no-sim"]) == 0
    res = load_results(out)
    assert res["model"]["recipe"]["name"] == "tiny"
    assert (out / "model-tiny.keras").is_file()
    # The audit used only the items the model did not train on.
    assert "held-out test split" in res["data"]["eval"]["source"]
