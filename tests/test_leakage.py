"""The leakage check: exact copies by content, near-duplicates by perceptual hash."""

from __future__ import annotations

import io
import json
import shutil

import numpy as np
import pytest
from PIL import Image

from audit import status_codes
from audit.checks.leakage import Reference, leakage_report, near_pairs
from audit.cli import main
from audit.core.imagehash import hamming, perceptual_hash
from audit.core.results import load_results
from model.data import load_dataset
from tests.conftest import FAST, load_with_items, make_folder


def _photo(seed: int, side: int = 64) -> np.ndarray:
    """A smooth random 'photo' (low-frequency structure, like a real scene)."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 255, (6, 6, 3)).astype(np.uint8)
    return np.asarray(Image.fromarray(small).resize((side, side), Image.BICUBIC))


def _reencode(pixels: np.ndarray, quality: int = 70) -> np.ndarray:
    buf = io.BytesIO()
    Image.fromarray(pixels).save(buf, format="JPEG", quality=quality)
    return np.asarray(Image.open(buf).convert("RGB"))


def test_hamming_counts_bits():
    a = np.array([0, 0b1011, 2**63], dtype=np.uint64)
    d = hamming(a, a)
    assert d.tolist() == [[0, 3, 1], [3, 0, 4], [1, 4, 0]]


def test_reencoded_and_resized_copies_are_near_and_other_photos_far():
    photos = np.stack([_photo(s) for s in range(20)])
    base = perceptual_hash(photos)
    jpeg = perceptual_hash(np.stack([_reencode(p) for p in photos]))
    resized = perceptual_hash(np.stack([
        np.asarray(Image.fromarray(p).resize((40, 40)).resize((64, 64))) for p in photos]))
    assert np.diag(hamming(base, jpeg)).max() <= 4
    assert np.diag(hamming(base, resized)).max() <= 4
    others = hamming(base, base)[~np.eye(20, dtype=bool)]
    assert others.min() > 8
    assert near_pairs(base, None, 4) == ([], 0)
    assert sorted((i, j) for i, j, _ in near_pairs(base, jpeg, 4)[0]) == [(k, k) for k in range(20)]


def test_report_excludes_exact_training_copies_and_flags_validation_copies():
    h = np.arange(4, dtype=np.uint64) * np.uint64(0xFF00FF)
    train = Reference(["t/a.jpg", "t/b.jpg"], ["sa", "sb"], np.array([h[0], h[1]]))
    val = Reference(["v/c.jpg"], ["sc"], np.array([h[2]]))
    rep = leakage_report(["sa", "sc", "sx", "sb"], h, ["e1", "e2", "e3", "c1"],
                         ["eval", "eval", "eval", "calibration"], train, val)
    assert rep["exclude"] == [0, 3]
    assert rep["counts"]["exact_train"] == 2 and rep["counts"]["exact_val"] == 1
    assert rep["exact_train"][0] == {"path": "e1", "split": "eval", "matches": "t/a.jpg"}
    assert rep["status"] == "complete"


def test_old_sidecar_without_hashes_is_a_partial_check():
    train = Reference(["glass/a.jpg"], [], np.zeros(0, np.uint64))
    rep = leakage_report(["x"], np.zeros(1, np.uint64), ["glass/a.jpg"], ["eval"], train,
                         Reference([], [], np.zeros(0, np.uint64)))
    assert rep["status"] == "partial" and rep["exclude"] == []
    assert rep["counts"]["path_matches"] == 1


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny model trained on a folder whose images are all distinct photos."""
    from model.training import train_and_save
    from tests.conftest import tiny_recipe

    tmp = tmp_path_factory.mktemp("leak")
    data = tmp / "train"
    for k, c in enumerate(("glass", "metal", "paper")):
        (data / c).mkdir(parents=True)
        for i in range(12):
            px = np.clip(_photo(100 * k + i).astype(int) // 2 + [80 * k, 40, 120 - 40 * k], 0,
                         255).astype(np.uint8)
            Image.fromarray(px).save(data / c / f"{c}_{i}.png")
    out = tmp / "m.keras"
    meta = train_and_save(data, tiny_recipe(), out, seed=0, weights="none")
    return tmp, data, out, meta


