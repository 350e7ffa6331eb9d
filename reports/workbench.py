"""The reviewer's workbench's data (``audit serve``): the audits under one folder (an
archive's entries, or one audit folder), each with its results.json, and its item table
queried in place with DuckDB: a page of rows at a time, never the whole table in memory.

Everything here reads; nothing writes into the folder. Queries are built from the item
table's own columns only (a name not in the table is a :class:`QueryError`, a value is
always a bound parameter), so a hostile query string can ask for nothing else.
"""

from __future__ import annotations

import contextlib
import math
import re
import threading
from dataclasses import dataclass, field
from pathlib import Path

from audit.core.errors import AuditError

#: Rows a page may hold (the JSON API and the HTML pages alike).
MAX_LIMIT = 500
DEFAULT_LIMIT = 50
#: Past this offset a page is refused (a table of 10 million rows pages to its end).
MAX_OFFSET = 50_000_000
#: Longest query value, and most query parameters, a request may carry.
MAX_VALUE = 256
MAX_PARAMS = 40
#: Columns the JSON rows leave out: bytes (the penultimate features), not JSON values.
BINARY_COLUMNS = ("features",)
#: Filters that are not a column: what results.json lists by item path.
ITEM_SETS = ("label_issue", "label_conflict", "near_duplicate")
_TRUE, _FALSE = ("true", "1", "yes"), ("false", "0", "no")
_ENTRY_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.-]{0,200}")


class QueryError(AuditError):
    """A request the workbench refuses (HTTP 400), with the reason."""


class NotFound(AuditError):
    """No such entry or item (HTTP 404)."""


@dataclass
class Entry:
    """One audit the workbench shows."""

    name: str
    folder: Path
    results: dict
    table: list[Path]  # the item table's files (one, or its shards), sha256-checked
    columns: dict[str, str]  # column -> DuckDB type
    manifest: dict[str, str] | None = None  # an archive entry's files: path -> sha256
    sets: dict[str, frozenset[str]] = field(default_factory=dict)  # ITEM_SETS -> paths


