"""The shape of the house, checked: what is shipped, what imports what, and how long things are.

Read with docs/extending.md: ``core/`` is pure (numpy, scipy, the compiled kernels) and
imports nothing outside itself; no module reaches for another module's private (``_name``)
names; every package is in pyproject.toml's package list (else a non-editable install would
leave it out); and functions stay short and narrow (issue 26: at most 80 lines of code after
the docstring and 8 parameters), with the exceptions listed here each saying why, and a ceiling
that only falls.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "flowmotion"

MAX_LINES = 80
MAX_PARAMETERS = 8


def _modules():
    return sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)


def _dotted(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _absolute(module: str, path: Path, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    package = _dotted(path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    base = package[: len(package) - node.level + 1]
    return ".".join(base + ([node.module] if node.module else []))


def test_every_package_is_shipped():
    """A folder with an ``__init__.py`` under flowmotion/ missing from pyproject.toml's
    ``packages`` installs from a wheel without its code (the editable install hides it)."""
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    packages = {_dotted(p) for p in PACKAGE.rglob("__init__.py") if "__pycache__" not in p.parts}
    assert packages - listed == set()


def test_core_imports_nothing_outside_itself():
    outside = []
    for path in _modules():
        name = _dotted(path)
        if not name.startswith("flowmotion.core"):
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                target = _absolute(name, path, node)
                if target.startswith("flowmotion") and not target.startswith("flowmotion.core"):
                    outside.append(f"{name}: {target}")
            elif isinstance(node, ast.Import):
                outside += [f"{name}: {a.name}" for a in node.names if a.name.startswith("flowmotion")
                            and not a.name.startswith("flowmotion.core")]
    assert outside == []


def test_no_module_imports_another_modules_private_names():
    leaks = []
    for path in _modules():
        name = _dotted(path)
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and _absolute(name, path, node).startswith("flowmotion"):
                leaks += [f"{name}: {_absolute(name, path, node)}.{a.name}" for a in node.names
                          if a.name.startswith("_") and not a.name.startswith("__")]
    assert leaks == []


def _functions():
    """(dotted name, lines of code after the docstring, parameters) of every function and method."""
    def walk(node, prefix):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.ClassDef):
                yield from walk(child, f"{prefix}.{child.name}")
            elif isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                yield f"{prefix}.{child.name}", child
                yield from walk(child, f"{prefix}.{child.name}")

    for path in _modules():
        for name, node in walk(ast.parse(path.read_text()), _dotted(path)):
            args = node.args
            n_params = len(args.posonlyargs) + len(args.args) + len(args.kwonlyargs) \
                + bool(args.vararg) + bool(args.kwarg)
            if args.args and args.args[0].arg in ("self", "cls"):
                n_params -= 1
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant) \
                    and isinstance(body[0].value.value, str) and len(body) > 1:
                body = body[1:]  # the docstring does not count: scikit-image's are long on purpose
            yield name, node.end_lineno - body[0].lineno + 1, n_params


# Functions above the limits, with why. The ceiling only falls: a new long function fails, a
# shortened one must leave this list (the test says so).
LONG_FUNCTIONS: dict[str, str] = {
    "flowmotion.synth._scene_definition": "a table of the scenes' definitions, one branch per scene",
}
WIDE_FUNCTIONS: dict[str, str] = {}


# The compiled kernels (flowmotion.core.kernels, numba @njit) are exempt: they take flat arrays
# (numba compiles scalars and arrays, not the dataclasses around them) and fuse their loops on
# purpose (one pass over the data instead of many numpy calls: the hot path of issue 22).
COMPILED = "flowmotion.core.kernels."


def test_functions_are_short_and_narrow():
    functions = [f for f in _functions() if not f[0].startswith(COMPILED)]
    long = {name for name, lines, _ in functions if lines > MAX_LINES}
    wide = {name for name, _, params in functions if params > MAX_PARAMETERS}
    assert sorted(long - set(LONG_FUNCTIONS)) == [], f"over {MAX_LINES} lines"
    assert sorted(wide - set(WIDE_FUNCTIONS)) == [], f"over {MAX_PARAMETERS} parameters"
    assert sorted(set(LONG_FUNCTIONS) - long) == [], "no longer long: remove from LONG_FUNCTIONS"
    assert sorted(set(WIDE_FUNCTIONS) - wide) == [], "no longer wide: remove from WIDE_FUNCTIONS"


# The public names of flowmotion.core.egomotion before it became a package (its __all__ then),
# and one added since (omega_sigma_px): the split must not drop one.
ESTIMATOR_NAMES = ("Egomotion", "EstimatorConfig", "PlaneGeometry", "Status", "STATUSES", "OMEGA_STATUSES",
                   "DEFAULT_FOCAL_PX", "egomotion_failure", "egomotion_linear", "egomotion_vehicle",
                   "estimate_egomotion", "from_scene_motion", "orient_by_depth", "DEFAULT_CONFIG", "omega_sigma_px")


def test_the_estimator_package_keeps_its_public_names():
    import flowmotion.core.egomotion as egomotion

    assert set(ESTIMATOR_NAMES) <= set(egomotion.__all__)
    assert all(hasattr(egomotion, n) for n in egomotion.__all__)


def test_no_module_reaches_into_another_modules_private_names():
    """``module._name`` on a flowmotion module imported as a name (``from . import kernels``,
    ``import flowmotion.x as y``): the import test above sees only ``from x import _y``."""
    leaks = []
    for path in _modules():
        name = _dotted(path)
        tree = ast.parse(path.read_text())
        modules = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and _absolute(name, path, node).startswith("flowmotion"):
                base = _absolute(name, path, node)
                modules |= {a.asname or a.name for a in node.names
                            if _is_module(f"{base}.{a.name}")}
            elif isinstance(node, ast.Import):
                modules |= {a.asname for a in node.names if a.name.startswith("flowmotion") and a.asname}
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in modules \
                    and node.attr.startswith("_") and not node.attr.startswith("__"):
                leaks.append(f"{name}: {node.value.id}.{node.attr}")
    assert leaks == []


def _is_module(dotted: str) -> bool:
    relative = Path(*dotted.split("."))
    return (ROOT / relative).with_suffix(".py").is_file() or (ROOT / relative / "__init__.py").is_file()


def test_the_status_table_in_docs_is_current():
    from flowmotion.core.status_policy import TABLE_BEGIN, TABLE_END, status_table

    text = (ROOT / "docs" / "status.md").read_text()
    assert TABLE_BEGIN in text and TABLE_END in text, "docs/status.md has no generated table"
    current = text.split(TABLE_BEGIN + "\n", 1)[1].split(TABLE_END, 1)[0]
    assert current == status_table() + "\n", "docs/status.md is stale: python -m flowmotion.core.status_policy"
