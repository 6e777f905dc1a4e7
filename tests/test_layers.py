"""Layers that hold and one source for each wire fact, checked on the source (``ast``, nothing imported).

1. Nothing under ``rmtc_hil/core`` imports ``rmtc_hil.config``, ``rmtc_hil.edge`` or ``rmtc_hil.app``, or
   does file I/O: the core is pure functions and parameter types that the outer layers call.
2. CANopen object indices (0x1000..0x6FFF written in hex) appear as literals only in
   ``rmtc_hil/core/protocol``: the drive, the emulator and everything else name them through
   :class:`rmtc_hil.core.protocol.cia402.Obj` and the ``OD_*`` entries. At most ``MAX_INDEX_LITERALS``
   may remain outside (prose in docstrings and comments is not code and is not counted).
"""

from __future__ import annotations

import ast
from collections.abc import Iterator
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "rmtc_hil"
CORE = PACKAGE / "core"
PROTOCOL = CORE / "protocol"
OUTER_LAYERS = ("rmtc_hil.config", "rmtc_hil.edge", "rmtc_hil.app")

#: exceptions to the rule, each to be justified here (none: the scaling tables' loading moved to
#: config/scaling.py). Nothing under core/ may import an outer layer or touch files.
KNOWN_EXCEPTIONS: dict[str, set[str]] = {}

#: modules whose import means file or process I/O in the core
IO_MODULES = ("io", "pathlib", "shutil", "tempfile", "yaml", "pickle", "glob", "subprocess", "socket")
#: calls that read or write files, on any receiver: open(...), path.open(...), Path's file methods
IO_CALLS = {"open", "read_text", "write_text", "read_bytes", "write_bytes", "mkdir", "makedirs", "unlink", "remove",
            "rmdir", "iterdir", "rglob", "touch", "tofile"}
#: ... and module functions that do: numpy's and json's file functions, os's file calls
MODULE_IO_CALLS = {
    "np": {"load", "save", "savez", "savez_compressed", "savetxt", "loadtxt", "genfromtxt", "fromfile", "memmap"},
    "json": {"load", "dump"},
    "os": {"open", "fdopen", "listdir", "scandir", "stat", "walk", "rename", "replace"},
}
MODULE_IO_CALLS["numpy"] = MODULE_IO_CALLS["np"]

MAX_INDEX_LITERALS = 2
INDEX_RANGE = range(0x1000, 0x7000)


def _modules(root: Path) -> Iterator[tuple[str, ast.Module, str]]:
    for path in sorted(root.rglob("*.py")):
        text = path.read_text(encoding="utf-8")
        yield path.relative_to(PACKAGE).as_posix(), ast.parse(text, filename=str(path)), text


def _imported(tree: ast.Module, rel: str) -> Iterator[tuple[int, str]]:
    """(line, absolute module name) of every import, relative ones resolved against ``rel``."""
    package = ["rmtc_hil", *rel.split("/")[:-1]]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield node.lineno, alias.name
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = ".".join(package[: len(package) - node.level + 1])
                module = f"{base}.{node.module}" if node.module else base
            else:
                module = node.module or ""
            yield node.lineno, module
            for alias in node.names:  # ``from rmtc_hil import config``
                yield node.lineno, f"{module}.{alias.name}"


def _is_outer(module: str) -> bool:
    return any(module == layer or module.startswith(layer + ".") for layer in OUTER_LAYERS)


def _is_io_module(module: str) -> bool:
    return any(module == m or module.startswith(m + ".") for m in IO_MODULES)


def _is_io_call(func: ast.expr) -> bool:
    if isinstance(func, ast.Name):
        return func.id in IO_CALLS
    if not isinstance(func, ast.Attribute):
        return False
    if isinstance(func.value, ast.Name) and func.value.id in MODULE_IO_CALLS:
        return func.attr in MODULE_IO_CALLS[func.value.id] or func.attr in IO_CALLS
    return func.attr in IO_CALLS


