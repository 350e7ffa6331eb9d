"""items.parquet: one row per audited item, beside results.json.

results.json keeps the aggregates and names this table (``items_table``: file,
rows, sha256, columns); every number of results.json can be recomputed from
it. Rows are written in stream order in row groups of a fixed size, so the
file's bytes (and its sha256) do not depend on the batch size.

Columns: ``id`` (row number: evaluation items first, then calibration, then
OOD, then reference), ``item_id`` (the item's id: its path in the folder or manifest),
``path``, ``sha256`` (of the file's bytes), ``split`` ("eval", "calibration",
"ood", "reference"), ``true`` (null for unlabelled and OOD items), ``pred``,
``confidence``, ``confidence_calibrated``, ``confidence_review``, ``proba``
and ``logits`` (lists, in class order), ``engine``, ``features`` (penultimate
features, float16 bytes; every row kind, OOD rows since schema 2.7), ``phash`` (the
file's perceptual hash, 16 hex digits; schema 2.7), ``ood_score``
(the OOD review rule's score, as compared with its threshold), ``score.<name>`` (every
OOD score: msp, energy, mahalanobis, knn; rounded to ``ood.score_resolution`` as the
detection metrics count them; schema 2.3), ``corrupted.<name>.<s>`` (the class predicted
under each corruption and severity; evaluation items), ``prop.<property>`` (image
properties of evaluation and reference items), ``meta.<column>`` (manifest metadata, as
text) and ``pred_deployed`` (with ``--deployed``).

On the items the OOD review rule was fitted on (the calibration split, or a reference
folder's items in a label-free audit) ``ood_score`` and the feature scores are the
out-of-sample ones the threshold was fixed with (cross-fitted Mahalanobis, leave-one-out
kNN). Reference rows are the drift reference's items: an earlier audit's evaluation rows
(copied), or the sampled items of a reference folder.
"""

from __future__ import annotations

import hashlib
import re
from pathlib import Path

import numpy as np

from audit.core.errors import ResultsError
from audit.core.provenance import sha256_file

TABLE_FILE = "items.parquet"
#: The folder of a sharded table (``[run] table_shard_rows``), beside results.json.
DATASET_DIR = "items"
ROW_GROUP = 4096
_SHARD_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]*/part-[0-9]{5}\.parquet")


_TYPES = {"int64": "int64", "string": "string", "float64": "float64", "bool": "bool_",
          "binary": "binary",
          "list<float64>": ("list_", "float64"), "list<float32>": ("list_", "float32")}


def arrow_schema(fields: dict[str, str]):
    """A pyarrow schema from column -> type name (int64, string, float64, bool, binary,
    list<float64>, list<float32>)."""
    import pyarrow as pa

    def typ(name: str):
        spec = _TYPES[name]
        if isinstance(spec, tuple):
            return getattr(pa, spec[0])(getattr(pa, spec[1])())
        return getattr(pa, spec)()

    return pa.schema([(c, typ(t)) for c, t in fields.items()])


