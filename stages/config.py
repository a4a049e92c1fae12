"""Typed, validated views of ``params.yaml``.

Every stage module declares the section it reads as a frozen dataclass whose fields carry
their constraints in ``field(metadata=...)``; :func:`build` turns a plain mapping (from
params.yaml, a papermill parameter, or ``dvc exp run -S``) into that dataclass and fails at
once, naming ``section.key`` and the offending value, on an unknown key, a wrong type or an
out-of-range value.

Metadata keys understood by :func:`build`:

* ``min`` / ``max``: inclusive numeric bounds.
* ``gt``: strict lower bound (for "positive" values).
* ``choices``: a tuple of allowed values.
* ``help``: one line shown in error messages and in :func:`describe`.

A float field accepts ``1e-3`` although PyYAML (YAML 1.1) reads it as the string "1e-3":
YAML 1.2 readers such as DVC's ``-S`` read it as a number, and so does :func:`build`.

Example::

    @dataclass(frozen=True)
    class EvalConfig:
        cap_m: float = field(default=40.0, metadata={"gt": 0, "help": "max GT depth, metres"})

    cfg = build(EvalConfig, {"cap_m": 60}, "evaluate")   # ints are accepted for floats
"""
from __future__ import annotations

import copy
import dataclasses
import os
import re
import types
import typing
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence, TypeVar

import yaml

T = TypeVar("T")

# A YAML 1.2 core-schema float that YAML 1.1 (PyYAML) reads as a string: an exponent without
# a dot (`1e-3`, `5E4`). Accepted wherever a float is expected.
YAML12_FLOAT = re.compile(r"[-+]?(\.[0-9]+|[0-9]+(\.[0-9]*)?)[eE][-+]?[0-9]+")


class InputError(Exception):
    """Bad input whose one-line message names the culprit (file, parameter, value): command
    lines print it without a traceback. Base of ConfigError and of the checkpoint errors."""


class ConfigError(InputError, ValueError):
    """A parameter is unknown, of the wrong type, or out of range. The message names it."""


# OS errors that a command line meets on a path its user gave (a missing dataset folder, a file
# where a folder is expected): their message names the path, so they end in one line too.
USER_PATH_ERRORS = (FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError)


def run_cli(main: Callable[..., int | None], argv: Sequence[str] | None = None, prog: str | None = None) -> int:
    """Run a command line's ``main(argv)`` so that a user error ends in one line, not a traceback.

    An :class:`InputError` (bad config, bad dataset, refused checkpoint) or an OS error on a
    path prints ``<prog>: error: <message>`` on stderr and returns 2; anything else is a bug and
    keeps its traceback. ``main``'s own return value (None counts as 0) is returned otherwise.
    Every entry point of the project ends ``raise SystemExit(run_cli(main))``."""
    import sys

    name = prog or Path(sys.argv[0]).name
    try:
        code = main(argv) if argv is not None else main()
    except InputError as exc:
        print(f"{name}: error: {exc}", file=sys.stderr)
        return 2
    except USER_PATH_ERRORS as exc:
        print(f"{name}: error: {exc.strerror or exc}: {exc.filename}" if exc.filename else f"{name}: error: {exc}",
              file=sys.stderr)
        return 2
    return 0 if code is None else int(code)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


def _coerce(value: Any, tp: Any, where: str) -> Any:
    """Check ``value`` against the annotation ``tp`` and return it in canonical form."""
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _coerce(value, arg, where)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(f"{where}: {value!r} does not match {_type_name(tp)}")
    if origin is typing.Literal:
        if value not in args:
            raise ConfigError(f"{where}: {value!r} is not one of {list(args)}")
        return value
    if dataclasses.is_dataclass(tp):
        if isinstance(value, tp):
            return value
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}, got {value!r}")
        return build(tp, value, where)
    if origin in (tuple, list):
        if isinstance(value, (str, bytes)) or not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)} ({value!r})")
            return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
        item_tp = args[0] if args else Any
        return tuple(_coerce(v, item_tp, f"{where}[{i}]") for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ConfigError(f"{where}: expected a mapping, got {value!r}")
        key_tp, val_tp = args if args else (Any, Any)
        return {
            _coerce(k, key_tp, f"{where}"): _coerce(v, val_tp, f"{where}.{k}") for k, v in value.items()
        }
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, str) and YAML12_FLOAT.fullmatch(value.strip()):
            # PyYAML reads YAML 1.1, where `1e-3` (no dot) is a string; YAML 1.2 readers
            # (DVC's `-S`, most editors) read it as a number, so it is one here too.
            return float(value)
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if isinstance(tp, type) and not isinstance(value, tp):
        raise ConfigError(f"{where}: expected {tp.__name__}, got {value!r}")
    return value


