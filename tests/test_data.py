"""Image folder loading, bad files, fingerprints and splits."""

from __future__ import annotations

import os
import re

import numpy as np
import pytest

from audit.core.errors import DataError
from model.data import load_dataset, stratified_split
from tests.conftest import make_folder, write_image


def test_loads_classes_in_sorted_order(image_folder):
    ds = load_dataset(image_folder, 24)
    assert ds.classes == ["glass", "metal", "paper"]
    assert ds.images.shape == (24, 24, 24, 3) and ds.images.dtype == np.uint8
    assert ds.class_counts == {"glass": 8, "metal": 8, "paper": 8}
    assert ds.paths[0] == "glass/glass_0.png"
    assert list(ds.labels[:8]) == [0] * 8


@pytest.mark.parametrize(
    "name, content, reason",
    [
        ("empty.jpg", b"", "zero-byte"),
        ("notes.txt", b"hello", "not an image file"),
        ("fake.png", b"this is not a png at all", "not a readable image"),
    ],
)
def test_bad_file_is_an_error_naming_it(image_folder, name, content, reason):
    (image_folder / "glass" / name).write_bytes(content)
    with pytest.raises(DataError, match=re.escape(name)) as info:
        load_dataset(image_folder, 24)
    assert reason in str(info.value) and "--skip-bad" in str(info.value)