class ItemTableWriter:
    """Append rows (dicts of equal-length columns, or Arrow tables of the writer's
    columns) to the item table, atomically named.

    Rows go out in row groups of ``ROW_GROUP`` as they come (memory: one row group). With
    ``shard_rows``, a table of more rows is a Parquet dataset instead of one file: the
    folder ``items/`` of shards ``part-00000.parquet``, ``part-00001.parquet``, ... of
    ``shard_rows`` rows each, in row order. Shard boundaries and row groups depend on the
    row count only, so the bytes do not depend on the batch size or the runner.
    """

    def __init__(self, path: str | Path, fields: dict[str, str],
                 shard_rows: int | None = None):
        self.path = Path(path)
        self.folder = self.path.with_name(DATASET_DIR)
        self.tmp = self.path.with_name(f".{DATASET_DIR}.part")
        self.shard_rows = shard_rows or None
        self.writer = None
        self.schema = arrow_schema(fields)
        self.pending: list = []  # pyarrow Tables of the schema, in row order
        self.n_pending = 0
        self.rows = 0
        self.shards: list[tuple[Path, int]] = []  # (file, rows) of every shard begun
        # A killed run's shards in this folder: only files of our own names are removed.
        for old in self.tmp.glob("part-*.parquet") if self.tmp.is_dir() else ():
            old.unlink()

    def _room(self) -> int:
        """Rows the next row group may hold: ROW_GROUP, less at a shard's end."""
        if self.shard_rows is None:
            return ROW_GROUP
        used = self.shards[-1][1] if self.writer is not None else 0
        return min(ROW_GROUP, self.shard_rows - used)

    def write(self, columns) -> None:
        """Append ``columns``: a dict of equal-length columns (lists or arrays; a column
        left out is null), or a pyarrow Table of this writer's columns (a worker's shard:
        appended as it is, never turned into Python objects)."""
        table = self._as_table(columns)
        if table.num_rows:
            self.pending.append(table)
            self.n_pending += table.num_rows
        while self.n_pending >= self._room():
            self._flush(self._room())

    def _as_table(self, columns):
        import pyarrow as pa

        if isinstance(columns, pa.Table):
            if columns.schema.names != self.schema.names:
                raise ResultsError(f"{self.path}: rows with columns {columns.schema.names[:6]}"
                                   f"... for a table of {self.schema.names[:6]}...",
                                   "report it: a shard of another audit was merged")
            return columns.cast(self.schema)
        n = len(next(iter(columns.values()))) if columns else 0
        return pa.table({c: _as_list(columns[c]) if c in columns else [None] * n
                         for c in self.schema.names}, schema=self.schema)

    def _flush(self, n: int) -> None:
        import pyarrow as pa
        import pyarrow.parquet as pq

        take, rest, got = [], [], 0
        for part in self.pending:
            if got >= n:
                rest.append(part)
                continue
            k = min(part.num_rows, n - got)
            take.append(part.slice(0, k))
            if k < part.num_rows:
                rest.append(part.slice(k))
            got += k
        self.pending, self.n_pending = rest, self.n_pending - got
        # One chunk per column, however the rows came (a batch, a shard, a slice of one):
        # the bytes written depend on the rows only.
        table = pa.concat_tables(take).combine_chunks()
        if self.writer is None:
            self.tmp.mkdir(exist_ok=True)
            shard = self.tmp / f"part-{len(self.shards):05d}.parquet"
            self.writer = pq.ParquetWriter(shard, self.schema, compression="zstd")
            self.shards.append((shard, 0))
        self.writer.write_table(table, row_group_size=ROW_GROUP)
        self.shards[-1] = (self.shards[-1][0], self.shards[-1][1] + got)
        self.rows += got
        if self.shard_rows is not None and self.shards[-1][1] >= self.shard_rows:
            self.writer.close()
            self.writer = None

    def close(self) -> dict:
        """Write what is left, rename into place; the record for results.json."""
        import pyarrow.parquet as pq

        while self.n_pending:
            self._flush(min(self._room(), self.n_pending))
        if not self.shards:
            raise ResultsError(f"{self.path}: no items to write", "audit at least one item")
        if self.writer is not None:
            self.writer.close()
            self.writer = None
        columns = pq.read_schema(self.shards[0][0]).names
        if len(self.shards) == 1:
            self.shards[0][0].replace(self.path)
            self.tmp.rmdir()
            return {"file": self.path.name, "rows": self.rows,
                    "sha256": sha256_file(self.path), "columns": columns,
                    "format": "parquet"}
        if self.folder.exists():
            raise ResultsError(f"{self.folder}: already exists, so the sharded item table "
                               "cannot be written there", "audit into an empty folder")
        self.tmp.replace(self.folder)
        shards = [{"file": f"{DATASET_DIR}/{f.name}", "rows": n,
                   "sha256": sha256_file(self.folder / f.name)} for f, n in self.shards]
        return {"file": DATASET_DIR, "rows": self.rows, "sha256": dataset_digest(shards),
                "columns": columns, "format": "parquet-dataset", "shards": shards}


def dataset_digest(shards: list[dict]) -> str:
    """One sha256 for a sharded table: of its shards' ``file sha256`` lines, in row order
    (so a shard changed, added, dropped or reordered changes it)."""
    lines = "".join(f"{s['file']} {s['sha256']}\n" for s in shards)
    return hashlib.sha256(lines.encode()).hexdigest()


def _as_list(values) -> list:
    if isinstance(values, np.ndarray):
        return values.tolist()
    return list(values)


def table_path(results: dict, base: str | Path, *, must_exist: bool = False) -> Path | None:
    """Where the results' item table is: its file, or the folder of a sharded table (None
    for a 1.0 file, which inlines its items); with ``must_exist``, ResultsError when the
    file or any shard is not there."""
    record = results.get("items_table")
    if not record:
        return None
    path = Path(base) / record["file"]
    if must_exist:
        for shard, _ in table_files(results, base):
            if not shard.is_file():
                raise ResultsError(f"{shard}: the item table of this results.json is missing",
                                   f"keep {record['file']} beside results.json (or re-run "
                                   "the audit)")
    return path


