"""The code's floor plan: files and lines per package, the largest files and functions,
imports between the top-level packages (and their cycles), and how often config is read
as a dict.

    .venv/bin/python bench/floorplan.py
"""

from __future__ import annotations

import ast
import re
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("audit", "model", "sim", "reports")


def modules() -> dict[str, Path]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
            out[name] = path
    return out


def imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
        elif isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
    return {m for m in found if m.split(".")[0] in PACKAGES}


def layer(module: str) -> str:
    """audit.core is the ground; the rest of audit is the top floor."""
    return "audit.core" if module.startswith("audit.core") else module.split(".")[0]


def main() -> None:
    mods = modules()
    lines = defaultdict(int)
    files = defaultdict(int)
    sizes, funcs = [], []
    for name, path in mods.items():
        n = len(path.read_text().splitlines())
        lines[layer(name)] += n
        files[layer(name)] += 1
        sizes.append((n, str(path.relative_to(ROOT))))
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                funcs.append((node.end_lineno - node.lineno + 1,
                              f"{path.relative_to(ROOT)}:{node.name}"))
    print("files and lines per package")
    for pkg in sorted(lines):
        print(f"  {pkg:<12} {files[pkg]:>3} files {lines[pkg]:>6} lines")
    print("largest files:", ", ".join(f"{p} {n}" for n, p in sorted(sizes)[::-1][:6]))
    print("largest functions:", ", ".join(f"{p} {n}" for n, p in sorted(funcs)[::-1][:8]))
    edges = defaultdict(set)
    for name, path in mods.items():
        for target in imports(path):
            a, b = layer(name), layer(target)
            if a != b:
                edges[a].add(b)
    print("imports between packages:",
          "; ".join(f"{a} -> {', '.join(sorted(b))}" for a, b in sorted(edges.items())))
    cycles = sorted({tuple(sorted((a, b))) for a in list(edges) for b in edges[a]
                     if a in edges.get(b, set())})
    print("cycles:", ", ".join(f"{a} <-> {b}" for a, b in cycles) or "none")
    pattern = re.compile(r"config\[")
    count = sum(len(pattern.findall(p.read_text())) for p in mods.values())
    print(f"config[ reads: {count}")


if __name__ == "__main__":
    main()
