"""results.json: the contract between the audit and the gate, report and archive.

The schema is ``audit/core/schema/results.schema.json`` (JSON Schema 2020-12); its
``schema_version`` is :data:`SCHEMA_VERSION`. Readers refuse any other major
version with a clear error. Files are written atomically (temp file + rename),
so a reader never sees half a file.
"""

from __future__ import annotations

import json
import math
from functools import lru_cache
from pathlib import Path

import numpy as np

from audit.core.errors import ResultsError
from audit.core.files import atomic_write_json
from audit.core.text import MAX_TEXT, cut_text  # noqa: F401 (MAX_TEXT: readers of results)

SCHEMA_VERSION = "2.7"
#: Major versions every reader accepts (1.x inlines its items; 2.x has items.parquet).
READABLE_MAJORS = ("1", "2")
SCHEMA_PATH = Path(__file__).parent / "schema" / "results.schema.json"


def schema() -> dict:
    """results.json's JSON Schema: the base file with every registered check's fragment
    under ``checks``."""
    from audit.core.registry import generation

    return _schema(generation())


@lru_cache(maxsize=2)
def _schema(generation: int) -> dict:
    from audit.core.registry import checks

    doc = json.loads(SCHEMA_PATH.read_text(encoding="utf-8"))
    section = doc["properties"]["checks"]
    section["required"] = [c.section for c in checks() if c.required]
    section["properties"] = {c.section: c.schema for c in checks() if c.schema is not None}
    return doc


def to_jsonable(obj):
    """Numpy scalars and arrays to plain Python; NaN and inf to None; text bounded
    (:data:`MAX_TEXT`)."""
    if isinstance(obj, str):
        return cut_text(obj)
    if isinstance(obj, dict):
        return {cut_text(str(k)): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


#: Deeper documents are refused before any reader walks them (results.json is ~8 deep).
MAX_DEPTH = 64


def _too_deep(doc) -> bool:
    stack = [(doc, 1)]
    while stack:
        node, depth = stack.pop()
        if depth > MAX_DEPTH:
            return True
        if isinstance(node, dict):
            stack.extend((v, depth + 1) for v in node.values())
        elif isinstance(node, list):
            stack.extend((v, depth + 1) for v in node)
    return False


def _cross_problems(results: dict) -> list[str]:
    """What the schema cannot say: names that must agree between sections."""
    classes = set(results["model"]["classes"])
    rob = results["checks"]["robustness"] or {"corruption_names": []}  # null: label-free
    for name in rob["corruption_names"]:
        entry = rob.get(name)
        if not isinstance(entry, dict):
            return [f"checks/robustness/{name} is missing (listed in corruption_names)"]
        for sev in rob["severities"]:
            if not isinstance(entry.get(f"severity_{sev}"), dict):
                return [f"checks/robustness/{name}/severity_{sev} is missing"]
    for k, item in enumerate(results.get("items") or []):
        if item["true"] not in classes or item["pred"] not in classes:
            return [f"items/{k}: class {item['true']!r} or {item['pred']!r} is not one of the "
                    "model's classes"]
    return []


def validate(results: dict, source: str = "results") -> None:
    """Raise ResultsError unless ``results`` matches the schema (and the cross checks)."""
    import jsonschema

    if _too_deep(results):
        raise ResultsError(f"{source}: nested deeper than {MAX_DEPTH} levels, not a results "
                           "file", "re-run the audit to regenerate it")

    version = results.get("schema_version") if isinstance(results, dict) else None
    if not isinstance(version, str) or version.split(".")[0] not in READABLE_MAJORS:
        raise ResultsError(
            f"{source}: schema_version {version!r} is not one this version reads "
            f"({', '.join(m + '.x' for m in READABLE_MAJORS)})",
            "re-run the audit with this version of waste-audit",
        )
    validator = jsonschema.Draft202012Validator(schema())
    error = next(iter(sorted(validator.iter_errors(results), key=lambda e: list(e.path))), None)
    if error is not None:
        where = "/".join(str(p) for p in error.absolute_path) or "(top level)"
        raise ResultsError(f"{source}: does not match the results schema at {where}: "
                           f"{error.message[:120]}", "re-run the audit to regenerate it")
    # Beyond the schema file: every metric of the catalogue present is a number or null.
    from audit.core.metrics import type_problems
    from audit.core.paths import metric_namespace

    problems = type_problems(metric_namespace(results)) + _cross_problems(results)
    if problems:
        raise ResultsError(f"{source}: {problems[0]}", "re-run the audit to regenerate it")


def write_results(results: dict, path: str | Path) -> Path:
    """Validate and atomically write a results.json."""
    results = to_jsonable(results)
    validate(results, str(path))
    return atomic_write_json(path, results)


def load_results(path: str | Path) -> dict:
    """Read and validate a results.json (ResultsError naming the file otherwise)."""
    path = Path(path)
    if path.is_dir():
        path = path / "results.json"
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ResultsError(f"results file {path} does not exist",
                           "run `audit run` first or pass the right path") from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ResultsError(f"{path}: not valid JSON ({str(exc)[:120]})",
                           "re-run the audit to regenerate it") from None
    except RecursionError:
        raise ResultsError(f"{path}: JSON nested too deeply to be a results file",
                           "re-run the audit to regenerate it") from None
    try:
        validate(data, str(path))
    except RecursionError:
        raise ResultsError(f"{path}: nested too deeply to be a results file",
                           "re-run the audit to regenerate it") from None
    return data