def test_truncated_jpeg_is_reported(image_folder):
    good = (image_folder / "metal" / "metal_1.jpg").read_bytes()
    (image_folder / "metal" / "cut.jpg").write_bytes(good[: len(good) // 2])
    with pytest.raises(DataError, match="cut.jpg: corrupt or truncated"):
        load_dataset(image_folder, 24)


def test_skip_bad_records_instead_of_dropping(image_folder):
    (image_folder / "glass" / "empty.jpg").write_bytes(b"")
    ds = load_dataset(image_folder, 24, skip_bad=True)
    assert len(ds.paths) == 24
    assert [(b.path, b.reason) for b in ds.bad] == [("glass/empty.jpg", "zero-byte file")]
    assert ds.describe()["bad_files"] == [{"path": "glass/empty.jpg", "reason": "zero-byte file"}]


def test_empty_class_folder(image_folder):
    (image_folder / "plastic").mkdir()
    with pytest.raises(DataError, match="plastic holds no images"):
        load_dataset(image_folder, 24)


def test_no_class_folders(tmp_path):
    write_image(tmp_path / "loose.jpg", (1, 2, 3))
    with pytest.raises(DataError, match="has no class sub-folders"):
        load_dataset(tmp_path, 24)


def test_missing_folder(tmp_path):
    with pytest.raises(DataError, match="does not exist"):
        load_dataset(tmp_path / "nope", 24)


def test_nested_junk_and_hidden_files_are_recorded(image_folder):
    write_image(image_folder / "glass" / "sub" / "deep.jpg", (0, 0, 0))
    (image_folder / "glass" / ".DS_Store").write_bytes(b"\0\1")
    (image_folder / "README.txt").write_text("hi")
    ds = load_dataset(image_folder, 24)
    assert len(ds.paths) == 24
    reasons = {b.path: b.reason for b in ds.ignored}
    assert "nested folder" in reasons["glass/sub"]
    assert reasons["glass/.DS_Store"] == "hidden file"
    assert reasons["README.txt"] == "file outside a class folder"


def test_unicode_and_quotes_in_names(tmp_path):
    root = tmp_path / "données"
    write_image(root / "verre ü" / "bouteille \"é\" 1.jpg", (10, 200, 10))
    write_image(root / "métal" / "canette's.png", (200, 200, 200))
    ds = load_dataset(root, 16)
    assert ds.classes == ["métal", "verre ü"]
    assert 'verre ü/bouteille "é" 1.jpg' in ds.paths


def test_exif_orientation_is_applied(tmp_path):
    from PIL import Image

    arr = np.zeros((20, 40, 3), np.uint8)  # 40 wide, 20 high; left half white
    arr[:, :20] = 255
    img = Image.fromarray(arr)
    exif = img.getexif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise on display
    path = tmp_path / "d" / "a" / "x.jpg"
    path.parent.mkdir(parents=True)
    img.save(path, exif=exif, quality=95)
    write_image(tmp_path / "d" / "b" / "y.jpg", (0, 0, 0))
    ds = load_dataset(tmp_path / "d", 20)
    top, bottom = ds.images[0][:5].mean(), ds.images[0][-5:].mean()
    assert top > 200 and bottom < 50  # white half is now on top


def test_rgba_and_grey_are_converted_to_rgb(tmp_path):
    from PIL import Image

    root = tmp_path / "d"
    (root / "a").mkdir(parents=True)
    (root / "b").mkdir(parents=True)
    Image.new("RGBA", (10, 10), (255, 0, 0, 128)).save(root / "a" / "x.png")
    Image.new("L", (10, 10), 77).save(root / "b" / "y.webp")
    ds = load_dataset(root, 8)
    assert ds.images.shape == (2, 8, 8, 3)
    assert ds.images[1, 0, 0].tolist() == [77, 77, 77]


def test_class_the_model_does_not_know(image_folder):
    with pytest.raises(DataError, match=r"classes the model does not know: \['paper'\]"):
        load_dataset(image_folder, 24, classes=["glass", "metal"])


def test_fingerprint_is_stable_and_content_sensitive(tmp_path):
    a = make_folder(tmp_path / "a")
    b = make_folder(tmp_path / "b")
    fa, fb = load_dataset(a, 16).fingerprint, load_dataset(b, 16).fingerprint
    assert fa == fb and len(fa) == 64
    write_image(b / "glass" / "glass_1.jpg", (0, 0, 0))
    assert load_dataset(b, 16).fingerprint != fa
    (a / "glass" / "glass_1.jpg").rename(a / "glass" / "renamed.jpg")
    assert load_dataset(a, 16).fingerprint != fa


def test_split_is_deterministic_stratified_and_disjoint():
    labels = np.repeat([0, 1, 2], [50, 30, 7])
    parts = stratified_split(labels, (0.7, 0.15, 0.15), seed=3)
    again = stratified_split(labels, (0.7, 0.15, 0.15), seed=3)
    other = stratified_split(labels, (0.7, 0.15, 0.15), seed=4)
    assert all(np.array_equal(p, q) for p, q in zip(parts, again))
    assert not np.array_equal(parts[0], other[0])
    joined = np.concatenate(parts)
    assert sorted(joined) == list(range(len(labels)))
    for c, n in [(0, 50), (1, 30), (2, 7)]:
        counts = [int(np.sum(labels[p] == c)) for p in parts]
        assert sum(counts) == n
        assert abs(counts[0] - 0.7 * n) < 1 and counts[1] >= 1 and counts[2] >= 1


def test_split_fractions_must_sum_to_one():
    with pytest.raises(DataError, match=re.escape("(0.5, 0.2)")):
        stratified_split(np.zeros(4), (0.5, 0.2), 0)


def test_manifest_paths_joined_as_text_are_what_pathlib_makes_of_them():
    """The manifest's fast join (plain relative paths as text) against pathlib's, on
    random paths with every awkward part (``.``, ``..``, ``//``, trailing slashes, ``~``,
    spaces, backslashes, non-ASCII) and every kind of base."""
    import random
    from pathlib import Path

    from model.items import _joiner, absolute, local_path

    parts = ["a", "b", ".", "..", "", "x y", "é", "/", "//", "c.png", "~", "\\"]
    rng = random.Random(1)
    for base in (Path("."), Path("/"), Path("/tmp/x"), Path("rel/dir"), Path("../up")):
        join = _joiner(base)
        for _ in range(3000):
            written = "".join(rng.choice(parts) + rng.choice(["/", ""])
                              for _ in range(rng.randint(1, 5)))
            if written:
                assert join(written) == local_path(written, base), (base, written)
                joined = join(written)
                # The listing's absolute path: always os.path's.
                assert absolute(joined) == os.path.abspath(joined), joined
    plain = "/tmp/x/glass/a b.png"
    assert absolute(plain) is plain  # a plain absolute path is not copied
