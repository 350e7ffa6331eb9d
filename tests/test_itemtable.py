"""The item table's writer: the same rows give the same bytes however they arrive (dict
batches of any size, a worker's shard as an Arrow table, slices of one)."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from audit.core import itemtable
from audit.core.errors import ResultsError
from audit.core.itemtable import ItemTableWriter, arrow_schema

FIELDS = {"id": "int64", "item_id": "string", "confidence": "float64",
          "proba": "list<float64>", "meta.site": "string"}


def _rows(n: int) -> dict:
    rng = np.random.default_rng(3)
    proba = rng.dirichlet(np.ones(3), n)
    return {"id": np.arange(n), "item_id": [f"items/é {k}.png" for k in range(n)],
            "confidence": proba.max(axis=1), "proba": proba,
            "meta.site": [None if k % 4 == 0 else f"plant-{k % 3}" for k in range(n)]}


def _write(tmp_path, name: str, parts) -> dict:
    folder = tmp_path / name
    folder.mkdir()
    writer = ItemTableWriter(folder / "items.parquet", FIELDS, shard_rows=7)
    for part in parts:
        writer.write(part)
    return writer.close()


def _cut(rows: dict, edges: list[int]) -> list[dict]:
    return [{c: v[a:b] for c, v in rows.items()} for a, b in zip(edges, edges[1:])]


def test_rows_give_the_same_bytes_however_they_arrive(tmp_path, monkeypatch):
    monkeypatch.setattr(itemtable, "ROW_GROUP", 3)  # several row groups per shard
    rows = _rows(23)
    whole = pa.table({c: v.tolist() if isinstance(v, np.ndarray) else v
                      for c, v in rows.items()}, schema=arrow_schema(FIELDS))
    records = [
        _write(tmp_path, "one-batch", [rows]),
        _write(tmp_path, "uneven-batches", _cut(rows, [0, 1, 2, 9, 10, 22, 23])),
        _write(tmp_path, "arrow", [whole]),
        _write(tmp_path, "arrow-slices", [whole.slice(0, 5), whole.slice(5, 11),  # (offset, length)
                                          whole.slice(16)]),
        _write(tmp_path, "mixed", [_cut(rows, [0, 4])[0], whole.slice(4, 11),  # rows 4 .. 14
                                   _cut(rows, [15, 23])[0]]),
    ]
    assert records[0]["format"] == "parquet-dataset" and records[0]["rows"] == 23
    assert [s["rows"] for s in records[0]["shards"]] == [7, 7, 7, 2]
    assert all(r["sha256"] == records[0]["sha256"] for r in records), records
    back = pq.read_table(tmp_path / "arrow-slices" / "items").to_pydict()
    assert back["item_id"] == rows["item_id"] and back["meta.site"] == rows["meta.site"]
    assert back["proba"] == rows["proba"].tolist()


def test_a_column_left_out_is_null_and_foreign_columns_are_refused(tmp_path):
    rows = _rows(4)
    del rows["meta.site"]
    record = _write(tmp_path, "left-out", [rows])
    assert pq.read_table(tmp_path / "left-out" / record["file"]).column(
        "meta.site").null_count == 4
    writer = ItemTableWriter(tmp_path / "items.parquet", FIELDS)
    with pytest.raises(ResultsError, match="columns"):
        writer.write(pa.table({"id": [0], "other": ["x"]}))
