"""The re-audit cache ([run] cache): a re-audit scores only new or changed files, and its
results are the same bytes as a full audit's."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from audit.cli import main
from audit.core.files import OutputError
from audit.core.itemcache import DB_FILE, Entry, ItemCache
from tests.conftest import COLOURS, ROOT, make_folder, write_image


def _audit(model: Path, data: Path, out: Path, *extra: str) -> dict:
    assert main(["run", "--model", str(model), "--data", str(data), "--out", str(out),
                 "--quiet", "--no-sim", "--no-report", *extra]) == 0
    return json.loads((out / "results.json").read_text())


def _same(a: dict, b: dict) -> None:
    """Equal but for what the cache may change: timings, start and end, the cache path."""
    a, b = json.loads(json.dumps(a)), json.loads(json.dumps(b))
    for r in (a, b):
        for key in ("timings", "created_at", "finished_at"):
            r.pop(key)
        r["config"]["run"].pop("cache")
    assert a == b


def _splits(out: Path) -> tuple[list, list]:
    import pandas as pd

    frame = pd.read_parquet(out / "items.parquet", columns=["sha256", "split"])
    return frame["sha256"].tolist(), frame["split"].tolist()


def _table(out: Path) -> bytes:
    return (out / "items.parquet").read_bytes()


def test_re_audit_scores_only_new_and_changed_files_and_is_byte_identical(
        tiny_model_file, tmp_path):
    data = make_folder(tmp_path / "data", per_class=8, seed=5)
    ood = make_folder(tmp_path / "ood", classes=("plastic",), per_class=3, seed=6)
    cache = tmp_path / "cache"
    first = _audit(tiny_model_file, data, tmp_path / "a", "--ood", str(ood), "--cache", str(cache))
    n_files = 24 + 3
    assert first["timings"]["cache"] == {"hits": 0, "misses": n_files, "damaged": 0,
                                         "written": n_files, "hash_hits": 0,
                                         "hash_misses": n_files, "verified": 0}
    # The log grows by two files and one file is replaced by another photo.
    write_image(data / "glass" / "glass_new.jpg", COLOURS["glass"], seed=901)
    write_image(data / "paper" / "paper_new.png", COLOURS["paper"], seed=902)
    write_image(data / "metal" / "metal_1.jpg", COLOURS["metal"], seed=903)
    second = _audit(tiny_model_file, data, tmp_path / "b", "--ood", str(ood),
                    "--cache", str(cache))
    # Re-scored: the three new files, and the items the calibration split gave up to the
    # evaluation split (their corrupted passes were never made); the split is stable, so
    # at most one per class that grew.
    before = dict(zip(*_splits(tmp_path / "a")))
    moved = sum(before.get(sha) == "calibration" for sha, split in zip(*_splits(tmp_path / "b"))
                if split == "eval")
    assert moved <= 2
    # A sample of the hits (each stream's first among them) was scored again and agreed.
    verified = second["timings"]["cache"]["verified"]
    assert 3 <= verified <= n_files // 4  # the eval, calibration and OOD streams' first hits
    assert second["timings"]["cache"] == {"hits": n_files - 1 - moved, "misses": 3 + moved,
                                          "damaged": 0, "written": 3 + moved,
                                          "hash_hits": n_files - 1, "hash_misses": 3,
                                          "verified": verified}
    # The same audit without the cache (a config naming one, overridden): the same bytes.
    cfg = tmp_path / "audit.toml"
    cfg.write_text(f'[run]\ncache = "{cache.as_posix()}"\n')
    full = _audit(tiny_model_file, data, tmp_path / "c", "--ood", str(ood), "--config",
                  str(cfg), "--no-cache")
    assert "cache" not in full["timings"]
    _same(second, full)
    assert _table(tmp_path / "b") == _table(tmp_path / "c")
    # Another seed changes the corruption noise: nothing of the eval stream is reused.
    other = _audit(tiny_model_file, data, tmp_path / "d", "--cache", str(cache), "--seed", "7")
    assert other["timings"]["cache"]["hits"] == 0


def test_a_damaged_entry_is_recomputed_and_an_unreadable_cache_rebuilt(tiny_model_file,
                                                                       tmp_path):
    data = make_folder(tmp_path / "data", per_class=6, seed=8)
    cache = tmp_path / "cache"
    _audit(tiny_model_file, data, tmp_path / "a", "--cache", str(cache))
    with sqlite3.connect(cache / DB_FILE) as db:
        key, payload = db.execute("select key, payload from items limit 1").fetchone()
        flipped = bytes([payload[-1] ^ 1])
        db.execute("update items set payload = ? where key = ?", (payload[:-1] + flipped, key))
    again = _audit(tiny_model_file, data, tmp_path / "b", "--cache", str(cache))
    assert again["timings"]["cache"]["damaged"] == 1
    assert again["timings"]["cache"]["written"] == 1  # recomputed and replaced
    plain = _audit(tiny_model_file, data, tmp_path / "c")
    _same(again, plain)
    assert _table(tmp_path / "b") == _table(tmp_path / "c")

    (cache / DB_FILE).write_bytes(np.random.default_rng(0).bytes(8192))
    rebuilt = _audit(tiny_model_file, data, tmp_path / "d", "--cache", str(cache))
    assert rebuilt["timings"]["cache"]["hits"] == 0
    assert any("could not be read" in w and "rebuilt" in w for w in rebuilt["warnings"])
    assert list(cache.glob(f"{DB_FILE}.damaged-*"))
    assert _table(tmp_path / "d") == _table(tmp_path / "c")


@pytest.mark.parametrize("inside", [False, True])
def test_a_cache_that_is_a_file_or_inside_out_is_refused(tiny_model_file, image_folder,
                                                         tmp_path, capsys, inside):
    out = tmp_path / "out"
    place = out / "cache" if inside else tmp_path / "cache"
    place.parent.mkdir(exist_ok=True)
    place.write_text("mine")
    code = main(["run", "--model", str(tiny_model_file), "--data", str(image_folder), "--out",
                 str(out), "--quiet", "--no-sim", "--no-report", "--cache", str(place)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and str(place) in err[0], err
    assert ("inside --out" if inside else "folder") in err[0]
    assert place.read_text() == "mine" and not (out / "results.json").exists()


def test_entries_round_trip_and_file_hashes_follow_the_file(tmp_path):
    entry = Entry(raw=np.array([0.5, -1.25, 3.0], np.float32), phash=2**64 - 3,
                  features=np.arange(4, dtype=np.float32), corrupted=np.array([2, 0, 1]),
                  properties=np.array([1 / 3, 2.5]), deployed=np.array([0.2, 0.3, 0.5]))
    back = Entry.decode(entry.encode())
    for name in ("raw", "features", "corrupted", "properties", "deployed"):
        assert np.array_equal(getattr(back, name), getattr(entry, name))
        assert getattr(back, name).dtype == np.asarray(getattr(entry, name)).dtype or \
            name == "corrupted"
    assert back.phash == entry.phash
    assert Entry.decode(Entry(raw=entry.raw, phash=1).encode()).features is None
    with pytest.raises(ValueError):
        Entry.decode(entry.encode()[:-4])

    cache = ItemCache(tmp_path / "c")
    f = tmp_path / "x.bin"
    f.write_bytes(b"one")
    cache.put_hashes({str(f): (f.stat(), "h1")}, 100)
    assert cache.file_hashes([str(f)], 100) == {str(f): "h1"}
    assert cache.file_hashes([str(f)], 99) == {}  # another pixel limit: checked again
    f.write_bytes(b"three")  # another size (and time): read again
    assert cache.file_hashes([str(f)], 100) == {}


def test_two_audits_at_once_share_one_cache(tiny_model_file, tmp_path):
    data = make_folder(tmp_path / "data", per_class=6, seed=9)
    cache = tmp_path / "cache"
    runs = [subprocess.Popen([sys.executable, "-m", "audit.cli", "run", "--model",
                              str(tiny_model_file), "--data", str(data), "--out",
                              str(tmp_path / name), "--quiet", "--no-sim", "--no-report",
                              "--cache", str(cache)], cwd=ROOT, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True) for name in ("a", "b")]
    for run in runs:
        _, err = run.communicate(timeout=300)
        assert run.returncode == 0, err
    assert _table(tmp_path / "a") == _table(tmp_path / "b")
    third = _audit(tiny_model_file, data, tmp_path / "c", "--cache", str(cache))
    assert third["timings"]["cache"]["misses"] == 0
    assert _table(tmp_path / "c") == _table(tmp_path / "a")


def test_a_cache_locked_for_too_long_is_left_alone_and_said(tmp_path):
    cache = ItemCache(tmp_path / "c")
    cache.timeout_s = 0.2
    entry = Entry(raw=np.zeros(3, np.float32), phash=0)
    cache.put({"a": entry})
    holder = sqlite3.connect(cache.path, isolation_level=None)
    try:
        holder.execute("begin exclusive")
        cache.put({"b": entry})
        assert cache.broken and "locked" in cache.stats.notes[0]
        assert cache.get(["a"]) == {}  # turned off for the rest of the audit
    finally:
        holder.close()
    assert set(ItemCache(tmp_path / "c").get(["a", "b"])) == {"a"}  # nothing half-written
    (tmp_path / "d" / DB_FILE).mkdir(parents=True)
    with pytest.raises(OutputError, match="is not a file"):
        ItemCache(tmp_path / "d")


def _rewrite_entries(cache: Path, change) -> int:
    """Every entry of the cache's items table rewritten by ``change(Entry) -> Entry`` and
    authenticated with the real key (an attacker who has it, or a bug): how many."""
    from audit.core.itemcache import Entry, _mac, cache_key

    key = cache_key(cache)
    with sqlite3.connect(cache / DB_FILE) as db:
        rows = db.execute("select key, payload from items").fetchall()
        for k, payload in rows:
            new = change(Entry.decode(payload)).encode()
            db.execute("update items set payload = ?, digest = ? where key = ?",
                       (new, _mac(key, k, new), k))
    return len(rows)


def test_a_poisoned_cache_never_changes_a_number(tiny_model_file, tmp_path):
    """Issue 42: an entry rewritten with an unkeyed digest is damaged; one rewritten with
    the key is caught by the re-scored sample, the cache set aside, the audit run again."""
    import hashlib

    from audit.core.itemcache import _digest

    data = make_folder(tmp_path / "data", per_class=6, seed=12)
    cache = tmp_path / "cache"
    plain = _audit(tiny_model_file, data, tmp_path / "plain")
    _audit(tiny_model_file, data, tmp_path / "a", "--cache", str(cache))

    def always_glass(e):  # what a forger wants: every item confidently "glass"
        raw = np.full_like(e.raw, -20.0)
        raw[0] = 20.0
        corrupted = None if e.corrupted is None else np.zeros_like(e.corrupted)
        return type(e)(raw=raw, phash=e.phash, features=e.features, corrupted=corrupted,
                       properties=e.properties, deployed=e.deployed)

    # The attack of issue 42: payloads changed, the old unkeyed sha256 digest recomputed.
    with sqlite3.connect(cache / DB_FILE) as db:
        from audit.core.itemcache import Entry

        for k, payload in db.execute("select key, payload from items").fetchall():
            new = always_glass(Entry.decode(payload)).encode()
            db.execute("update items set payload = ?, digest = ? where key = ?",
                       (new, _digest(k, new), k))
    forged = _audit(tiny_model_file, data, tmp_path / "b", "--cache", str(cache))
    assert forged["timings"]["cache"]["hits"] == 0 and forged["timings"]["cache"]["damaged"]
    _same(forged, plain)
    assert _table(tmp_path / "b") == _table(tmp_path / "plain")
    # With the key: authentic entries that lie. The sample disagrees; nothing cached is used.
    assert _rewrite_entries(cache, always_glass) > 0
    lied = _audit(tiny_model_file, data, tmp_path / "c", "--cache", str(cache))
    assert any("re-audit cache distrusted" in w for w in lied["warnings"])
    assert "cache" not in lied["timings"]
    lied["warnings"] = [w for w in lied["warnings"] if "re-audit cache distrusted" not in w]
    _same(lied, plain)
    assert _table(tmp_path / "c") == _table(tmp_path / "plain")
    assert list(cache.glob(f"{DB_FILE}.distrusted-*")) and not (cache / DB_FILE).exists()
    assert hashlib.sha256(_table(tmp_path / "c")).hexdigest() == \
        lied["items_table"]["sha256"]


@pytest.mark.parametrize("change", [
    lambda e: type(e)(raw=e.raw[:-1], phash=e.phash, features=e.features,
                      corrupted=e.corrupted, properties=e.properties),  # a logit short
    lambda e: type(e)(raw=e.raw, phash=e.phash, features=e.features,
                      corrupted=np.full_like(e.corrupted, 99), properties=e.properties),
    lambda e: type(e)(raw=e.raw, phash=e.phash, features=e.features,
                      corrupted=np.full_like(e.corrupted, -3), properties=e.properties),
    lambda e: type(e)(raw=e.raw, phash=e.phash, features=None if e.features is None else
                      e.features[:3], corrupted=e.corrupted, properties=e.properties),
], ids=["logits", "class-99", "class-minus-3", "features"])
def test_entries_of_the_wrong_shape_are_damaged_not_exit_3(tiny_model_file, tmp_path, change):
    data = make_folder(tmp_path / "data", per_class=6, seed=13)
    cache = tmp_path / "cache"
    _audit(tiny_model_file, data, tmp_path / "a", "--cache", str(cache))
    n = _rewrite_entries(cache, lambda e: change(e) if e.corrupted is not None else e)
    again = _audit(tiny_model_file, data, tmp_path / "b", "--cache", str(cache))
    assert n and again["timings"]["cache"]["damaged"] > 0
    plain = _audit(tiny_model_file, data, tmp_path / "c")
    _same(again, plain)


def test_the_cache_writes_only_into_a_folder_of_its_own(tiny_model_file, tmp_path, capsys):
    data = make_folder(tmp_path / "data", per_class=4, seed=14)
    user_db = tmp_path / "mine.sqlite3"
    with sqlite3.connect(user_db) as db:
        db.execute("create table notes (t text)")
    before = user_db.read_bytes()
    linked = tmp_path / "linked"
    linked.mkdir()
    (linked / ".waste-audit-cache.json").write_text("{}")
    (linked / DB_FILE).symlink_to(user_db)
    for place, needle in ((data / "glass", "is not a cache folder of waste-audit"),
                          (linked, "is a link")):
        listing = sorted(p.name for p in place.iterdir())
        code = main(["run", "--model", str(tiny_model_file), "--data", str(data), "--out",
                     str(tmp_path / "o"), "--quiet", "--no-sim", "--no-report", "--cache",
                     str(place)])
        err = capsys.readouterr().err.strip().splitlines()
        assert code == 2 and len(err) == 1 and needle in err[0], err
        assert sorted(p.name for p in place.iterdir()) == listing
    assert user_db.read_bytes() == before
