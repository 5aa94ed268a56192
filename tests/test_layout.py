"""The package's layout as a contract: the core library never imports the applications,
the estimators stand apart from the controllers and the data pipeline, and nothing in
the repository points at a file outside it (docs/design.md section 2)."""

import ast
import os
import subprocess

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PKG = os.path.join(ROOT, "jax4wis")


def _module_name(path):
    rel = os.path.relpath(path, ROOT)[:-3].replace(os.sep, ".")
    return rel[:-len(".__init__")] if rel.endswith(".__init__") else rel


def _modules():
    for d, _, files in os.walk(PKG):
        for f in files:
            if f.endswith(".py"):
                yield _module_name(os.path.join(d, f)), os.path.join(d, f)


def imports_of(path, name):
    """Every jax4wis module ``path`` imports, at any depth (function-level imports
    included), as full dotted names; ``from jax4wis import x`` counts as jax4wis.x."""
    tree = ast.parse(open(path).read())
    package = name if path.endswith("__init__.py") else name.rpartition(".")[0]
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("jax4wis")}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = package.split(".")
                base = ".".join(parts[:len(parts) - node.level + 1] + ([base] if base else []))
            if not base.startswith("jax4wis"):
                continue
            for a in node.names:
                full = f"{base}.{a.name}"
                out.add(full if _is_module(full) else base)
    return out


def _is_module(dotted):
    p = os.path.join(ROOT, *dotted.split("."))
    return os.path.isfile(p + ".py") or os.path.isfile(os.path.join(p, "__init__.py"))


GRAPH = {name: imports_of(path, name) for name, path in _modules()}


def test_the_graph_sees_every_kind_of_import():
    """The walker itself: a module-level, a function-level and a relative import."""
    assert "jax4wis.apps.plots" in GRAPH["jax4wis.apps.reproduce"]       # function level
    assert "jax4wis.bayesopt.gp" in GRAPH["jax4wis.bayesopt.optimizer"]  # from-import
    assert "jax4wis.params" in GRAPH["jax4wis.vehicle"]


def test_core_never_imports_apps():
    bad = {m: sorted(i for i in imps if i.startswith("jax4wis.apps"))
           for m, imps in GRAPH.items() if not m.startswith("jax4wis.apps")}
    bad = {m: v for m, v in bad.items() if v}
    assert not bad, f"core modules importing jax4wis.apps: {bad}"


@pytest.mark.parametrize("module, allowed", [
    # an estimator reads the car's model, the parameters and the sensors; never a
    # controller or the data pipeline
    # (the EKF's Magic-Formula peer reads the tire model too)
    ("jax4wis.ekf", {"jax4wis.models", "jax4wis.params", "jax4wis.sensors", "jax4wis.tire"}),
    ("jax4wis.lstm", {"jax4wis.rundir", "jax4wis.params", "jax4wis.sensors"}),
    ("jax4wis.models", {"jax4wis.params"}),
])
def test_estimators_and_models_stand_apart(module, allowed):
    assert GRAPH[module] <= allowed, GRAPH[module] - allowed


def test_no_reference_outside_the_repository():
    """No tracked text file names a design note, style guide or paper file that lives
    outside the repository."""
    files = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True,
                           check=True).stdout.split()
    # spelt in pieces, so this file does not itself hold the references it looks for
    needles = ("../" + "shared", "DESIGN" + ".md", "STYLE" + ".md", "LAYOUT" + "-SKETCH")
    hits = []
    for f in files:
        if not f.endswith((".py", ".md", ".toml", ".txt",
                                                         ".cfg", ".json", ".sh")):
            continue
        text = open(os.path.join(ROOT, f), errors="replace").read()
        hits += [f"{f}: {n}" for n in needles if n in text]
    assert not hits, hits
