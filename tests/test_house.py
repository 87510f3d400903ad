"""The house rules, read from the source: module size, module docstrings, cross references, exports, layers.

Each test lists every offender at once, so one run shows all there is to fix.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import re
from pathlib import Path

import pytest

import facetorch

PACKAGE = Path(facetorch.__file__).parent
MODULES = sorted(PACKAGE.rglob("*.py"))
MAX_LINES = 600
MAX_DOCSTRING_LINES = 25
ROLE = re.compile(r":(?:func|class|meth|data|attr|mod|exc|obj):`~?(facetorch(?:\.\w+)+)`")
"""A Sphinx cross reference to a facetorch object, e.g. ``:func:`~facetorch.appearance.warp.to_reference```."""
RELATIVE = re.compile(r":(?:func|class|meth|data|attr|mod|exc|obj):`~?((?!facetorch\.)[A-Za-z_][\w.]*)`")
"""A cross reference written relative to where it stands, e.g. ``:meth:`fit``` in a class, ``:func:`match_seam```."""
THIRD_PARTY = ("torch", "kornia", "numpy", "scipy", "av")
LAYERS = {"core": 0, "errors": 0, "io": 1, "appearance": 2, "speech": 3, "animation": 4}
"""Rank of each layer (a top-level room); anything else is the product, on top (README: Architecture)."""
PRODUCT = 5


def _name(path: Path) -> str:
    """``facetorch/appearance/warp.py`` → ``facetorch.appearance.warp`` (a package → its own name)."""
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(encoding="utf-8"), filename=str(path))


def _docstrings(tree: ast.Module) -> list[str]:
    """The module's, every class's and function's docstring, and the string after an assignment
    (an attribute docstring)."""
    return [
        node.value.value
        for node in ast.walk(tree)
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str)
    ]


def _resolves(dotted: str) -> bool:
    """Whether ``a.b.c`` names a real object by its home: the longest importable module, then attributes
    (or class annotations, for instance attributes) that are not modules, the first one defined there
    if it says where it is defined (``facetorch.warp.x``, through a short name, and a re-export do not)."""
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        home = obj.__name__
        for i, attr in enumerate(parts[cut:]):
            annotated = any(attr in vars(c).get("__annotations__", {}) for c in getattr(obj, "__mro__", ()))
            if not hasattr(obj, attr):
                return annotated and i == len(parts) - cut - 1
            obj = getattr(obj, attr)
            if inspect.ismodule(obj) or (i == 0 and getattr(obj, "__module__", home) != home):
                return False
        return True
    return False


def _class_docstrings(tree: ast.Module) -> list[tuple[str, ast.ClassDef | None]]:
    """Every docstring of the module with the class it stands in (None outside a class)."""
    found: list[tuple[str, ast.ClassDef | None]] = []

    def visit(node: ast.AST, cls: ast.ClassDef | None) -> None:
        for child in ast.iter_child_nodes(node):
            if (
                isinstance(child, ast.Expr)
                and isinstance(child.value, ast.Constant)
                and isinstance(child.value.value, str)
            ):
                found.append((child.value.value, cls))
            visit(child, child if isinstance(child, ast.ClassDef) else cls)

    visit(tree, None)
    return found


def _instance_attributes(cls: ast.ClassDef) -> set[str]:
    """Names a class's methods assign as ``self.name = ...`` (attributes no class attribute shows)."""
    return {
        target.attr
        for node in ast.walk(cls)
        if isinstance(node, (ast.Assign, ast.AnnAssign))
        for target in (node.targets if isinstance(node, ast.Assign) else [node.target])
        if isinstance(target, ast.Attribute) and isinstance(target.value, ast.Name) and target.value.id == "self"
    }


def _resolves_relative(target: str, module: object, cls: ast.ClassDef | None) -> bool:
    """Whether a relative reference names an object as Sphinx would look for it: in the enclosing
    class (its attributes, annotations or ``self.x`` assignments), then in the module's namespace
    (imported names included), then, for ``torch.…`` and the like, in that library."""

    def lookup(obj: object, parts: list[str]) -> bool:
        for i, attr in enumerate(parts):
            if not hasattr(obj, attr):
                annotated = any(attr in vars(c).get("__annotations__", {}) for c in getattr(obj, "__mro__", ()))
                return annotated and i == len(parts) - 1
            obj = getattr(obj, attr)
        return True

    parts = target.split(".")
    if cls is not None and (
        lookup(getattr(module, cls.name), parts) or parts == [parts[0]] and parts[0] in _instance_attributes(cls)
    ):
        return True
    if lookup(module, parts):
        return True
    return parts[0] in THIRD_PARTY and lookup(importlib.import_module(parts[0]), parts[1:])


def _rank(module: str) -> int:
    parts = module.split(".")
    return LAYERS.get(parts[1], PRODUCT) if len(parts) > 1 else PRODUCT