def test_sidecar_records_content_and_perceptual_hashes(trained):
    _, data, _, meta = trained
    split = meta["data"]["split"]
    for part in ("train", "val"):
        assert len(split["sha256"][part]) == len(split["paths"][part])
        assert len(split["phash"][part]) == len(split["paths"][part])
    ds = load_dataset(data, 32)
    where = dict(zip(ds.paths, ds.sha256))
    assert [where[p] for p in split["paths"]["train"]] == split["sha256"]["train"]


def test_renamed_copy_of_the_training_folder_is_excluded_by_content(trained, capsys):
    tmp, data, model, meta = trained
    copy = tmp / "renamed"
    shutil.rmtree(copy, ignore_errors=True)
    for rel in meta["data"]["split"]["paths"]["train"] + meta["data"]["split"]["paths"]["val"]:
        c, name = rel.split("/")
        (copy / c).mkdir(parents=True, exist_ok=True)
        shutil.copy(data / rel, copy / c / f"copy_of_{name}")
    # Three genuinely new images per class so something is left to score.
    for k, c in enumerate(("glass", "metal", "paper")):
        for i in range(3):
            px = np.clip(_photo(900 + 10 * k + i).astype(int) // 2 + [80 * k, 40, 120 - 40 * k],
                         0, 255).astype(np.uint8)
            Image.fromarray(px).save(copy / c / f"new_{i}.png")
    out = tmp / "out-renamed"
    assert main(["run", "--model", str(model), "--data", str(copy), "--out", str(out),
                 *FAST]) == 0
    printed = capsys.readouterr().out
    res = load_with_items(out)
    leak = res["checks"]["leakage"]
    n_train = len(meta["data"]["split"]["paths"]["train"])
    assert leak["counts"]["exact_train"] == n_train
    assert leak["counts"]["excluded"] == n_train
    assert all(r["path"].split("/")[1].startswith("copy_of_") for r in leak["exact_train"])
    paths = {i["path"] for i in res["items"]}
    assert not any(p.split("/")[1][8:] in {q.split("/")[1] for q in
                   meta["data"]["split"]["paths"]["train"]} for p in paths)
    assert res["checks"]["performance"]["n_items"] + res["checks"]["calibration"][
        "n_calibration"] == len(paths)
    assert f"{n_train} training images and 0 near copies excluded" in printed
    assert any(f["code"] == "leakage_excluded" for f in res["flags"])
    assert any(f["code"] == "leakage_validation" for f in res["flags"]) == (
        leak["counts"]["exact_val"] > 0)


def test_reencoded_and_resized_copies_are_left_out_as_near_copies(trained, capsys):
    tmp, data, model, meta = trained
    ev = tmp / "near"
    shutil.rmtree(ev, ignore_errors=True)
    picked = meta["data"]["split"]["paths"]["train"][:6]
    for k, rel in enumerate(picked):
        c, name = rel.split("/")
        (ev / c).mkdir(parents=True, exist_ok=True)
        im = Image.open(data / rel).convert("RGB")
        if k % 2:
            im.save(ev / c / f"q70_{name}.jpg", quality=70)
        else:
            im.resize((48, 48)).save(ev / c / f"small_{name}")
    for k, c in enumerate(("glass", "metal", "paper")):
        (ev / c).mkdir(parents=True, exist_ok=True)
        for i in range(4):
            Image.fromarray(_photo(5000 + 7 * i + 100 * k)).save(ev / c / f"fresh_{i}.png")
    runs = {}
    for mode in ("exclude", "flag"):  # the default, then the old behaviour
        (tmp / f"{mode}.toml").write_text(f'[data]\nnear_leakage = "{mode}"\n')
        out = tmp / f"out-near-{mode}"
        assert main(["run", "--config", str(tmp / f"{mode}.toml"), "--model", str(model),
                     "--data", str(ev), "--out", str(out), *FAST]) == 0
        runs[mode] = load_with_items(out), capsys.readouterr().out
    for mode, (res, _) in runs.items():
        leak = res["checks"]["leakage"]
        assert leak["counts"]["exact_train"] == 0 and leak["near_mode"] == mode
        flagged = {r["path"] for r in leak["near_train"]}
        assert len(flagged) == 6 and not any(p.split("/")[1].startswith("fresh_")
                                             for p in flagged)
        close = {r["path"] for r in leak["near_train"] if r["distance"] <= 2}
        assert {r["path"] for r in leak["near_copies"]} == close and len(close) >= 4
    res, printed = runs["exclude"]
    leak = res["checks"]["leakage"]
    assert leak["counts"]["near_excluded"] == leak["counts"]["near_copies"] == len(close)
    audited = {i["path"] for i in res["items"]}
    assert audited == {f"{c}/fresh_{i}.png" for c in ("glass", "metal", "paper")
                       for i in range(4)} | (flagged - close)
    assert f"0 training images and {len(close)} near copies excluded" in printed
    assert any(f["code"] == "leakage_near_excluded" for f in res["flags"])
    res, _ = runs["flag"]
    assert len({i["path"] for i in res["items"]}) == 18
    assert any(f["code"] == "leakage_near_copies" for f in res["flags"])


