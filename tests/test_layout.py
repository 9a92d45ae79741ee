"""The package layout's import rules: the stages exchange records, the back-ends never import
the front-end, readers and writers never import a stage, and core math imports no IO."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import ROOT

SRC = ROOT / "src"
PKG = SRC / "tunnelgraph"
CORE = ("records", "rings", "geometry", "cameras", "tunnel", "errors")
STAGES = ("sim", "frontend", "backend", "evaluation", "report")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(SRC).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> set[str]:
    """Every tunnelgraph module a file imports (relative imports resolved), also inside
    functions and under TYPE_CHECKING."""
    name = module_name(path)
    pkg = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("tunnelgraph")}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.startswith("tunnelgraph"):
                out.add(mod)
                out |= {f"{mod}.{a.name}" for a in node.names}  # `from pkg import module`
    return out


def _under(mod: str, *prefixes: str) -> bool:
    return any(mod == f"tunnelgraph.{p}" or mod.startswith(f"tunnelgraph.{p}.") for p in prefixes)


def _modules(*prefixes: str) -> list[Path]:
    return [p for p in sorted(PKG.rglob("*.py")) if _under(module_name(p), *prefixes)]


def test_the_rules_see_the_imports():
    got = imports(PKG / "backend" / "graph" / "families.py")
    assert "tunnelgraph.records" in got and "tunnelgraph.config" in got


@pytest.mark.parametrize(
    "prefix, forbidden",
    [
        ("backend", ("frontend", "sim", "io", "stages", "run", "cli", "report", "evaluation")),
        ("io", ("frontend", "backend", "sim", "evaluation", "report", "stages", "run", "cli")),
        (CORE, ("io", "stages", "run", "cli", *STAGES)),
        ("evaluation.metrics", ("io", "frontend", "backend", "sim", "stages", "report")),
        ("report", ("stages", "run", "cli", "evaluation.compare", "frontend", "backend", "sim")),
    ],
)
def test_import_rules(prefix, forbidden):
    prefixes = prefix if isinstance(prefix, tuple) else (prefix,)
    files = _modules(*prefixes)
    assert files, prefixes
    bad = [
        f"{module_name(p)} imports {m}"
        for p in files
        for m in sorted(imports(p))
        if _under(m, *forbidden)
    ]
    assert not bad, bad


def test_backend_import_is_light():
    """Importing the back-ends loads neither the front-end nor pymavlink or scipy.signal."""
    code = (
        "import sys, tunnelgraph.backend.solve, tunnelgraph.backend.graph; "
        "bad = [m for m in sys.modules if m.startswith(('tunnelgraph.frontend', 'pymavlink', "
        "'scipy.signal', 'tunnelgraph.sim', 'tunnelgraph.io'))]; print(','.join(bad))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ""
