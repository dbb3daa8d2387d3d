"""The floors rule of docs/ARCHITECTURE.md, checked on the code: nothing imports upward.

Why: ``otsm_rt`` is what runs on the target; ``plant_emulator`` may use it; the tools couple both.
An upward import (even one inside a function) drags the tools' dependencies into the daemon or
makes two packages depend on each other. The rule is read from the document, so the doc and the
test cannot disagree.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DOC = REPO / "docs" / "ARCHITECTURE.md"
# the import name of each floor -> its folder in the checkout
FOLDERS = {"otsm_rt": "otsm_rt", "plant_emulator": "plant_emulator", "otsm_tools": "tools"}


def floors() -> list[str]:
    """The floors, bottom up, from the doc's line ``Floors (bottom up): a -> b -> c``."""
    m = re.search(r"^Floors \(bottom up\): (.+)$", DOC.read_text(encoding="utf-8"), re.M)
    assert m, f"{DOC}: no 'Floors (bottom up): ...' line"
    names = [n.strip(" `") for n in m.group(1).split("->")]
    assert set(names) == set(FOLDERS), names
    return names


def imported_packages(path: Path) -> set[tuple[str, int]]:
    """Top-level package of every import in *path* (module level and inside functions)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    out: set[tuple[str, int]] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update((a.name.split(".")[0], node.lineno) for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add((node.module.split(".")[0], node.lineno))
    return out


def upward_imports(package: str) -> list[str]:
    order = floors()
    above = set(order[order.index(package) + 1:])
    bad = []
    for path in sorted((REPO / FOLDERS[package]).rglob("*.py")):
        for name, line in sorted(imported_packages(path)):
            if name in above:
                bad.append(f"{path.relative_to(REPO)}:{line} imports {name}")
    return bad


def test_the_doc_states_three_floors_in_order():
    assert floors() == ["otsm_rt", "plant_emulator", "otsm_tools"]


@pytest.mark.parametrize("package", list(FOLDERS))
def test_no_package_imports_a_floor_above_it(package):
    assert upward_imports(package) == []


def test_the_checker_sees_an_upward_import_inside_a_function(tmp_path):
    p = tmp_path / "m.py"
    p.write_text("def f():\n    from otsm_tools.sim import engine\n    import plant_emulator.plant\n")
    assert {n for n, _ in imported_packages(p)} == {"otsm_tools", "plant_emulator"}