def test_everything_leaked_is_exit_2(trained, capsys):
    # (The model's own folder would be audited on its held-out split, same fingerprint.)
    tmp, data, model, _ = trained
    only = tmp / "only-train"
    shutil.rmtree(only, ignore_errors=True)
    meta = json.loads((model.parent / "m.keras.json").read_text())
    for rel in meta["data"]["split"]["paths"]["train"]:
        c, name = rel.split("/")
        (only / c).mkdir(parents=True, exist_ok=True)
        shutil.copy(data / rel, only / c / f"x_{name}")
    capsys.readouterr()
    rc = main(["run", "--model", str(model), "--data", str(only), "--out", str(tmp / "o-only"),
               *FAST])
    err = capsys.readouterr().err
    assert rc == status_codes.INPUT_ERROR
    assert "training images of this model" in err and err.count("\n") == 1
    assert not (tmp / "o-only" / "results.json").exists()


def _leak_config(tmp, mode):
    cfg = tmp / f"leak-{mode}.toml"
    cfg.write_text(f'[data]\nleakage = "{mode}"\n')
    return cfg


def test_leakage_error_mode_refuses_and_flag_mode_keeps_items(trained, capsys):
    tmp, data, model, meta = trained
    mixed = tmp / "mixed"
    shutil.rmtree(mixed, ignore_errors=True)
    make_folder(mixed, per_class=6, seed=11)
    first = meta["data"]["split"]["paths"]["train"][0]
    shutil.copy(data / first, mixed / first.split("/")[0] / "leaked.png")
    rc = main(["run", "--config", str(_leak_config(tmp, "error")), "--model", str(model),
               "--data", str(mixed), "--out", str(tmp / "o-err"), *FAST])
    assert rc == status_codes.INPUT_ERROR
    assert "leaked.png" in capsys.readouterr().err
    rc = main(["run", "--config", str(_leak_config(tmp, "flag")), "--model", str(model),
               "--data", str(mixed), "--out", str(tmp / "o-flag"), *FAST])
    assert rc == 0
    res = load_with_items(tmp / "o-flag")
    assert res["checks"]["leakage"]["counts"]["excluded"] == 0
    assert any(i["path"].endswith("leaked.png") for i in res["items"])
    assert any(f["code"] == "leakage_inflated" for f in res["flags"])


def test_bad_leakage_setting_is_refused(tmp_path, capsys):
    cfg = tmp_path / "a.toml"
    cfg.write_text('[data]\nleakage = "ignore"\n')
    assert main(["run", "--config", str(cfg), "--data", str(tmp_path)]) == \
        status_codes.INPUT_ERROR
    assert "Received `data.leakage='ignore'`" in capsys.readouterr().err


