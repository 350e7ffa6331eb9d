"""Property-based tests: no generated input ends in an internal error.

The property, for config files, rules files, results.json documents and image
folders: exit code 0, 1 or 2; at most one error line, under 300 characters; no
traceback. Run longer with ``pytest tests/test_fuzz.py --hypothesis-profile=long``.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import os
import shutil
import tempfile
from pathlib import Path

import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from audit.cli import main  # noqa: E402
from audit.core.metrics import catalogue, display_name  # noqa: E402
from tests.conftest import make_folder  # noqa: E402


def check_property(*args: str) -> int:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(list(args))
    text = err.getvalue()
    assert rc in (0, 1, 2), (rc, text)
    errors = [ln for ln in text.splitlines() if ln.startswith("audit:")]
    assert len(errors) <= 1, text
    assert all(len(ln) < 300 for ln in errors), errors
    assert "Traceback" not in text and "internal error" not in text, text
    return rc


# -- TOML writing (tomllib only reads) ------------------------------------------------
def toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return "nan" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) \
            else repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(v)


def toml_doc(doc: dict) -> str:
    lines = []
    for k, v in doc.items():
        if not isinstance(v, dict):
            lines.append(f"{json.dumps(k)} = {toml_value(v)}")
    for k, v in doc.items():
        if isinstance(v, dict):
            lines.append(f"[{json.dumps(k)}]")
            lines += [f"{json.dumps(a)} = {toml_value(b)}" for a, b in v.items()]
    return "\n".join(lines) + "\n"


scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12))
toml_scalars = st.one_of(st.booleans(), st.integers(-2**62, 2**62),
                         st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=12))
toml_values = st.recursive(toml_scalars, lambda inner: st.lists(inner, max_size=3), max_leaves=6)
json_values = st.recursive(scalars, lambda inner: st.one_of(
    st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=3)),
    max_leaves=8)

METRICS = sorted({display_name(m.pattern) for m in catalogue()}) + [
    "performance", "fairness.worst_class", "per_class.glass.recall", "ood.aurocc",
    "robustness.jpeg.severity_2.accuracy", "sim.violations", "leakage.counts.exact_train"]


@pytest.fixture(scope="module")
def results_file(shared_audit):
    """The shared small audit's results.json (read-only)."""
    return shared_audit() / "results.json"


rule_tables = st.fixed_dictionaries({}, optional={
    "metric": st.one_of(st.sampled_from(METRICS), st.text(max_size=20), toml_values),
    "op": st.one_of(st.sampled_from([">=", "<=", ">", "<", "==", "!=", "=>", ""]), toml_values),
    "value": toml_values, "severity": st.one_of(st.sampled_from(["fail", "warn"]), toml_values),
    "max_drop": toml_values, "max_rise": toml_values,
    "mode": st.one_of(st.sampled_from(["absolute", "relative"]), toml_values),
    "name": st.text(max_size=10), "limit": toml_values})


@given(rules=st.lists(rule_tables, max_size=4), raw=st.one_of(st.none(), st.text(max_size=60)))
def test_rules_files_never_crash(results_file, rules, raw):
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "rules.toml"
        if raw is not None:
            path.write_text(raw, encoding="utf-8", errors="surrogatepass")
        else:
            path.write_text("".join("[[rule]]\n" + toml_doc(r) for r in rules),
                            encoding="utf-8", errors="surrogatepass")
        check_property("gate", str(results_file), "--rules", str(path))


SECTIONS = {"model": ["path", "recipe", "unsafe", "preprocessing"],
            "data": ["eval", "calibration", "calibration_fraction", "ood", "skip_bad", "leakage",
                     "near_duplicate_distance", "follow_symlinks", "max_image_pixels"],
            "robustness": ["corruptions", "severities", "baseline"],
            "calibration": ["bins", "target_accuracy", "min_items"],
            "fairness": ["slice_bins", "alpha", "bootstrap"], "thresholds": ["rules_file"],
            "sim": ["enabled", "layout", "shuffle", "speed_factor", "tcp_speed_limit",
                    "reach_tolerance", "max_steps_per_move", "optimise_layout", "custom"],
            "report": ["enabled", "archive"]}
config_docs = st.dictionaries(
    st.one_of(st.sampled_from([*SECTIONS, "seed", "batch_size"]), st.text(max_size=6)),
    st.one_of(toml_values, st.dictionaries(
        st.one_of(st.sampled_from(sorted({k for ks in SECTIONS.values() for k in ks})),
                  st.text(max_size=6)), toml_values, max_size=4)), max_size=4)


