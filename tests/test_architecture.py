"""The layout follows the pipeline: no import cycles, no module imports from a higher stage, and
region membership has one implementation."""

import ast
import re
from pathlib import Path

import networkx as nx

PKG = Path(__file__).resolve().parents[1] / "chddp_opt"

# lower rank = lower layer; a module may import only from strictly lower ranks
RANK = {
    "threads": 0, "costs": 0, "paths": 0, "environment": 0, "files": 0,
    "compiled": 1,  # compiles on the thread that runs a pool of solves (threads.on_caller)
    "systems": 1,
    "kernels": 1.5,  # numba kernels, loaded from their extension module (its checksum: compiled)
    "models": 2,
    "ddp": 3, "objective": 3, "problem": 3,
    "evaluation": 4, "regions": 4, "seeds": 4,
    "result": 5, "polish": 5,
    "stage1": 6,
    "stage2": 7,
    "pipeline": 8,
    "baselines": 9,
    "plotting": 10,
    "bench": 11,
    "quality": 12, "compare": 12, "simulate": 12, "sweep": 12,
    "studies": 13,  # the paper reproduction runs its jobs through sweep and summarises with compare
    "cli": 14,
}


def _module_of(path: Path) -> str:
    rel = path.relative_to(PKG).with_suffix("")
    return rel.parts[0]  # packages (systems, baselines) count as one module


def _imports() -> nx.DiGraph:
    known = {_module_of(p) for p in PKG.rglob("*.py")}
    g = nx.DiGraph()
    for path in PKG.rglob("*.py"):
        mod = _module_of(path)
        if mod == "__init__":
            continue
        g.add_node(mod)
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            targets = []
            if isinstance(node, ast.ImportFrom):
                if node.level == 0 and node.module and node.module.startswith("chddp_opt"):
                    targets = [node.module.split(".")[1]] if "." in node.module else [a.name for a in node.names]
                elif node.level == 1 and path.parent == PKG:
                    targets = [node.module.split(".")[0]] if node.module else [a.name for a in node.names]
                elif node.level >= 1 and path.parent != PKG:  # inside a sub-package
                    if node.level == 1:
                        continue  # sibling inside the same package
                    targets = [node.module.split(".")[0]] if node.module else [a.name for a in node.names]
            for t in targets:
                if t in known and t != mod and t != "__init__":
                    g.add_edge(mod, t)
    return g


def test_every_module_has_a_layer():
    g = _imports()
    assert set(g.nodes) <= set(RANK), f"modules without a layer: {set(g.nodes) - set(RANK)}"


def test_no_import_cycles():
    g = _imports()
    assert nx.is_directed_acyclic_graph(g), list(nx.simple_cycles(g))[:5]


def test_no_module_imports_from_a_higher_stage():
    g = _imports()
    bad = [(a, b) for a, b in g.edges if RANK[b] >= RANK[a]]
    assert not bad, f"imports that go up or sideways: {bad}"


def test_region_membership_has_one_implementation():
    """The vectorised containment test (a per-region max over faces) lives only in regions.py,
    and only the region module defines membership functions."""
    hits, defs = [], []
    for path in PKG.rglob("*.py"):
        text = path.read_text()
        if "reduceat" in text:
            hits.append(path.name)
        defs += [(path.name, m) for m in re.findall(r"def (\w*membership\w*)", text)]
    assert hits == ["regions.py"]
    assert {f for f, _ in defs} == {"regions.py"}