def _quoted(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


def _literal(text: str) -> str:
    return "'" + text.replace("'", "''") + "'"


def item_sets(results: dict) -> dict[str, frozenset[str]]:
    """The item paths results.json lists as likely label issues, label conflicts and
    near-duplicates (the filters ``label_issue``, ``label_conflict``, ``near_duplicate``)."""
    checks = results.get("checks") or {}
    labels = checks.get("labels") or {}
    issues = [i.get("path") for i in (labels.get("likely_issues") or {}).get("items") or []
              if isinstance(i, dict)]
    conflicts = [i.get("path") for g in (labels.get("conflicts") or {}).get("groups") or []
                 if isinstance(g, dict) for i in g.get("items") or [] if isinstance(i, dict)]
    near = [p for pair in near_pairs(results) for p in (pair["path"], pair["other"])]
    return {name: frozenset(p for p in paths if isinstance(p, str)) for name, paths in
            (("label_issue", issues), ("label_conflict", conflicts), ("near_duplicate", near))}


def near_pairs(results: dict) -> list[dict]:
    """Every near-duplicate pair results.json lists among the audited items (within the
    evaluation items, and evaluation against calibration): ``path``, ``other``,
    ``distance`` (pHash bits) and ``exact``."""
    leakage = (results.get("checks") or {}).get("leakage") or {}
    return [{"path": p["path"], "other": p["matches"], "distance": p.get("distance"),
             "exact": bool(p.get("exact"))}
            for key in ("within_eval", "eval_calibration") for p in leakage.get(key) or []
            if isinstance(p, dict) and isinstance(p.get("path"), str)
            and isinstance(p.get("matches"), str)]


@dataclass(frozen=True)
class Query:
    """A parsed, checked item query: SQL conditions over bound parameters."""

    where: str
    params: tuple
    order: str
    limit: int
    offset: int


def _number(text: str, what: str, kind: str):
    try:
        value = int(text) if kind == "int" else float(text)
    except ValueError:
        raise QueryError(f"{what}: {text[:40]!r} is not a number") from None
    if isinstance(value, float) and not math.isfinite(value):
        raise QueryError(f"{what}: {text[:40]!r} is not a finite number")
    return value


def _bounded(text: str | None, what: str, low: int, high: int, default: int) -> int:
    if text is None or text == "":
        return default
    value = _number(text, what, "int")
    if not low <= value <= high:
        raise QueryError(f"{what} must be between {low} and {high}, not {value}")
    return value


def _kind(duck_type: str) -> str:
    t = duck_type.upper()
    if t in ("BIGINT", "INTEGER", "SMALLINT", "TINYINT", "UBIGINT", "UINTEGER"):
        return "int"
    if t in ("DOUBLE", "FLOAT", "REAL", "DECIMAL") or t.startswith("DECIMAL"):
        return "float"
    if t == "BOOLEAN":
        return "bool"
    if t == "VARCHAR":
        return "text"
    return "other"  # lists, blobs: not filterable


def parse_query(params: list[tuple[str, str]], columns: dict[str, str],
                sets: dict[str, frozenset[str]]) -> Query:
    """A :class:`Query` from ``params`` (the query string's (key, value) pairs, in order).

    Keys: a column (``true=plastic``; repeated: any of the values), ``min.COLUMN`` and
    ``max.COLUMN`` (numeric ranges, inclusive), ``correct=true|false``, ``flipped=
    CORRUPTION.SEVERITY`` or ``flipped=any`` (the corrupted prediction is not the clean
    one), ``label_issue`` / ``label_conflict`` / ``near_duplicate`` ``=true|false``,
    ``sort=COLUMN`` (``-COLUMN``: descending; the row id breaks ties), ``limit`` (1 to
    :data:`MAX_LIMIT`) and ``offset``. A blank value is no filter (a form's empty field).
    Anything else is a :class:`QueryError`.
    """
    if len(params) > MAX_PARAMS:
        raise QueryError(f"{len(params)} query parameters; at most {MAX_PARAMS}")
    conditions: list[str] = []
    values: list = []
    equal: dict[str, list] = {}
    single: dict[str, str] = {}
    for key, value in params:
        if value == "":  # a form's blank field: any value
            continue
        if len(key) > MAX_VALUE or len(value) > MAX_VALUE:
            raise QueryError(f"a query parameter longer than {MAX_VALUE} characters")
        if key in ("limit", "offset", "sort", "correct", "flipped", *ITEM_SETS):
            if key in single:
                raise QueryError(f"{key} is given twice")
            single[key] = value
            continue
        bound, _, column = key.partition(".") if key.startswith(("min.", "max.")) else \
            ("", "", key)
        if column not in columns:
            close = sorted(columns)[:12]
            raise QueryError(f"unknown column {column[:60]!r} (the item table has: "
                             f"{', '.join(close)}{', ...' if len(columns) > 12 else ''})")
        kind = _kind(columns[column])
        if bound:
            if kind not in ("int", "float"):
                raise QueryError(f"{key}: {column} is not a numeric column")
            op = ">=" if bound == "min" else "<="
            conditions.append(f"{_quoted(column)} {op} ?")
            values.append(_number(value, key, kind))
        elif kind == "other":
            raise QueryError(f"{column} holds lists or bytes: it cannot be filtered")
        else:
            equal.setdefault(column, []).append(_typed(value, column, kind))
    for column, wanted in equal.items():
        conditions.append(f"{_quoted(column)} IN ({', '.join('?' * len(wanted))})")
        values += wanted
    if "correct" in single:
        right = _flag(single["correct"], "correct")
        conditions.append('"true" IS NOT NULL AND ' + (
            '"true" = "pred"' if right else '"true" IS DISTINCT FROM "pred"'))
    if "flipped" in single:
        conditions.append(_flipped(single["flipped"], columns))
    for name in ITEM_SETS:
        if name in single:
            paths = sorted(sets.get(name, ()))
            inside = _flag(single[name], name)
            if not paths:
                conditions.append("TRUE" if not inside else "FALSE")
            else:
                conditions.append(f'"path" {"IN" if inside else "NOT IN"} '
                                  f'({", ".join("?" * len(paths))})')
                values += paths
    order = '"id"'
    if single.get("sort"):
        name = single["sort"]
        desc = name.startswith("-")
        name = name.lstrip("-")
        if name not in columns or _kind(columns[name]) == "other":
            raise QueryError(f"sort: {name[:60]!r} is not a column that sorts")
        order = f'{_quoted(name)} {"DESC" if desc else "ASC"} NULLS LAST, "id"'
    return Query(where=" AND ".join(f"({c})" for c in conditions) or "TRUE",
                 params=tuple(values), order=order,
                 limit=_bounded(single.get("limit"), "limit", 1, MAX_LIMIT, DEFAULT_LIMIT),
                 offset=_bounded(single.get("offset"), "offset", 0, MAX_OFFSET, 0))


def _typed(value: str, column: str, kind: str):
    if kind in ("int", "float"):
        return _number(value, column, kind)
    if kind == "bool":
        return _flag(value, column)
    return value


def _flag(value: str, what: str) -> bool:
    if value.lower() in _TRUE:
        return True
    if value.lower() in _FALSE:
        return False
    raise QueryError(f"{what} must be true or false, not {value[:40]!r}")


def _flipped(value: str, columns: dict[str, str]) -> str:
    corrupted = [c for c in columns if c.startswith("corrupted.")]
    if value == "any":
        if not corrupted:
            return "FALSE"
        return " OR ".join(f'{_quoted(c)} IS DISTINCT FROM "pred"' for c in corrupted)
    column = f"corrupted.{value}"
    if column not in columns:
        names = sorted({c.split(".")[1] for c in corrupted})
        raise QueryError(f"flipped: {value[:60]!r} is not CORRUPTION.SEVERITY of this audit "
                         f"(corruptions: {', '.join(names) or 'none'}; or 'any')")
    return f'{_quoted(column)} IS DISTINCT FROM "pred"'


def _check_listed(folder: Path, rel: str, manifest: dict[str, str] | None) -> None:
    """NotFound unless ``folder / rel`` is in the entry's manifest with that sha256."""
    from audit.core.provenance import sha256_file

    path = folder / rel
    if manifest is None or rel not in manifest:
        raise NotFound(f"{path}: not a file of the archived entry's manifest",
                       "run `audit archive verify`")
    if not path.is_file() or sha256_file(path) != manifest[rel]:
        raise NotFound(f"{path}: changed since it was archived (sha256 differs)",
                       "run `audit archive verify`")


class Workbench:
    """The audits under ``root``: an archive (its entries, in log order) or one audit
    folder (one entry, named ``audit``). Entries are read when first asked for; their
    item tables' sha256 are checked then, once."""

    def __init__(self, root: str | Path, allowed_signers: str | None = None) -> None:
        from reports.archive import Archive

        self.root = Path(root).resolve()
        self.allowed_signers = allowed_signers
        self.archive = None
        if (self.root / "results.json").is_file():
            self._folders = {"audit": self.root}
        else:
            archive = Archive(self.root)
            folders = archive.entries() if self.root.is_dir() else []
            if not folders:
                raise NotFound(f"{self.root}: neither an archive (no entries) nor an audit "
                               "folder (no results.json)",
                               "pass an archive folder or the --out folder of `audit run`")
            self.archive = archive
            self._folders = {f.name.removeprefix(".tmp-"): f for f in folders}
            self._stamp = None
        self._entries: dict[str, Entry] = {}
        self._lock = threading.Lock()
        self._con = None

    # -- entries ------------------------------------------------------------------
    def names(self) -> list[str]:
        """The entries, in log order: read again when the log has grown (an audit archived
        while the workbench runs appears on the next page)."""
        self._refresh()
        return list(self._folders)

    def _refresh(self) -> None:
        if self.archive is None:
            return
        try:
            st = self.archive.log_path.stat()
            stamp = (st.st_size, st.st_mtime_ns)
        except OSError:
            stamp = None
        if stamp != getattr(self, "_stamp", None):
            with self._lock:
                self._folders = {f.name.removeprefix(".tmp-"): f
                                 for f in self.archive.entries()}
                self._stamp = stamp

    def entry(self, name: str) -> Entry:
        self._refresh()
        if not _ENTRY_NAME.fullmatch(name or "") or name not in self._folders:
            raise NotFound(f"no audit {name[:80]!r} here")
        with self._lock:
            if name not in self._entries:
                try:
                    self._entries[name] = self._load(name)
                except NotFound:
                    raise
                except AuditError as exc:  # a damaged results.json or item table
                    raise NotFound(f"audit {name}: {exc.message}", exc.hint) from None
            return self._entries[name]

    def _load(self, name: str) -> Entry:
        from audit.core.itemtable import check_table_schema, table_files
        from audit.core.provenance import sha256_file
        from audit.core.results import load_results

        folder = self._folders[name]
        manifest = self.archive.manifest_files(name) if self.archive is not None else None
        if self.archive is not None:
            # An archived entry is read only as archived: its results.json and table files
            # are the manifest's, byte for byte (a results.json edited to name a file
            # elsewhere is refused before it is read).
            _check_listed(folder, "results.json", manifest)
        results = load_results(folder / "results.json")
        files = []
        if results.get("items_table"):
            for path, record in table_files(results, folder):
                rel = path.relative_to(folder).as_posix() if path.is_relative_to(folder) \
                    else None
                if rel is None or ".." in Path(rel).parts:
                    raise NotFound(f"{folder / 'results.json'}: its item table {path} is not "
                                   "inside the audit folder", "re-run the audit")
                if manifest is not None:
                    _check_listed(folder, rel, manifest)
                elif sha256_file(path) != record["sha256"]:
                    raise NotFound(f"{path}: its sha256 is not the one results.json records",
                                   "the item table was changed; re-run the audit")
                check_table_schema(path, results)
                files.append(path)
        entry = Entry(name=name, folder=folder, results=results, table=files, columns={},
                      manifest=manifest, sets=item_sets(results))
        if files:
            con = self._connection()
            con.execute(f"CREATE OR REPLACE VIEW {_quoted('items_' + name)} AS SELECT * FROM "
                        f"read_parquet([{', '.join(_literal(str(p)) for p in files)}])")
            entry.columns = {row[0]: row[1] for row in con.execute(
                f"DESCRIBE {_quoted('items_' + name)}").fetchall()}
        return entry

    def _connection(self):
        if self._con is None:
            import duckdb

            # Bounded: a page query over 10 million rows stays within the server's budget.
            self._con = duckdb.connect(config={"memory_limit": "256MB", "threads": 2})
        return self._con

    def _cursor(self):
        with self._lock:
            return self._connection().cursor()

    # -- items --------------------------------------------------------------------
    def items(self, name: str, params: list[tuple[str, str]]) -> dict:
        """One page of an entry's items: ``{"total", "limit", "offset", "rows"}``; rows
        carry the item table's values unchanged (but :data:`BINARY_COLUMNS`)."""
        entry = self.entry(name)
        if not entry.table:
            raise NotFound(f"audit {name} has no item table (a 1.0 results.json)")
        q = parse_query(params, entry.columns, entry.sets)
        view = _quoted("items_" + name)
        shown = ", ".join(_quoted(c) for c in entry.columns if c not in BINARY_COLUMNS)
        with contextlib.closing(self._cursor()) as cur:
            total = cur.execute(f"SELECT count(*) FROM {view} WHERE {q.where}",
                                list(q.params)).fetchone()[0]
            res = cur.execute(f"SELECT {shown} FROM {view} WHERE {q.where} ORDER BY "
                              f"{q.order} LIMIT {q.limit} OFFSET {q.offset}", list(q.params))
            names = [d[0] for d in res.description]
            rows = [dict(zip(names, r)) for r in res.fetchall()]
        return {"total": int(total), "limit": q.limit, "offset": q.offset, "rows": rows}

    def item(self, name: str, item_id: int) -> dict:
        page = self.items(name, [("id", str(item_id))])
        if not page["rows"]:
            raise NotFound(f"audit {name} has no item {item_id}")
        return page["rows"][0]

    def flips(self, a: str, b: str, limit: int = 60) -> dict:
        """Items evaluated in both audits (matched by file sha256 and item id), grouped by how their
        prediction changed from ``a`` to ``b``: right -> wrong, wrong -> right and wrong
        -> another wrong class; counts by true class and the first ``limit`` of each."""
        ea, eb = self.entry(a), self.entry(b)
        if not ea.table or not eb.table:
            raise NotFound("both audits need an item table to compare items")
        va, vb = _quoted("items_" + a), _quoted("items_" + b)
        # The same file at the same place in both: a retrained model audited on the same
        # data (a file moved or relabelled is a different item).
        on = 'x."sha256" = y."sha256" AND x."item_id" = y."item_id" AND x."true" = y."true"'
        both = (f"FROM {va} x JOIN {vb} y ON {on} WHERE x.\"split\" = 'eval' "
                f"AND y.\"split\" = 'eval' AND x.\"true\" IS NOT NULL")
        kind = ("CASE WHEN x.\"pred\" = x.\"true\" THEN 'right_to_wrong' WHEN y.\"pred\" = "
                "x.\"true\" THEN 'wrong_to_right' ELSE 'changed_class' END")
        changed = f"{both} AND x.\"pred\" IS DISTINCT FROM y.\"pred\""
        kinds: dict[str, list] = {"right_to_wrong": [], "wrong_to_right": [],
                                  "changed_class": []}
        by_class: dict[str, dict[str, int]] = {}
        # Counted and picked in DuckDB: a retraining that flips half of 10 million items
        # still sends only ``limit`` rows of each kind here.
        with contextlib.closing(self._cursor()) as cur:
            n_matched = cur.execute(f"SELECT count(*) {both}").fetchone()[0]
            for true, k, n in cur.execute(f"SELECT x.\"true\", {kind} AS k, count(*) "
                                          f"{changed} GROUP BY 1, 2 ORDER BY 1, 2").fetchall():
                by_class.setdefault(true, dict.fromkeys(kinds, 0))[k] = int(n)
            picked = cur.execute(
                f"SELECT {kind} AS k, x.\"sha256\", x.\"true\", x.\"pred\", y.\"pred\", "
                f"x.\"id\", y.\"id\", x.\"path\" {changed} QUALIFY row_number() OVER "
                f"(PARTITION BY k ORDER BY x.\"true\", x.\"id\") <= {int(limit)} "
                f"ORDER BY x.\"true\", x.\"id\"").fetchall()
        for k, sha, true, pa, pb, ia, ib, path in picked:
            kinds[k].append({"sha256": sha, "true": true, "pred_a": pa, "pred_b": pb,
                             "id_a": ia, "id_b": ib, "path": path})
        counts = {k: sum(c[k] for c in by_class.values()) for k in kinds}
        return {"matched": int(n_matched), "counts": counts, "by_class": by_class,
                "items": kinds}
