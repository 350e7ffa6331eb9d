"""The floor plan holds: ``audit.core`` is the ground (it imports nothing above it), and
``model``, ``sim`` and ``reports`` stand on it alone (they never import the rest of
``audit``). Read from the source with ``ast``, so a new import that breaks the rule fails
here before it becomes a cycle."""

from __future__ import annotations

import ast
import importlib
import inspect
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _imports(path: Path) -> list[tuple[int, str]]:
    out = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.append((node.lineno, node.module))
        elif isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
    return out


def _files(*folders: str) -> list[Path]:
    return sorted(p for f in folders for p in (ROOT / f).rglob("*.py"))


def _name(path: Path) -> str:
    return str(path.relative_to(ROOT))


@pytest.mark.parametrize("path", _files("model", "sim", "reports"), ids=_name)
def test_model_sim_and_reports_import_only_the_ground_of_audit(path):
    bad = [(n, m) for n, m in _imports(path)
           if (m == "audit" or m.startswith("audit.")) and not m.startswith("audit.core")]
    assert not bad, f"{path.relative_to(ROOT)} imports above audit.core: {bad}"


@pytest.mark.parametrize("path", _files("audit/core"), ids=_name)
def test_the_ground_imports_nothing_above_it(path):
    bad = [(n, m) for n, m in _imports(path)
           if m.split(".")[0] in ("model", "sim", "reports")
           or ((m == "audit" or m.startswith("audit.")) and not m.startswith("audit.core"))]
    assert not bad, f"{path.relative_to(ROOT)} imports above the ground: {bad}"


@pytest.mark.parametrize("path", _files("audit/checks"), ids=_name)
def test_no_check_imports_presentation(path):
    """Issue 44: a check says which chart it wants (audit.core.charts.chart) and the report
    draws it; lazy imports inside functions count (ast sees every import statement)."""
    bad = [(n, m) for n, m in _imports(path) if m.split(".")[0] == "reports"]
    assert not bad, f"{path.relative_to(ROOT)} imports presentation code: {bad}"


@pytest.mark.parametrize("path", _files("reports"), ids=_name)
def test_reports_read_results_not_the_data_layer(path):
    """docs/design.md: reports read results.json and the item table, never model/ (a
    decoder they need is handed to them)."""
    bad = [(n, m) for n, m in _imports(path) if m.split(".")[0] == "model"]
    assert not bad, f"{path.relative_to(ROOT)} imports the data layer: {bad}"


def test_importing_the_findings_loads_no_check():
    """Issue 44: presentation is reached from reports/; importing it loads no check."""
    import subprocess
    import sys

    code = ("import sys, reports.findings, reports.context, reports.charts; "
            "print(sorted(m for m in sys.modules if m.startswith(('audit.checks', 'model'))))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, check=True)
    assert proc.stdout.strip() == "[]", proc.stdout


def test_no_cycle_between_the_top_level_packages():
    layer = {}
    for path in _files("audit", "model", "sim", "reports"):
        rel = path.relative_to(ROOT)
        here = "audit.core" if rel.parts[:2] == ("audit", "core") else rel.parts[0]
        for _, m in _imports(path):
            there = "audit.core" if m.startswith("audit.core") else m.split(".")[0]
            if there in ("audit", "audit.core", "model", "sim", "reports") and there != here:
                layer.setdefault(here, set()).add(there)
    cycles = [(a, b) for a in layer for b in layer[a] if a in layer.get(b, set())]
    assert not cycles, cycles


def _public_checks():
    for path in sorted((ROOT / "audit" / "checks").glob("*.py")):
        if path.name.startswith("_"):
            continue
        for node in ast.parse(path.read_text(encoding="utf-8")).body:
            if isinstance(node, ast.FunctionDef) and not node.name.startswith("_"):
                yield path.stem, node


@pytest.mark.parametrize("module, node", list(_public_checks()),
                         ids=lambda v: v if isinstance(v, str) else v.name)
def test_every_public_check_function_documents_its_parameters(module, node):
    """NumPy style, as scikit-learn does; and every function given labels and
    probabilities calls the one validator or says which caller did."""
    # The docstring as help() shows it: shared parameters are put in by
    # audit.checks._validation.shares_params, so read the imported function.
    fn = getattr(importlib.import_module(f"audit.checks.{module}"), node.name)
    doc = inspect.getdoc(fn) or ""
    args = [a.arg for a in node.args.args + node.args.kwonlyargs]
    if args:
        assert "Parameters\n----------" in doc, f"{module}.{node.name}"
        for a in args:
            assert a in doc, f"{module}.{node.name}: parameter {a!r} not documented"
    if {"y_true", "y_prob"} <= set(args):
        assert "check_predictions" in ast.unparse(node) or "alidated" in doc, \
            f"{module}.{node.name} neither validates nor says who did"


def test_compute_order_follows_needs_not_display_order(monkeypatch):
    """Issue 44: ``order`` is where a section is shown; ``needs`` is what it reads."""
    from audit.core import registry

    fake = (registry.Check("a", "A", order=1, needs=("c",)), registry.Check("b", "B", order=2),
            registry.Check("c", "C", order=3))
    monkeypatch.setattr(registry, "checks", lambda: fake)
    assert [c.section for c in registry.compute_order()] == ["b", "c", "a"]
    looped = (registry.Check("a", "A", order=1, needs=("b",)),
              registry.Check("b", "B", order=2, needs=("a",)))
    monkeypatch.setattr(registry, "checks", lambda: looped)
    with pytest.raises(RuntimeError, match="need each other"):
        registry.compute_order()
    # The real checks: fairness after what it reads, though shown after them anyway.
    monkeypatch.undo()
    real = [c.section for c in registry.compute_order()]
    assert real.index("fairness") > real.index("per_class") > real.index("performance")


def _module_graph() -> dict[str, set[str]]:
    """module -> the project modules it imports, lazy imports inside functions included,
    annotation-only ones (under ``if TYPE_CHECKING``) left out, and the registry's dynamic
    import of every ``audit.checks`` module added."""
    mods = {".".join(f.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__"): f
            for f in _files("audit", "model", "sim", "reports")}
    graph: dict[str, set[str]] = {m: set() for m in mods}
    for name, path in mods.items():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        typing_only = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
                       and getattr(node.test, "id", None) == "TYPE_CHECKING"
                       for n in ast.walk(node)}
        for node in ast.walk(tree):
            if id(node) in typing_only:
                continue
            targets = []
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                targets = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            graph[name] |= {t for t in targets if t in mods and t != name}
    graph["audit.core.registry"] |= {m for m in mods if m.startswith("audit.checks.")}
    return graph


def _cycles(graph: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    out: list[frozenset[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(frozenset(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_no_cycle_between_files():
    """Issue 44: no cycle between files, lazy imports and the registry's dynamic loading of
    every check module counted (the checks import the plug-in API, audit.core.check, and
    audit.core.units, never the loader nor the catalogue that calls it)."""
    assert [sorted(c) for c in _cycles(_module_graph())] == []


def test_the_cycle_finder_finds_a_cycle():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert _cycles(graph) == [frozenset("abc")]
