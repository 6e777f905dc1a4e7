"""Every public class, function, method and property of the edges, the app and the CLI has a docstring.

The architecture issue's rule, checked on the source (``ast``, nothing imported). Public: a name not
starting with ``_``. Checked: module-level classes and functions, and the methods and properties of
public classes (nested public classes too); dunder methods, property setters/deleters (the getter
carries the docstring) and ``@overload`` stubs are not.
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCOPE = ("rmtc_hil/edge", "rmtc_hil/app", "rmtc_hil/cli.py")

#: files (or a directory: everything below it) left out for now. They are being edited elsewhere, in
#: parallel; remove each entry from this set once that work is done (and its docstrings are in).
EXCLUDED: set[str] = set()


def _excluded(rel: str) -> bool:
    return any(rel == e or rel.startswith(e + "/") for e in EXCLUDED)


def _files() -> Iterator[tuple[str, Path]]:
    for entry in SCOPE:
        p = ROOT / entry
        for f in sorted(p.rglob("*.py")) if p.is_dir() else [p]:
            rel = f.relative_to(ROOT).as_posix()
            if not _excluded(rel):
                yield rel, f


def _skipped_decorator(node: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    for d in node.decorator_list:
        if isinstance(d, ast.Attribute) and d.attr in ("setter", "deleter", "overload"):
            return True
        if isinstance(d, ast.Name) and d.id == "overload":
            return True
    return False


def _missing(source: str, where: str = "<source>") -> list[str]:
    """``where:line: qualified.name`` of every public definition in ``source`` without a docstring."""
    out: list[str] = []

    def walk(body: list[ast.stmt], prefix: str) -> None:
        for node in body:
            if not isinstance(node, ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
                continue
            if node.name.startswith("_"):  # private, and dunders
                continue
            if not isinstance(node, ast.ClassDef) and _skipped_decorator(node):
                continue
            if ast.get_docstring(node) is None:
                out.append(f"{where}:{node.lineno}: {prefix}{node.name}")
            if isinstance(node, ast.ClassDef):
                walk(node.body, f"{prefix}{node.name}.")

    walk(ast.parse(source).body, "")
    return out


def test_scope_is_not_empty() -> None:
    files = [rel for rel, _ in _files()]
    assert "rmtc_hil/cli.py" in files
    assert any(r.startswith("rmtc_hil/edge/") for r in files)
    assert any(r.startswith("rmtc_hil/app/") for r in files)
    # every file of the edges and the app is scanned: nothing is excluded any more
    assert not EXCLUDED
    every = sorted(p.relative_to(ROOT).as_posix() for top in ("rmtc_hil/edge", "rmtc_hil/app")
                   for p in (ROOT / top).rglob("*.py"))
    assert every and all(rel in files for rel in every)


def test_the_scan_finds_what_it_must() -> None:
    src = '''
def public(): pass
def _private(): pass
class Open:
    def method(self): pass
    def __init__(self): pass
    def _helper(self): pass
    @property
    def prop(self):
        """Documented."""
    @prop.setter
    def prop(self, v): pass
    class Inner:
        """Documented."""
        def deep(self): pass
class _Hidden:
    def method(self): pass
'''
    got = [m.split(": ", 1)[1] for m in _missing(src)]
    assert got == ["public", "Open", "Open.method", "Open.Inner.deep"]


def test_every_public_definition_has_a_docstring() -> None:
    missing: list[str] = []
    for rel, path in _files():
        missing += _missing(path.read_text(encoding="utf-8"), rel)
    assert not missing, f"{len(missing)} public definitions without a docstring:\n" + "\n".join(missing)
