"""The package layers: a package never imports one above it (README, package table).

Read from the sources with ``ast`` (every ``import`` and ``from ... import``, at module level
or inside functions), so a lazy import cannot hide a dependency.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: What each package may import of the project's packages (itself always).
ALLOWED: dict[str, set[str]] = {
    "design": set(),
    "shared": {"design"},
    "plant_sim": {"design", "shared"},
    "companion": {"design", "shared"},
    "tools": {"design", "shared", "plant_sim", "companion"},
}


def _project_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize("package", sorted(ALLOWED))
def test_a_package_imports_nothing_above_it(package):
    project = set(ALLOWED)
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for mod in _project_imports(path) & project - {package} - ALLOWED[package]:
            bad.append(f"{path.relative_to(ROOT)} imports {mod}")
    assert not bad, "\n".join(bad)


def test_design_cli_takes_the_disturbance_matrix_and_no_scenario():
    import json
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "design", "--scenario", "paper"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "--design-only" in r.stderr
    r = subprocess.run([sys.executable, "-m", "design", "--disturbance-matrix", "[1, 2]"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "--disturbance-matrix: expected a list of 12" in r.stderr
    from design.__main__ import _parse_disturbance

    col = [0.0] * 6 + [1.0] + [0.0] * 5
    assert _parse_disturbance(json.dumps(col)) == (tuple(col),)
    assert _parse_disturbance(json.dumps([col, col])) == (tuple(col), tuple(col))