def table_files(results: dict, base: str | Path) -> list[tuple[Path, dict]]:
    """The table's files in row order, each with its record (file, sha256, rows): the one
    file, or every shard of a sharded table. ResultsError for a shard that is not inside
    the table's folder (a results.json naming files elsewhere is refused, never read)."""
    record = results["items_table"]
    if record.get("format") != "parquet-dataset":
        return [(Path(base) / record["file"], record)]
    shards = record.get("shards") or []
    for shard in shards:
        name = str(shard.get("file", ""))
        if not _SHARD_NAME.fullmatch(name) or not name.startswith(f"{record['file']}/"):
            raise ResultsError(f"{Path(base) / 'results.json'}: item table shard {name!r} is "
                               f"not a part-NNNNN.parquet file in {record['file']}/",
                               "the results were altered; re-run the audit")
    if dataset_digest(shards) != record["sha256"] or \
            sum(int(s["rows"]) for s in shards) != record["rows"]:
        raise ResultsError(f"{Path(base) / 'results.json'}: the shard list of the item table "
                           "does not match its sha256 or row count",
                           "the results were altered; re-run the audit")
    return [(Path(base) / s["file"], s) for s in shards]


def load_table(results: dict, base: str | Path, *, verify: bool = True,
               columns: list[str] | None = None):
    """The item table as a pandas DataFrame (every shard of a sharded table, in row
    order); a 1.0 results.json's inline items too. ``columns``: only these (and the
    required ones), to keep a large table's frame small.

    Raises ResultsError when a file is missing, its sha256 is not the one results.json
    records, or its columns, types or values are not an item table's.
    """
    path = table_path(results, base, must_exist=True)
    if path is None:
        return _frame_of_items(results.get("items") or [], results.get("ood_items") or [],
                               results)
    wanted = None if columns is None else list(dict.fromkeys([*REQUIRED_COLUMNS, *columns]))
    frame = _read_arrow(results, base, path, verify, wanted).to_pandas()
    check_table_values(frame, results, path)
    return frame


def load_matrix(results: dict, base: str | Path, column: str = "proba", *,
                verify: bool = True) -> np.ndarray:
    """One list column of every row (``proba``, ``logits``) as an array of shape
    (n_rows, k), float64, in row order: what a pandas column of one array per row holds,
    without an object per row (a million rows' probabilities in 48 MB, not 200).

    Raises ResultsError as :func:`load_table`, and when a row's list is missing or not
    of the first row's length."""
    import pyarrow.compute as pc

    path = table_path(results, base, must_exist=True)
    if path is None:
        raise ResultsError(f"{base}: no item table file to read {column!r} from",
                           "re-run the audit with this version")
    values = _read_arrow(results, base, path, verify, [column]).column(column).combine_chunks()
    n = len(values)
    lengths = pc.list_value_length(values).to_numpy(zero_copy_only=False) if n else \
        np.zeros(0, np.int64)
    if values.null_count or (n and np.any(lengths != lengths[0])):
        raise ResultsError(f"{path}: column {column!r} has rows of different lengths or "
                           "none", "the table was altered; re-run the audit")
    width = int(lengths[0]) if n else 0
    return np.asarray(values.flatten().to_numpy(zero_copy_only=False),
                      np.float64).reshape(n, width)