def test_the_rules_see_the_whole_package():
    # guards the checks below against looking at nothing
    names = {_name(p) for p in MODULES}
    assert {"facetorch.cli", "facetorch.appearance.warp", "facetorch.speech.hmm", "facetorch.core.pca"} <= names
    assert _resolves("facetorch.appearance.warp.ReferenceFrame.from_shape")
    assert _resolves("facetorch.model.TalkingHead.train_c")  # an annotated buffer
    for wrong in ("facetorch.warp.to_reference", "facetorch.appearance.warp.no_such", "facetorch.model.estimate_lag"):
        assert not _resolves(wrong), wrong
    pca, region = importlib.import_module("facetorch.core.pca"), importlib.import_module("facetorch.animation.region")
    classes = {c.name: c for p in MODULES for c in ast.walk(_tree(p)) if isinstance(c, ast.ClassDef)}
    assert _resolves_relative("fit", pca, classes["PCA"]) and _resolves_relative("torch.nn.functional.pad", pca, None)
    assert _resolves_relative("paste_pixels", region, classes["LeafRegion"])  # assigned in __init__
    for wrong in ("no_such", "fit.no_such", "torch.no_such"):
        assert not _resolves_relative(wrong, pca, classes["PCA"]), wrong
    assert RELATIVE.findall(":meth:`fit` and :func:`~torch.where`, not :func:`facetorch.x`") == ["fit", "torch.where"]
    assert ROLE.findall("see :func:`~facetorch.a.b` and :class:`facetorch.c.D`, not ``facetorch.e``") == [
        "facetorch.a.b",
        "facetorch.c.D",
    ]


def test_no_module_is_over_600_lines():
    sizes = {_name(p): len(p.read_text(encoding="utf-8").splitlines()) for p in MODULES}
    over = {name: n for name, n in sizes.items() if n > MAX_LINES}
    assert not over, f"modules over {MAX_LINES} lines: {over}"


def test_no_module_docstring_is_over_25_lines():
    lengths = {_name(p): len((ast.get_docstring(_tree(p), clean=False) or "").splitlines()) for p in MODULES}
    over = {name: n for name, n in lengths.items() if n > MAX_DOCSTRING_LINES}
    assert not over, f"module docstrings over {MAX_DOCSTRING_LINES} lines: {over}"


def test_every_cross_reference_in_a_docstring_names_a_real_object():
    broken = sorted(
        {
            f"{_name(p)}: {target}"
            for p in MODULES
            for doc in _docstrings(_tree(p))
            for target in ROLE.findall(doc)
            if not _resolves(target)
        }
    )
    assert not broken, "cross references to nothing:\n" + "\n".join(broken)


def test_every_relative_cross_reference_names_a_real_object():
    broken = sorted(
        {
            f"{_name(p)}{f' ({cls.name})' if cls else ''}: {target}"
            for p in MODULES
            for doc, cls in _class_docstrings(_tree(p))
            for target in RELATIVE.findall(doc)
            if not _resolves_relative(target, importlib.import_module(_name(p)), cls)
        }
    )
    assert not broken, "relative cross references to nothing:\n" + "\n".join(broken)


def test_every_public_name_of_the_package_resolves():
    missing = [
        f"facetorch.{name} -> {where}"
        for table in (facetorch._SUBMODULES, facetorch._EXPORTS)
        for name, where in table.items()
        if not _resolves(f"facetorch.{where}" + ("" if table is facetorch._SUBMODULES else f".{name}"))
    ]
    missing += [f"facetorch.{name} (in __all__)" for name in facetorch.__all__ if not hasattr(facetorch, name)]
    unlisted = sorted((set(facetorch._SUBMODULES) | set(facetorch._EXPORTS)) - set(facetorch.__all__))
    assert not missing and not unlisted, f"unresolved: {missing}; not in facetorch.__all__: {unlisted}"


def test_every_module_exports_only_what_it_has():
    missing = []
    for path in MODULES:
        module = importlib.import_module(_name(path))
        missing += [f"{module.__name__}.{name}" for name in getattr(module, "__all__", ()) if not hasattr(module, name)]
    assert not missing, f"names in __all__ that the module lacks: {missing}"


@pytest.mark.parametrize("path", MODULES, ids=_name)
def test_imports_go_downward_only(path: Path):
    module = _name(path)
    package = module if path.name == "__init__.py" else module.rpartition(".")[0]
    upward = []
    for node in ast.walk(_tree(path)):
        if isinstance(node, ast.ImportFrom):
            base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
            targets = [".".join([*base, node.module] if node.module else base)]
            if not node.module:  # from . import a, b: the submodules
                targets = [f"{targets[0]}.{alias.name}" for alias in node.names]
        elif isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
        else:
            continue
        upward += [t for t in targets if t.startswith("facetorch.") and _rank(t) > _rank(module)]
    assert not upward, f"{module} (layer {_rank(module)}) imports from above: {upward}"
