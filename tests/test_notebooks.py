"""Every notebook runs top to bottom in fast mode (code cells executed in one namespace, in this
process, so compiled code already loaded by other tests is reused), with no committed outputs,
and uses the public API only. Each notebook checks its own results with asserts.

The same notebooks run under nbmake too: ``CHDDP_FAST=1 pytest --nbmake notebooks/`` (each
notebook reads ``FAST`` from that variable when the namespace does not set it)."""

import ast
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
NOTEBOOKS = sorted((ROOT / "notebooks").glob("*.ipynb"))
STUDIES = {"new_system", "paper_reproduction", "miqp_gap", "sweep_motion_cone"}


def _code(path: Path) -> list[str]:
    nb = json.loads(path.read_text())
    return ["".join(c["source"]) for c in nb["cells"] if c["cell_type"] == "code"]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebook_runs(path, monkeypatch):
    nb = json.loads(path.read_text())
    assert all(not c.get("outputs") and c.get("execution_count") is None
               for c in nb["cells"] if c["cell_type"] == "code"), "commit notebooks without outputs"
    monkeypatch.chdir(path.parent)
    namespace = {"FAST": True, "PROBLEMS": str(ROOT / "problems")}
    for i, source in enumerate(_code(path)):
        exec(compile(source, f"{path.name}[{i}]", "exec"), namespace)


def test_the_study_notebooks_exist():
    assert STUDIES <= {p.stem for p in NOTEBOOKS}


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_notebooks_use_the_public_api_only(path):
    """No private name of chddp_opt: no ``from chddp_opt... import _x``, no ``module._x``, no
    import of a private module."""
    imported: set[str] = set()
    for i, source in enumerate(_code(path)):
        tree = ast.parse(source, f"{path.name}[{i}]")
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("chddp_opt"):
                assert not any(part.startswith("_") for part in node.module.split(".")), node.module
                for a in node.names:
                    assert not a.name.startswith("_"), f"{path.name}: imports private {a.name}"
                    imported.add(a.asname or a.name)
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("chddp_opt"):
                        assert not any(p.startswith("_") for p in a.name.split(".")), a.name
                        imported.add((a.asname or a.name).split(".")[0])
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and node.attr.startswith("_") and not node.attr.startswith("__")
                    and isinstance(node.value, ast.Name) and node.value.id in imported):
                raise AssertionError(f"{path.name}: uses private {node.value.id}.{node.attr}")