def _check_bounds(value: Any, meta: Mapping[str, Any], where: str) -> None:
    if value is None:
        return
    values = value if isinstance(value, tuple) else (value,)
    for v in values:
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            continue
        if "min" in meta and v < meta["min"]:
            raise ConfigError(f"{where}: {v!r} is below the minimum {meta['min']}")
        if "max" in meta and v > meta["max"]:
            raise ConfigError(f"{where}: {v!r} is above the maximum {meta['max']}")
        if "gt" in meta and not v > meta["gt"]:
            raise ConfigError(f"{where}: {v!r} must be greater than {meta['gt']}")
    if "choices" in meta and value not in meta["choices"]:
        raise ConfigError(f"{where}: {value!r} is not one of {list(meta['choices'])}")


def build(cls: type[T], data: Mapping[str, Any] | None, section: str) -> T:
    """Validate ``data`` into the frozen dataclass ``cls``.

    Args:
        cls: a dataclass type whose fields have defaults (missing keys take the default).
        data: the section's mapping; ``None`` means "all defaults".
        section: dotted name used in error messages (``"train_night.rnw"``).

    Raises:
        ConfigError: naming ``section.key`` and the value, for unknown keys, wrong types,
            values out of range, or a missing key that has no default.
    """
    data = {} if data is None else data
    if not isinstance(data, Mapping):
        raise ConfigError(f"{section}: expected a mapping, got {data!r}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(
            f"{section}: unknown key(s) {unknown}; known keys are {sorted(fields)}"
        )
    kwargs = {}
    for name, f in fields.items():
        where = f"{section}.{name}"
        if name in data:
            value = _coerce(data[name], hints[name], where)
        elif f.default is not dataclasses.MISSING:
            value = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            value = f.default_factory()  # type: ignore[misc]
        else:
            raise ConfigError(f"{where}: required key is missing")
        _check_bounds(value, f.metadata, where)
        kwargs[name] = value
    obj = cls(**kwargs)
    post = getattr(obj, "validate", None)
    if callable(post):
        post(section)  # cross-field checks; raise ConfigError naming the keys
    return obj


def deep_merge(base: Mapping[str, Any], override: Mapping[str, Any] | None) -> dict:
    """Return ``base`` updated recursively by ``override`` (neither is modified)."""
    out = copy.deepcopy(dict(base))
    for key, value in (override or {}).items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_merge(out[key], value)
        else:
            out[key] = copy.deepcopy(value)
    return out


def read_params(path: str | os.PathLike = "params.yaml") -> dict:
    """Read a params file; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"params file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping, got {type(data).__name__}")
    return data


def load(
    cls: type[T],
    section: str,
    params_path: str | os.PathLike = "params.yaml",
    overrides: Mapping[str, Any] | None = None,
) -> T:
    """Read ``section`` of ``params_path``, apply ``overrides`` (a mapping for that section,
    e.g. injected by papermill), and validate into ``cls``.

    ``section`` may be dotted (``"train_night.variants.rnw"``) to reach nested mappings.
    """
    params = read_params(params_path)
    node: Any = params
    for part in section.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise ConfigError(f"{params_path}: section '{section}' not found (missing '{part}')")
        node = node[part]
    return build(cls, deep_merge(node or {}, overrides), section)


def to_dict(cfg: Any) -> dict:
    """Plain-data view of a config dataclass (tuples become lists), for saving beside outputs."""

    def plain(v: Any) -> Any:
        if dataclasses.is_dataclass(v):
            return {f.name: plain(getattr(v, f.name)) for f in dataclasses.fields(v)}
        if isinstance(v, (tuple, list)):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return v

    return plain(cfg)


def unset_keys(cls: type, data: Mapping[str, Any] | None) -> list[str]:
    """Dotted names of the leaf fields of config dataclass ``cls`` (nested dataclasses
    recursed into, e.g. ``engine.lr``) that ``data`` does not set, in field order: the keys a
    build would take from the dataclass defaults."""
    hints = typing.get_type_hints(cls)
    missing: list[str] = []
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        present = isinstance(data, Mapping) and f.name in data
        if dataclasses.is_dataclass(tp):
            sub = data[f.name] if present else None
            missing += [f"{f.name}.{k}" for k in unset_keys(tp, sub)]
        elif not present:
            missing.append(f.name)
    return missing


def describe(cls: type) -> str:
    """One line per field: name, type, default, constraints, help."""
    lines = []
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        meta = {k: v for k, v in f.metadata.items() if k != "help"}
        default = f.default if f.default is not dataclasses.MISSING else "(required)"
        lines.append(
            f"{f.name}: {_type_name(hints[f.name])} = {default!r} {meta or ''} {f.metadata.get('help', '')}".rstrip()
        )
    return "\n".join(lines)