def test_band_index_finds_exactly_the_pairs_all_pairs_would():
    rng = np.random.default_rng(3)
    a = rng.integers(0, 2**63, 600, dtype=np.uint64)
    near = a[::5].copy()
    for k in range(len(near)):  # flip up to four bits
        for bit in rng.integers(0, 64, rng.integers(0, 5)):
            near[k] ^= np.uint64(1) << np.uint64(int(bit))
    hashes = np.concatenate([a, near, a[:7]])  # and some exact copies
    for d in (0, 3, 4, 10):
        pairs, count = near_pairs(hashes, None, d)
        dist = hamming(hashes, hashes)
        ii, jj = np.nonzero(np.triu(dist <= d, 1))
        assert [(i, j) for i, j, _ in pairs] == sorted(zip(ii.tolist(), jj.tolist()))
        assert count == len(ii)
        cross, n_cross = near_pairs(hashes[:300], hashes[300:], d)
        ii, jj = np.nonzero(hamming(hashes[:300], hashes[300:]) <= d)
        assert sorted((i, j) for i, j, _ in cross) == sorted(zip(ii.tolist(), jj.tolist()))
        assert n_cross == len(ii)


def test_many_copies_are_counted_but_listed_within_bounds():
    distinct = np.random.default_rng(4).integers(0, 2**63, 50, dtype=np.uint64)
    hashes = np.repeat(distinct, 40)  # 50 images, 40 copies each
    far = np.triu(hamming(distinct, distinct) > 4, 1) | np.tril(np.ones((50, 50), bool))
    assert far.all()  # random 64-bit hashes are far apart
    pairs, count = near_pairs(hashes, None, 4, limit=1000)
    assert count == 50 * 40 * 39 // 2 and len(pairs) == 1000


def test_the_hash_is_imagehash_phash_of_the_file_itself(tmp_path):
    """One published variant, on the file's own decode: the same as imagehash.phash
    (hex for hex) for JPEGs of the embedded set, a palette PNG and an RGBA PNG."""
    imagehash = pytest.importorskip("imagehash")
    from audit.config import DEFAULT_DIR
    from audit.core.imagehash import hash_to_hex
    from model.data import decode_image

    files = sorted((DEFAULT_DIR / "images").rglob("*.jpg"))[::9]
    rgb = np.asarray(Image.open(files[0]).convert("RGB"))
    Image.fromarray(rgb).convert("P", palette=Image.ADAPTIVE).save(tmp_path / "p.png")
    Image.fromarray(rgb).convert("RGBA").save(tmp_path / "a.png")
    files += [tmp_path / "p.png", tmp_path / "a.png"]
    for f in files:
        for size in (32, 96):
            _, h = decode_image(f, size, with_phash=True)
            assert hash_to_hex(np.array([h], np.uint64))[0] == str(imagehash.phash(
                Image.open(f).convert("RGB"))), f


def test_two_models_of_different_input_size_find_the_same_near_duplicates(trained):
    """The list depends on the files, not on the model: retrain the fixture's recipe at
    48 px on the same folder and audit the same near-duplicates."""
    from model.training import train_and_save
    from tests.conftest import tiny_recipe

    tmp, data, model, meta = trained
    other = tmp / "m48.keras"
    if not other.exists():
        train_and_save(data, tiny_recipe().with_overrides(image_size=48), other, seed=0,
                       weights="none")
    ev = tmp / "near-both"
    shutil.rmtree(ev, ignore_errors=True)
    for k, rel in enumerate(meta["data"]["split"]["paths"]["train"][:6]):
        c, name = rel.split("/")
        (ev / c).mkdir(parents=True, exist_ok=True)
        Image.open(data / rel).convert("RGB").save(ev / c / f"q{60 + k}_{name}.jpg",
                                                   quality=60 + k)
        shutil.copy(ev / c / f"q{60 + k}_{name}.jpg", ev / c / f"again_{name}.jpg")
    for c in ("glass", "metal", "paper"):
        (ev / c).mkdir(parents=True, exist_ok=True)
        for i in range(4):
            Image.fromarray(_photo(7000 + 7 * i + len(c))).save(ev / c / f"fresh_{i}.png")
    found = []
    for m in (model, other):
        out = tmp / f"out-{m.stem}"
        assert main(["run", "--model", str(m), "--data", str(ev), "--out", str(out),
                     *FAST]) == 0
        leak = load_results(out / "results.json")["checks"]["leakage"]
        assert leak["near_reference"] == "searched"
        found.append(({(r["path"], r["matches"], r["distance"]) for r in leak["near_train"]},
                      {(r["path"], r["matches"]) for r in leak["within_eval"]}))
    assert found[0] == found[1]
    assert len(found[0][0]) >= 6 and found[0][1]


