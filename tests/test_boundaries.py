"""What the source may not do, read from the source itself: the core library imports neither
dagster nor mlflow, and nothing unpickles (no ``pickle``, ``joblib``, ``dill`` or ``cloudpickle``
import, no ``torch.load``, no ``numpy.load`` with ``allow_pickle``)."""

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("gaussianfusion_core", "gaussianfusion_assets")
UNPICKLERS = {"pickle", "cPickle", "joblib", "dill", "cloudpickle", "shelve"}


def _modules(package: str) -> list[Path]:
    return sorted((REPO / package).rglob("*.py"))


def _imported(tree: ast.AST) -> set[str]:
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def _calls(tree: ast.AST) -> list[tuple[str, ast.Call]]:
    """(dotted name, call) of every call whose function is a name or an attribute chain."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            parts, func = [], node.func
            while isinstance(func, ast.Attribute):
                parts.append(func.attr)
                func = func.value
            if isinstance(func, ast.Name):
                found.append((".".join([func.id, *reversed(parts)]), node))
    return found


def test_the_core_library_imports_neither_dagster_nor_mlflow():
    offenders = {path.relative_to(REPO).as_posix(): _imported(ast.parse(path.read_text())) & {"dagster", "mlflow"}
                 for path in _modules("gaussianfusion_core")}
    assert {path: names for path, names in offenders.items() if names} == {}


@pytest.mark.parametrize("package", PACKAGES)
def test_nothing_unpickles(package):
    offenders = []
    for path in _modules(package):
        tree = ast.parse(path.read_text())
        offenders += [f"{path.name}: import {name}" for name in _imported(tree) & UNPICKLERS]
        for name, call in _calls(tree):
            if name.endswith("torch.load"):
                offenders.append(f"{path.name}:{call.lineno}: {name}")
            if name.split(".")[-1] in ("load", "loadtxt") and name.startswith(("np.", "numpy.")) and any(
                    keyword.arg == "allow_pickle" for keyword in call.keywords):
                offenders.append(f"{path.name}:{call.lineno}: {name}(allow_pickle=…)")
    assert offenders == []


def test_the_checks_see_what_they_look_for():
    """The same checks flag a module that does each forbidden thing."""
    tree = ast.parse("import pickle\nimport torch\nfrom dagster import asset\nimport numpy as np\n"
                     "torch.load('w.pt')\nnp.load('a.npy', allow_pickle=True)\n")
    assert {"pickle", "dagster"} <= _imported(tree)
    assert {"torch.load", "np.load"} <= {name for name, _ in _calls(tree)}