def test_core_imports_no_outer_layer_and_does_no_file_io() -> None:
    found: list[str] = []
    seen_exceptions: dict[str, set[str]] = {}
    for rel, tree, _text in _modules(CORE):
        allowed = KNOWN_EXCEPTIONS.get(rel, set())
        for line, module in _imported(tree, rel):
            if not (_is_outer(module) or _is_io_module(module)):
                continue
            hit = next((a for a in allowed if module == a or module.startswith(a + ".")), None)
            if hit is not None:
                seen_exceptions.setdefault(rel, set()).add(hit)
                continue
            found.append(f"rmtc_hil/{rel}:{line}: imports {module}")
        for node in ast.walk(tree):
            if not isinstance(node, ast.Call):
                continue
            if _is_io_call(node.func):
                found.append(f"rmtc_hil/{rel}:{node.lineno}: calls {ast.unparse(node.func)}(...) (file I/O)")
    assert not found, "the core must not import config/edge/app or do file I/O:\n" + "\n".join(found)
    # an exception that no longer happens must be removed from KNOWN_EXCEPTIONS (so the bar only rises)
    stale = {rel: names - seen_exceptions.get(rel, set()) for rel, names in KNOWN_EXCEPTIONS.items()}
    assert not any(stale.values()), f"drop these from KNOWN_EXCEPTIONS, they are gone: {stale}"


def test_the_layer_scan_sees_relative_and_package_imports() -> None:
    tree = ast.parse("from ...config import loader\nfrom rmtc_hil import edge\nimport rmtc_hil.app.compose\n"
                     "from . import params\nfrom ..plant import Nominal\n")
    names = {m for _line, m in _imported(tree, "core/protocol/x.py")}
    assert {"rmtc_hil.config", "rmtc_hil.edge", "rmtc_hil.app.compose", "rmtc_hil.core.protocol.params",
            "rmtc_hil.core.plant"} <= names
    assert _is_outer("rmtc_hil.config.loader") and not _is_outer("rmtc_hil.configx")


def test_the_io_scan_sees_file_calls_not_methods_of_the_same_name() -> None:
    calls = [n.func for n in ast.walk(ast.parse(
        "open(p)\np.open()\np.read_text()\nnp.save(f, x)\njson.load(fh)\nos.open(p, 0)\n"
        "h.load(x0)\nnp.zeros(3)\njson.loads(s)\ns.replace('a', 'b')\n")) if isinstance(n, ast.Call)]
    assert [_is_io_call(f) for f in calls] == [True] * 6 + [False] * 4


def _hex_index_literals(tree: ast.Module, text: str) -> Iterator[tuple[int, str]]:
    """(line, source) of every int literal written in hex whose value is a CANopen object index."""
    lines = text.splitlines()
    for node in ast.walk(tree):
        if not (isinstance(node, ast.Constant) and type(node.value) is int and node.value in INDEX_RANGE):
            continue
        src = lines[node.lineno - 1][node.col_offset : node.end_col_offset]
        if src[:2].lower() == "0x":
            yield node.lineno, src


def test_object_indices_are_named_in_core_protocol_only() -> None:
    found = [
        f"rmtc_hil/{rel}:{line}: {src}"
        for rel, tree, text in _modules(PACKAGE)
        if not rel.startswith("core/protocol/")
        for line, src in _hex_index_literals(tree, text)
    ]
    assert len(found) <= MAX_INDEX_LITERALS, (
        f"{len(found)} object-index literals outside core/protocol (at most {MAX_INDEX_LITERALS}); name them "
        "through rmtc_hil.core.protocol.cia402 (Obj, OD_*):\n" + "\n".join(found)
    )


def test_the_index_scan_counts_code_not_prose() -> None:
    text = '"""0x6041 in a docstring"""\nx = 0x6041  # 0x6040 in a comment\ny = 24641\nz = {0x1A00: 1}\nw = 0x7FF\n'
    assert [src for _line, src in _hex_index_literals(ast.parse(text), text)] == ["0x6041", "0x1A00"]