def test_hashes_of_another_variant_are_not_compared_and_that_is_flagged(trained):
    tmp, data, model, meta = trained
    old = tmp / "old"
    old.mkdir(exist_ok=True)
    shutil.copy(model, old / "m.keras")
    side = dict(meta)
    side["data"] = {**meta["data"], "split": {k: v for k, v in meta["data"]["split"].items()
                                              if k != "phash_variant"}}
    (old / "m.keras.json").write_text(json.dumps(side))
    ev = tmp / "near-old"
    shutil.rmtree(ev, ignore_errors=True)
    make_folder(ev, classes=("glass", "metal", "paper"), per_class=6, seed=5)
    out = tmp / "out-old"
    assert main(["run", "--model", str(old / "m.keras"), "--data", str(ev), "--out", str(out),
                 *FAST]) == 0
    res = load_results(out / "results.json")
    assert res["checks"]["leakage"]["near_reference"].startswith("not searched: the model's "
                                                                  "record holds pHashes of")
    assert res["checks"]["leakage"]["counts"]["near_train"] == 0
    assert any(f["code"] == "near_duplicates_not_checked" for f in res["flags"])


def test_evaluation_and_calibration_near_duplicates_are_counted_and_listed():
    h = np.array([1, 3, 1 << 40, 7], np.uint64)
    train = Reference(["t/x"], ["sx"], np.array([1 << 60], np.uint64))
    rep = leakage_report(["a", "b", "c", "d"], h, ["e1", "e2", "c1", "c2"],
                         ["eval", "eval", "calibration", "calibration"], train,
                         Reference([], [], np.zeros(0, np.uint64)))
    assert rep["counts"]["within_eval_pairs"] == 1  # e1-e2: 1 bit
    assert rep["counts"]["eval_calibration_pairs"] == 4  # every pair within 3 bits
    assert {(r["path"], r["matches"], r["distance"]) for r in rep["eval_calibration"]} == {
        ("e1", "c1", 2), ("e1", "c2", 2), ("e2", "c1", 3), ("e2", "c2", 1)}
    assert rep["counts"]["near_copies"] == 0  # none near the training image


def test_the_training_folder_as_a_folder_and_as_a_manifest_is_one_audit(tiny_model_file,
                                                                        tmp_path):
    """The model's own training data is audited on its held-out split whether it is given
    as the folder or as a manifest of the same files: the same items, the same numbers."""
    import pandas as pd

    data = tiny_model_file.parent / "data"
    rows = sorted(p.relative_to(data).as_posix() for p in data.rglob("*.*"))
    manifest = tmp_path / "items.csv"
    pd.DataFrame({"path": [str(data / r) for r in rows],
                  "label": [r.split("/")[0] for r in rows]}).to_csv(manifest, index=False)
    runs = {}
    for how, flag, where in (("folder", "--data", data), ("manifest", "--manifest", manifest)):
        out = tmp_path / how
        assert main(["run", "--model", str(tiny_model_file), flag, str(where), "--out",
                     str(out), *FAST]) == 0
        runs[how] = load_with_items(out)
    folder, listed = runs["folder"], runs["manifest"]
    assert folder["data"]["eval"]["source"].startswith("held-out test split")
    assert listed["data"]["eval"]["source"] == folder["data"]["eval"]["source"]
    for section in ("performance", "calibration"):
        assert listed["checks"][section] == folder["checks"][section], section
    assert [i["sha256"] for i in listed["items"]] == [i["sha256"] for i in folder["items"]]
