"""Generic YAML -> frozen dataclass validation.

Every config section is a frozen dataclass with type hints. :func:`build` walks the YAML
mapping, rejects unknown keys, checks every value against its annotation (numbers, bools,
strings, enums, optional values, tuples, nested dataclasses) and against bounds given in the
field's metadata, and raises :class:`~rmtc_hil.errors.ConfigError` naming the file, the dotted
key, the value and what was expected.

Bounds are declared with :func:`field_` (``ge``, ``gt``, ``le``, ``lt``; defined in
:mod:`rmtc_hil.core.params` so that core parameter types can declare theirs, re-exported here). A dataclass may define
``_validate(self) -> None`` (or ``__post_init__``) raising ``ValueError("key: message")`` for
cross-field checks; the key is reported relative to the section. Core parameter dataclasses use
``__post_init__`` so they validate themselves wherever they are built, and configs nest them.
"""

from __future__ import annotations

import dataclasses
import enum
import math
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TypeVar, get_args, get_origin, get_type_hints

import yaml

from rmtc_hil.core.params import field_ as field_  # re-exported: every config section declares its bounds with it
from rmtc_hil.errors import ConfigError, short_repr

T = TypeVar("T")

#: every number in a config, whatever its field: a bound that refuses 1e308 and 400-digit integers
MAX_MAGNITUDE = 1e12
MAX_INT = 2**53
MAX_STRING = 4096  #: characters in any string value (a path at most PATH_MAX)

_MISSING = dataclasses.MISSING


def _describe(tp: Any) -> str:
    origin = get_origin(tp)
    if tp is float:
        return "a number"
    if tp is int:
        return "an integer"
    if tp is bool:
        return "true or false"
    if tp is str:
        return "a string"
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        return "one of " + ", ".join(repr(m.value) for m in tp)
    if dataclasses.is_dataclass(tp) or origin is dict:
        return "a mapping"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(a) if a is not type(None) else "null" for a in get_args(tp))
    if origin is tuple:
        return "a list"
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    return str(tp)


def _check_bounds(value: Any, meta: Mapping[str, Any], key: str, file: str | None) -> None:
    if not isinstance(value, int | float) or isinstance(value, bool):
        return
    for name, op, word in (
        ("ge", lambda v, b: v >= b, ">="),
        ("gt", lambda v, b: v > b, ">"),
        ("le", lambda v, b: v <= b, "<="),
        ("lt", lambda v, b: v < b, "<"),
    ):
        bound = meta.get(name)
        if bound is not None and not op(value, bound):
            raise ConfigError(f"got {_short(value)}, expected a value {word} {bound}", file=file, key=key)


def _convert(tp: Any, value: Any, key: str, file: str | None) -> Any:
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        if len(options) == 1:  # Optional[X]: X's own error names the inner key precisely
            return _convert(options[0], value, key, file)
        nested = [a for a in options if dataclasses.is_dataclass(a)]
        if isinstance(value, Mapping) and len(nested) == 1:
            return _convert(nested[0], value, key, file)
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(arg, value, key, file)
            except ConfigError as exc:
                errors.append(exc)
        raise ConfigError(f"got {_short(value)}, expected {_describe(tp)}", file=file, key=key)
    if origin is typing.Literal:
        if value in get_args(tp):
            return value
        raise ConfigError(f"got {_short(value)}, expected {_describe(tp)}", file=file, key=key)
    if tp is Any:
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise ConfigError(f"got {_short(value)}, expected true or false", file=file, key=key)
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            if abs(value) > MAX_INT:
                raise ConfigError(f"got {_short(value)}, expected an integer of magnitude at most 2**53",
                                  file=file, key=key)
            return value
        raise ConfigError(f"got {_short(value)}, expected an integer", file=file, key=key)
    if tp is float:
        if isinstance(value, int | float) and not isinstance(value, bool):
            try:
                fv = float(value)
            except OverflowError:
                fv = math.inf
            if not math.isfinite(fv):
                raise ConfigError(f"got {_short(value)}, expected a finite number", file=file, key=key)
            if abs(fv) > MAX_MAGNITUDE:
                raise ConfigError(f"got {_short(value)}, expected a number of magnitude at most {MAX_MAGNITUDE:g} "
                                  "(no quantity of a rig is larger, in SI units)", file=file, key=key)
            return fv
        raise ConfigError(f"got {_short(value)}, expected a number", file=file, key=key)
    if tp is str:
        if isinstance(value, str):
            if len(value) > MAX_STRING:
                raise ConfigError(f"got a string of {len(value)} characters, expected at most {MAX_STRING}",
                                  file=file, key=key)
            return value
        raise ConfigError(f"got {_short(value)}, expected a string", file=file, key=key)
    if isinstance(tp, type) and issubclass(tp, enum.Enum):
        for member in tp:
            if value == member.value or (isinstance(value, str) and value == member.name.lower()):
                return member
            # a version written unquoted (odrive_firmware: 0.5) reaches us as a YAML number
            if isinstance(member.value, str) and isinstance(value, int | float) and not isinstance(value, bool) \
                    and str(value) == member.value:
                return member
        raise ConfigError(f"got {_short(value)}, expected {_describe(tp)}", file=file, key=key)
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list | tuple):
            raise ConfigError(f"got {_short(value)}, expected a list", file=file, key=key)
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{key}[{i}]", file) for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"got {len(value)} items, expected {len(args)}", file=file, key=key)
        return tuple(_convert(a, v, f"{key}[{i}]", file) for i, (a, v) in enumerate(zip(args, value, strict=True)))
    if origin is dict:
        kt, vt = get_args(tp)
        if not isinstance(value, Mapping):
            raise ConfigError(f"got {_short(value)}, expected a mapping", file=file, key=key)
        return {
            _convert(kt, k, f"{key}.{k}", file): _convert(vt, v, f"{key}.{k}", file) for k, v in value.items()
        }
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return build(tp, value, file=file, prefix=key)
    raise ConfigError(f"unsupported type {tp!r} (a bug in the schema)", file=file, key=key)


