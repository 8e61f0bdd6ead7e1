"""Module seams: nothing crosses a module boundary through a private name.

Whatever one module uses from another is public (no leading underscore) and
documented; a private name is the module's own business and may change without
notice. This test walks the source of the three packages and fails on

* ``from M import _name`` where M is another module of the project, and
* ``M._name`` where ``M`` is a name bound by ``import``/``from ... import``
  to another module of the project (e.g. ``model._advance_row``).

Dunder names (``__version__``, ``__all__``) are public by convention. The same
walk also checks the layering the design card fixes: followset imports neither
gymnasium nor pymunk nor trailer_env.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("followset", "trailer_env", "training")


def _modules():
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            yield path, ".".join(path.relative_to(ROOT).with_suffix("").parts)


def _resolve(module: str, path: Path, node: ast.ImportFrom) -> str:
    """Absolute module name of a ``from ... import`` (relative imports resolved)."""
    if node.level == 0:
        return node.module or ""
    parts = module.split(".")
    base = parts[:-1] if path.name != "__init__.py" else parts
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _is_private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def _ours(name: str) -> bool:
    return name.split(".")[0] in PACKAGES


def private_crossings() -> list[str]:
    found = []
    for path, module in _modules():
        tree = ast.parse(path.read_text(encoding="utf-8"))
        aliases: dict[str, str] = {}   # local name -> module it is bound to
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                for a in node.names:
                    if _ours(a.name):
                        aliases[a.asname or a.name.split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
            elif isinstance(node, ast.ImportFrom):
                src = _resolve(module, path, node)
                if not _ours(src):
                    continue
                for a in node.names:
                    if src != module and _is_private(a.name):
                        found.append(f"{path.relative_to(ROOT)}:{node.lineno}: from {src} import {a.name}")
                    # `from pkg import mod` binds a module
                    aliases[a.asname or a.name] = f"{src}.{a.name}"
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name)
                    and node.value.id in aliases and _is_private(node.attr)):
                target = aliases[node.value.id]
                if target != module:
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno}: {node.value.id}.{node.attr} "
                                 f"({target})")
    return found


def test_no_private_names_cross_module_boundaries():
    found = private_crossings()
    assert not found, "private names used across modules:\n" + "\n".join(found)


@pytest.mark.parametrize("forbidden", ["gymnasium", "pymunk", "trailer_env", "training", "torch",
                                       "stable_baselines3"])
def test_followset_does_not_import_the_env_layer(forbidden):
    bad = []
    for path, module in _modules():
        if not module.startswith("followset"):
            continue
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [_resolve(module, path, node)] if isinstance(node, ast.ImportFrom) else [])
            bad += [f"{path.relative_to(ROOT)}:{node.lineno}" for n in names if n.split(".")[0] == forbidden]
    assert not bad, f"followset imports {forbidden}: {bad}"


def test_the_checker_sees_a_private_crossing(tmp_path, monkeypatch):
    """The walk itself works: a planted private import in a fake package is reported."""
    pkg = tmp_path / "followset"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def _hidden():\n    return 1\n")
    (pkg / "b.py").write_text("from .a import _hidden\nfrom . import a\nx = a._hidden()\n")
    monkeypatch.setattr(__import__(__name__), "ROOT", tmp_path)
    monkeypatch.setattr(__import__(__name__), "PACKAGES", ("followset",))
    found = private_crossings()
    assert any("from followset.a import _hidden" in f for f in found), found
    assert any("a._hidden" in f and "b.py:3" in f for f in found), found


def test_sources_compile_without_warnings():
    """No invalid escape sequence (a DeprecationWarning in 3.11, a SyntaxWarning in 3.12, an error later) or other
    compile-time warning in the packages, the tests and the benchmarks: e.g. ``\\|`` in a docstring's table must
    sit in a raw string. (trailer_env/shield.py had one.)"""
    import warnings
    paths = [p for d in (*PACKAGES, "tests", "benchmarks") for p in sorted((ROOT / d).rglob("*.py"))]
    assert len(paths) > 100
    found = []
    for path in paths:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            compile(path.read_text(encoding="utf-8"), str(path), "exec")
        found += [f"{path.relative_to(ROOT)}:{w.lineno}: {w.message}" for w in caught]
    assert not found, "\n".join(found)
    with warnings.catch_warnings(record=True) as caught:        # the check sees one
        warnings.simplefilter("always")
        compile('"""a \\| b"""', "x.py", "exec")
    assert caught