def _read_arrow(results: dict, base: str | Path, path: Path, verify: bool,
                wanted: list[str] | None):
    """Every shard's ``wanted`` columns (all when None), checked and concatenated."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    parts = []
    for shard, record in table_files(results, base):
        if verify:
            digest = sha256_file(shard)
            if digest != record["sha256"]:
                raise ResultsError(f"{shard}: sha256 {digest[:12]} is not the "
                                   f"{record['sha256'][:12]} results.json records",
                                   "the table was changed or replaced; re-run the audit")
        try:
            names = check_table_schema(shard, results)
            parts.append(pq.read_table(shard, columns=None if wanted is None else
                                       [c for c in wanted if c in names]))
        except ResultsError:
            raise
        except Exception as exc:  # pyarrow raises several types for a damaged file
            raise ResultsError(f"{shard}: not a readable Parquet file ({str(exc)[:100]})",
                               "re-run the audit to regenerate it") from None
    try:
        return pa.concat_tables(parts)
    except pa.ArrowInvalid as exc:  # shards whose schemas differ
        raise ResultsError(f"{path}: its shards do not share one schema ({str(exc)[:100]})",
                           "the table was altered; re-run the audit") from None


#: Columns every reader needs, and the Arrow type of every column the audit writes
#: (prefixed families by their prefix).
REQUIRED_COLUMNS = ("id", "item_id", "split", "true", "pred")
_COLUMN_TYPES = {"id": "int64", "item_id": "string", "path": "string", "sha256": "string",
                 "split": "string", "true": "string", "pred": "string",
                 "confidence": "double", "confidence_calibrated": "double",
                 "confidence_review": "double", "proba": "list<element: double>",
                 "logits": "list<element: float>", "engine": "string", "features": "binary",
                 "ood_score": "double", "phash": "string", "pred_deployed": "string"}
_PREFIX_TYPES = {"corrupted.": "string", "prop.": "double", "meta.": "string",
                 "score.": "double"}
SPLITS = ("eval", "calibration", "ood", "reference")


def _expected_type(column: str) -> str | None:
    if column in _COLUMN_TYPES:
        return _COLUMN_TYPES[column]
    return next((t for p, t in _PREFIX_TYPES.items() if column.startswith(p)), None)


def _written_by(results: dict) -> str:
    tool = results.get("tool") or {}
    return (f"written by waste-audit {tool.get('version', '?')} at "
            f"{results.get('created_at', '?')}")


def check_table_schema(path: Path, results: dict) -> list[str]:
    """The table's (or one shard's) columns and their types against what results.json
    records and what readers need, before any row is read (ResultsError naming the
    column); the column names."""
    import pyarrow.parquet as pq

    schema = pq.read_schema(path)
    types = {f.name: str(f.type).replace("large_", "") for f in schema}
    recorded = (results.get("items_table") or {}).get("columns") or []
    hint = "the table was altered; re-run the audit to regenerate it"
    for column in [*REQUIRED_COLUMNS, *recorded]:
        if column not in types:
            raise ResultsError(f"{path}: column {column!r} is missing (the table was "
                               f"{_written_by(results)})", hint)
    for column, typ in types.items():
        want = _expected_type(column)
        if want is not None and typ != want and typ != "null":
            raise ResultsError(f"{path}: column {column!r} holds {typ}, not {want} (the table "
                               f"was {_written_by(results)})", hint)
    return list(types)


def check_table_values(frame, results: dict, path: Path | str) -> None:
    """Class and split names in the table are the model's (a reader indexes by them)."""
    classes = set((results.get("model") or {}).get("classes") or [])
    hint = "the table was altered; re-run the audit to regenerate it"
    bad_split = set(frame["split"].dropna().unique()) - set(SPLITS)
    if bad_split or frame["split"].isna().any():
        shown = sorted(map(str, bad_split))[:3] or [None]
        raise ResultsError(f"{path}: column 'split' holds {shown}, not one of {list(SPLITS)}",
                           hint)
    for column in frame.columns:
        if column in ("true", "pred", "pred_deployed") or column.startswith("corrupted."):
            names = set(frame[column].dropna().unique())
            if not names <= classes:
                extra = sorted(map(str, names - classes))[:3]
                raise ResultsError(f"{path}: column {column!r} holds {extra}, which are not "
                                   f"the model's classes {sorted(classes)}", hint)
    ids = frame["id"]
    if ids.isna().any() or ids.duplicated().any():
        raise ResultsError(f"{path}: column 'id' has missing or repeated row numbers", hint)


def _frame_of_items(items: list[dict], ood_items: list[dict], results: dict):
    import pandas as pd

    severities = (results.get("checks", {}).get("robustness") or {}).get("severities") or []
    rows = []
    for item in items:
        row = {k: v for k, v in item.items() if k not in ("corrupted", "properties")}
        for name, preds in (item.get("corrupted") or {}).items():
            for s, p in zip(severities, preds):
                row[f"corrupted.{name}.{s}"] = p
        for prop, v in (item.get("properties") or {}).items():
            row[f"prop.{prop}"] = v
        rows.append(row)
    start = len(items)
    rows += [{**i, "id": start + k, "split": "ood", "true": None}
             for k, i in enumerate(ood_items)]
    return pd.DataFrame(rows)