def build(cls: type[T], data: Any, *, file: str | None = None, prefix: str = "") -> T:
    """Validate ``data`` (a mapping from YAML) into the frozen dataclass ``cls``."""
    if data is None:
        data = {}
    if not isinstance(data, Mapping):
        raise ConfigError(f"got {_short(data)}, expected a mapping", file=file, key=prefix or None)
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = [k for k in data if k not in fields]
    if unknown:
        k = unknown[0]
        allowed = ", ".join(sorted(fields))
        raise ConfigError(
            f"unknown key {_short(k)}; allowed here: {allowed}", file=file, key=f"{prefix}.{k}" if prefix else str(k)
        )
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        key = f"{prefix}.{name}" if prefix else name
        if name in data:
            value = _convert(hints[name], data[name], key, file)
            _check_bounds(value, f.metadata, key, file)
            kwargs[name] = value
        elif f.default is _MISSING and f.default_factory is _MISSING:
            raise ConfigError(f"missing required key, expected {_describe(hints[name])}", file=file, key=key)
    try:
        obj = cls(**kwargs)
        validate = getattr(obj, "_validate", None)
        if validate is not None:
            validate()
    except (TypeError, ValueError) as exc:
        raise _keyed_error(str(exc), file, prefix) from None
    return obj


def _keyed_error(msg: str, file: str | None, prefix: str) -> ConfigError:
    """``ValueError("key: message")`` from a dataclass check -> ConfigError at ``prefix.key``."""
    if len(msg) > 400:  # a huge value in a dataclass's own message: cut, never repeat it whole
        msg = msg[:399] + "…"
    sub, sep, rest = msg.partition(": ")
    if sep and " " not in sub and sub.replace("_", "").replace(".", "").isalnum():
        return ConfigError(rest, file=file, key=f"{prefix}.{sub}" if prefix else sub)
    return ConfigError(msg, file=file, key=prefix or None)


def check_named_nodes(key: str, noun: str, items: Sequence[Any]) -> tuple[list[str], list[int]]:
    """For a ``_validate``: ValueError ``"<key>: ..."`` unless ``items`` (the axes of a drives section,
    the stages of an emulator: each with ``name`` and ``node_id``) has at least one ``noun`` and
    their names and node ids are unique; their names and node ids."""
    if not items:
        raise ValueError(f"{key}: at least one {noun} is required")
    names = [item.name for item in items]
    if len(set(names)) != len(names):
        raise ValueError(f"{key}: {noun} names must be unique, got {names}")
    ids = [item.node_id for item in items]
    if len(set(ids)) != len(ids):
        raise ValueError(f"{key}: node ids must be unique, got {ids}")
    return names, ids