@given(doc=config_docs)
def test_config_files_never_crash(tmp_path_factory, doc):
    # The model path never exists, so no audit starts: the property is that every
    # config is refused (or accepted) by validation, never by a crash.
    tmp = tmp_path_factory.mktemp("cfg")
    data = tmp / "data"
    make_folder(data, per_class=1)
    path = tmp / "audit.toml"
    path.write_text(toml_doc(doc), encoding="utf-8", errors="surrogatepass")
    rc = check_property("run", "--config", str(path), "--data", str(data), "--model",
                        str(tmp / "missing.keras"), "--out", str(tmp / "o"))
    assert rc == 2
    shutil.rmtree(tmp, ignore_errors=True)


def _paths(node, prefix=(), depth=0):
    yield prefix
    if depth >= 6:
        return
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, (*prefix, k), depth + 1)
    elif isinstance(node, list) and node:
        yield from _paths(node[0], (*prefix, 0), depth + 1)


_NEST = "__nested_5000_deep__"


def _mutate(doc, path, op, value):
    if not path:
        return value
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    if op == "delete" and isinstance(parent, dict):
        del parent[path[-1]]
    elif op == "nest":
        parent[path[-1]] = _NEST  # spliced in as text: json.dumps cannot nest this deep
    elif op == "huge":
        parent[path[-1]] = 10 ** 400 if isinstance(parent[path[-1]], int) else 1e308
    else:
        parent[path[-1]] = value
    return doc


@given(data=st.data())
def test_mutated_results_never_crash_gate_report_or_compare(results_file, data):
    base = json.loads(results_file.read_text())
    paths = [p for p in _paths(base) if p]
    path = data.draw(st.sampled_from(paths))
    op = data.draw(st.sampled_from(["replace", "delete", "nest", "huge"]))
    doc = _mutate(base, path, op, data.draw(json_values))
    with tempfile.TemporaryDirectory() as tmp:
        bad = Path(tmp) / "results.json"
        text = json.dumps(doc, allow_nan=True, default=str)
        text = text.replace(json.dumps(_NEST), "[" * 5000 + "]" * 5000)
        bad.write_text(text, encoding="utf-8", errors="surrogatepass")
        check_property("gate", str(bad))
        check_property("compare", str(results_file), str(bad))
        if data.draw(st.booleans()):
            check_property("report", str(bad), "--out", str(Path(tmp) / "r.html"))


def _png(size=(12, 10)) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", size, (120, 30, 200)).save(buf, format="PNG")
    return buf.getvalue()


FILE_KINDS = ["png", "truncated", "random", "empty", "dangling", "outside", "folder", "hidden",
              "bomb", "loop"]


@given(files=st.lists(st.tuples(st.sampled_from(["glass", "metal", "x y", ".hid"]),
                                st.sampled_from(FILE_KINDS),
                                st.sampled_from([".png", ".jpg", ".txt", ""]),
                                st.binary(max_size=40)), min_size=1, max_size=8),
       skip_bad=st.booleans())
def test_hostile_image_folders_are_bad_files_not_crashes(files, skip_bad):
    from audit.core.errors import DataError
    from model.data import load_dataset
    from tests.test_bad_input import write_bomb

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "data"
        outside = Path(tmp) / "outside.png"
        outside.write_bytes(_png())
        for k, (cls, kind, ext, blob) in enumerate(files):
            folder = root / cls
            folder.mkdir(parents=True, exist_ok=True)
            f = folder / f"f{k}{ext}"
            if kind == "png":
                f.write_bytes(_png())
            elif kind == "truncated":
                f.write_bytes(_png()[:30])
            elif kind == "random":
                f.write_bytes(blob or b"x")
            elif kind == "empty":
                f.write_bytes(b"")
            elif kind == "dangling":
                os.symlink(Path(tmp) / "gone.png", f)
            elif kind == "outside":
                os.symlink(outside, f)
            elif kind == "folder":
                f.mkdir()
            elif kind == "hidden":
                (folder / f".f{k}{ext}").write_bytes(_png())
            elif kind == "bomb":
                write_bomb(f)
            elif kind == "loop":
                os.symlink(f, f)
        try:
            ds = load_dataset(root, 16, skip_bad=skip_bad, workers=1)
        except DataError as exc:
            assert "\n" not in str(exc) and len(str(exc)) < 400
            return
        assert len(ds.paths) == len(ds.sha256) == len(ds.images)
        assert {b.path for b in ds.bad}.isdisjoint(ds.paths)