def item_records(results: dict, base: str | Path, splits=("eval", "calibration")) -> list[dict]:
    """Items of ``splits`` as records in the 1.0 shape (``corrupted`` lists per
    corruption, ``properties``), for readers written against it (sim, report, compare)."""
    frame = load_table(results, base)
    frame = frame[frame["split"].isin(list(splits))]
    severities = (results["checks"].get("robustness") or {}).get("severities") or []
    names = (results["checks"].get("robustness") or {}).get("corruption_names") or []
    props = [c for c in frame.columns if c.startswith("prop.")]
    out = []
    for row in frame.to_dict("records"):
        rec = {k: _plain(v) for k, v in row.items()
               if not k.startswith(("corrupted.", "prop.", "features"))}
        if rec["split"] == "eval":
            rec["corrupted"] = {n: [row.get(f"corrupted.{n}.{s}") for s in severities]
                                for n in names}
            rec["properties"] = {p[5:]: row[p] for p in props}
        out.append(rec)
    return out


def encode_features(features: np.ndarray) -> list[bytes]:
    """Rows of penultimate features (n, d) as the table's cells: float16 little-endian."""
    return [f.astype("<f2").tobytes() for f in features]


def decode_features(cells) -> np.ndarray | None:
    """The table's ``features`` cells back as (n, d) float32; None when a cell is missing
    (the audit stored no features) or there are none."""
    cells = list(cells)
    if not cells or any(c is None or (isinstance(c, float) and np.isnan(c)) for c in cells):
        return None
    return np.stack([np.frombuffer(c, "<f2") for c in cells]).astype(np.float32)


def item_features(results: dict, base: str | Path, split: str = "eval"
                  ) -> tuple[list[str], np.ndarray | None]:
    """(item ids, penultimate features (n, d) float32) of one split's items, from the
    table's float16 ``features`` column; None when the audit stored none."""
    frame = load_table(results, base)
    if "features" not in frame.columns:
        return [], None
    frame = frame[(frame["split"] == split) & frame["features"].notna()]
    feats = decode_features(frame["features"])
    return (frame["item_id"].tolist(), feats) if feats is not None else ([], None)


def _plain(value):
    """A table cell as plain Python: arrays to lists, missing values (NaN) to None."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, float) and np.isnan(value):
        return None
    return value


def attach_items(results: dict, base: str | Path, *, missing_ok: bool = False) -> dict:
    """A shallow copy of ``results`` whose ``items`` holds the evaluation and calibration
    items as records and ``ood_items`` the OOD ones (read from items.parquet for a 2.x
    file; a 1.x file already has them).

    With ``missing_ok`` a missing or altered table gives no items and the reason in
    ``items_problem`` (the report and compare then show the aggregates only).
    """
    if results.get("items") is not None and not results.get("items_table"):
        return results
    try:
        return {**results, "items": item_records(results, base),
                "ood_items": item_records(results, base, ("ood",))}
    except ResultsError as exc:
        if not missing_ok:
            raise
        return {**results, "items": [], "ood_items": [], "items_problem": exc.message}


def results_folder(path: str | Path) -> Path:
    """The folder of a results.json given as the file or its folder."""
    path = Path(path)
    return path if path.is_dir() else path.parent


def audit_files(path: str | Path) -> list[Path]:
    """The files a reader of the audit at ``path`` (results.json or its folder) reads:
    results.json and the item table (one file, or every shard), found without parsing,
    so a command can refuse to write over one of them before any work."""
    path = Path(path)
    folder = results_folder(path)
    results = path if path.is_file() else folder / "results.json"
    return [results, folder / "items.parquet", *sorted((folder / "items").glob("*.parquet"))]


#: What an item table of an older schema does not hold, by the minor version that added
#: it: such a table is still read, and readers say what it cannot recompute.
_ADDED_IN = (
    ((2, 3), lambda cols: not any(c.startswith("score.") for c in cols),
     "the per-item OOD scores of every row kind (score.* columns): only the review rule's "
     "ood_score on evaluation and OOD rows, so other detectors' AUROC and the review "
     "threshold cannot be recomputed"),
    ((2, 3), lambda cols: True,
     "the drift reference's items (reference rows): KS, PSI and MMD cannot be recomputed "
     "from this table alone"),
)


def recompute_gaps(results: dict) -> list[str]:
    """What the item table of an older results.json cannot recompute (empty for the
    current schema): one sentence each, for readers to print."""
    try:
        major, minor = (int(x) for x in str(results.get("schema_version", "0.0")).split(".")[:2])
    except ValueError:
        return []
    record = results.get("items_table") or {}
    columns = record.get("columns") or []
    if major != 2 or not record:
        return []
    gaps = [why for (ma, mi), missing, why in _ADDED_IN
            if (major, minor) < (ma, mi) and missing(columns)]
    if (major, minor) < (2, 3) and (results.get("checks") or {}).get("drift") is None:
        gaps = [g for g in gaps if "drift" not in g]
    return gaps