#: limits on a config file: its size, its nesting, and how many nodes its aliases may expand to
MAX_CONFIG_BYTES = 1 << 20
MAX_DEPTH = 32
MAX_ALIAS_NODES = 10_000


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate keys, deep nesting and alias expansion past a small budget."""

    def __init__(self, stream: Any) -> None:
        super().__init__(stream)
        self._alias_nodes = 0

    def compose_node(self, parent: Any, index: Any) -> Any:
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            anchor = event.anchor
            node = self.anchors.get(anchor)
            if node is not None:
                self._alias_nodes += _count_nodes(node, MAX_ALIAS_NODES + 1)
                if self._alias_nodes > MAX_ALIAS_NODES:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"aliases expand to more than {MAX_ALIAS_NODES} nodes (refused)", event.start_mark)
        return super().compose_node(parent, index)

    def construct_mapping(self, node: Any, deep: bool = False) -> Any:
        seen: set[Any] = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=True)
            try:
                dup = key in seen
            except TypeError:
                continue  # an unhashable key: SafeLoader reports it
            if dup:
                raise yaml.constructor.ConstructorError(
                    None, None, f"duplicate key {_short(key)} (the last one would silently win)", key_node.start_mark)
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def _count_nodes(node: Any, cap: int) -> int:
    """Nodes under ``node`` (stops counting at ``cap``)."""
    n, stack = 0, [node]
    while stack and n < cap:
        x = stack.pop()
        n += 1
        if isinstance(x, yaml.SequenceNode):
            stack.extend(x.value)
        elif isinstance(x, yaml.MappingNode):
            for k, v in x.value:
                stack.extend((k, v))
    return n


def _depth_ok(node: Any) -> bool:
    stack = [(node, 1)]
    while stack:
        x, d = stack.pop()
        if d > MAX_DEPTH:
            return False
        if isinstance(x, yaml.SequenceNode):
            stack.extend((v, d + 1) for v in x.value)
        elif isinstance(x, yaml.MappingNode):
            stack.extend((v, d + 1) for _, v in x.value)
    return True


def _short(x: Any, n: int = 80) -> str:
    return short_repr(x, n, small_containers=True)  # a config is at most MAX_DEPTH deep


def read_yaml(path: str | Path) -> Any:
    """Read a YAML config: a regular file of at most MAX_CONFIG_BYTES, UTF-8, no duplicate keys, at
    most MAX_DEPTH levels, aliases within MAX_ALIAS_NODES. Every failure is a ConfigError naming the
    file (a FIFO, /dev/zero or a 50 MB file is refused before it is read)."""
    import os
    import stat

    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise ConfigError("file not found", file=str(p)) from None
    except OSError as exc:
        raise ConfigError(f"cannot read: {exc.strerror}", file=str(p)) from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError("not a regular file (a config is a YAML file)", file=str(p))
        if st.st_size > MAX_CONFIG_BYTES:
            raise ConfigError(f"{st.st_size} bytes: larger than a config can be ({MAX_CONFIG_BYTES} bytes)",
                              file=str(p))
        with os.fdopen(fd, "rb", closefd=True) as fh:
            fd = -1
            raw = fh.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"cannot read: {exc.strerror}", file=str(p)) from None
    finally:
        if fd >= 0:
            os.close(fd)
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"larger than a config can be ({MAX_CONFIG_BYTES} bytes)", file=str(p))
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"not UTF-8 text (byte 0x{raw[exc.start]:02X} at offset {exc.start}); a config is a "
                          "YAML text file", file=str(p)) from None
    if "\x00" in text:
        raise ConfigError("contains NUL bytes: not a text file", file=str(p))
    try:
        loader = _StrictLoader(text)
        try:
            node = loader.get_single_node()
            if node is not None and not _depth_ok(node):
                raise ConfigError(f"nested deeper than {MAX_DEPTH} levels", file=str(p))
            return loader.construct_document(node) if node is not None else None
        finally:
            loader.dispose()
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
        raise ConfigError(f"invalid YAML: {where}{_short(problem, 300)}", file=str(p)) from None
    except RecursionError:
        raise ConfigError(f"nested deeper than {MAX_DEPTH} levels", file=str(p)) from None


def load(cls: type[T], path: str | Path) -> T:
    """Read ``path`` and validate it into ``cls``."""
    return build(cls, read_yaml(path), file=str(path))
