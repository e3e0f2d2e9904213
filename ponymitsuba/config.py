"""Typed experiment configs <-> plain dicts and JSON files, with dotted overrides.

A configuration is a tree of dataclasses (`ponymitsuba.train.task.ExperimentConfig`
at the root, one subclass per training stage). Every field carries a docstring
on the line under it (nerfstudio style); `field_docs` reads them back.

    cfg = load_config("toy")                      # a preset name ...
    cfg = load_config("out/run/config.json")      # ... or a saved config (or a run folder)
    cfg = apply_overrides(cfg, ["trainer.steps=2", "model.activation=relu"])
    save_config("out/run/config.json", cfg)       # atomic

Reading is strict: an unknown key or a value of the wrong type raises
`InputError` naming the key path (`model.encoder.dim`) and the file; missing
keys take the field's default, so an older config file still loads. Which
dataclass the root becomes is decided by its `stage` key (the stage's
registered config class, see `ponymitsuba.train.task.config_class_for`).

Supported field types: nested dataclasses, bool, int, float (an int is
accepted), str, `pathlib.Path` (a string in JSON), `Literal[...]`, `X | None`
and other unions, `tuple[T, ...]`, `tuple[A, B]`, `list[T]`, `dict[str, T]`
and `Any`.
"""

from __future__ import annotations

import ast
import dataclasses
import difflib
import inspect
import json
import os
import textwrap
import types
import typing
from pathlib import Path
from typing import Any, Literal

from ponymitsuba.errors import InputError
from ponymitsuba.io.atomic import write_text_atomic

__all__ = [
    "apply_overrides", "config_to_json", "diff_configs", "field_docs", "flatten", "from_dict",
    "load_config", "save_config", "to_dict",
]

CONFIG_FILE = "config.json"


# --- dataclass -> plain data ------------------------------------------------------------------

def to_dict(value: Any) -> Any:
    """Plain JSON data of a config: dataclasses -> dicts (field order kept), tuples -> lists, Paths -> str."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: to_dict(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (list, tuple)):
        return [to_dict(v) for v in value]
    if isinstance(value, dict):
        return {str(k): to_dict(v) for k, v in value.items()}
    if isinstance(value, Path):
        return str(value)
    return value


def config_to_json(config: Any) -> str:
    return json.dumps(to_dict(config), indent=2) + "\n"


def save_config(path: str | os.PathLike, config: Any) -> None:
    """Write `config` as JSON; a kill never leaves a half-written file."""
    write_text_atomic(path, config_to_json(config))


def flatten(data: dict, prefix: str = "") -> dict[str, Any]:
    """{"a": {"b": 1}} -> {"a.b": 1}; lists stay values."""
    flat: dict[str, Any] = {}
    for key, value in data.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            flat.update(flatten(value, path + "."))
        else:
            flat[path] = value
    return flat


def diff_configs(old: dict, new: dict) -> list[tuple[str, Any, Any]]:
    """(key path, old value, new value) of every leaf that differs; a missing side is `<missing>`."""
    a, b = flatten(old), flatten(new)
    missing = "<missing>"
    return [(k, a.get(k, missing), b.get(k, missing)) for k in sorted(set(a) | set(b)) if a.get(k, missing) != b.get(k, missing)]


# --- plain data -> dataclass ------------------------------------------------------------------

class _ConfigValueError(Exception):
    """A value that does not fit its field; caught and re-raised as InputError with the file."""

    def __init__(self, key: str, problem: str):
        super().__init__(f"{key}: {problem}" if key else problem)
        self.key = key
        self.problem = problem


def from_dict(cls: type, data: Any, source: str | os.PathLike | None = None) -> Any:
    """Build the dataclass `cls` from plain data, strictly.

    Args:
        cls: the dataclass; for an `ExperimentConfig` (or subclass) the `stage` key
            picks the stage's own config class.
        data: the dict (e.g. parsed JSON).
        source: the file the data came from, named in errors.
    """
    try:
        return _convert(cls, data, "")
    except _ConfigValueError as err:
        raise InputError(str(err), source) from None


def _describe(value: Any) -> str:
    text = json.dumps(value) if isinstance(value, (str, int, float, bool, type(None))) else repr(value)
    if len(text) > 60:
        text = text[:57] + "..."
    return f"{text} ({type(value).__name__})"


def _type_name(tp: Any) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _convert(tp: Any, value: Any, key: str) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any or tp is object:
        return value
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return _convert_dataclass(tp, value, key)
    if origin is typing.Union or origin is types.UnionType:
        if value is None and type(None) in args:
            return None
        errors = []
        for option in (a for a in args if a is not type(None)):
            try:
                return _convert(option, value, key)
            except _ConfigValueError as err:
                errors.append(err)
        if len(errors) == 1:  # X | None: report X's own problem
            raise errors[0]
        raise _ConfigValueError(key, f"expected {_type_name(tp)}, got {_describe(value)}")
    if origin is Literal:
        if any(value == a and type(value) is type(a) for a in args):  # True must not pass for Literal[1]
            return value
        raise _ConfigValueError(key, f"expected one of {', '.join(json.dumps(a) for a in args)}, got {_describe(value)}")
    if origin in (tuple, list) or tp in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise _ConfigValueError(key, f"expected a list ({_type_name(tp)}), got {_describe(value)}")
        if origin is tuple and args and not (len(args) == 2 and args[1] is Ellipsis):
            if len(value) != len(args):
                raise _ConfigValueError(key, f"expected {len(args)} values ({_type_name(tp)}), got {len(value)}")
            items = [_convert(t, v, f"{key}[{i}]") for i, (t, v) in enumerate(zip(args, value))]
        else:
            item_type = args[0] if args else Any
            items = [_convert(item_type, v, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if (origin is tuple or tp is tuple) else items
    if origin is dict or tp is dict:
        if not isinstance(value, dict):
            raise _ConfigValueError(key, f"expected a mapping, got {_describe(value)}")
        key_type, value_type = args if args else (str, Any)
        out = {}
        for k, v in value.items():
            if key_type is str and not isinstance(k, str):
                raise _ConfigValueError(key, f"keys must be strings, got {_describe(k)}")
            out[k] = _convert(value_type, v, f"{key}.{k}" if key else str(k))
        return out
    if tp is bool:
        if isinstance(value, bool):
            return value
        raise _ConfigValueError(key, f"expected true or false, got {_describe(value)}")
    if tp is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
        raise _ConfigValueError(key, f"expected an integer, got {_describe(value)}")
    if tp is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
        raise _ConfigValueError(key, f"expected a number, got {_describe(value)}")
    if tp is str:
        if isinstance(value, str):
            return value
        raise _ConfigValueError(key, f"expected a string, got {_describe(value)}")
    if tp is Path or tp is os.PathLike:
        if isinstance(value, (str, Path)):
            return Path(value)
        raise _ConfigValueError(key, f"expected a path (string), got {_describe(value)}")
    raise _ConfigValueError(key, f"unsupported field type {_type_name(tp)} (config.py cannot read it)")


def _stage_class(cls: type, data: dict, key: str) -> type:
    """The dataclass a config dict becomes: for ExperimentConfig roots, the class of its stage."""
    from ponymitsuba.train.task import ExperimentConfig, config_class_for, stage_names

    if not (isinstance(cls, type) and issubclass(cls, ExperimentConfig)):
        return cls
    stage_key = f"{key}.stage" if key else "stage"
    if "stage" not in data:
        raise _ConfigValueError(stage_key, "missing (which training stage the config is for)")
    stage = data["stage"]
    if not isinstance(stage, str):
        raise _ConfigValueError(stage_key, f"expected a string, got {_describe(stage)}")
    found = config_class_for(stage)
    if found is None:
        own_default = next((f.default for f in dataclasses.fields(cls) if f.name == "stage"), None)
        if own_default == stage:  # an unregistered subclass asked for by name (e.g. in tests)
            return cls
        raise _ConfigValueError(stage_key, f"unknown stage {stage!r}; stages: {', '.join(stage_names()) or 'none'}")
    if not issubclass(found, cls):
        raise _ConfigValueError(stage_key, f"stage {stage!r} uses {found.__name__}, which is not a {cls.__name__}")
    return found


def _convert_dataclass(cls: type, value: Any, key: str) -> Any:
    if dataclasses.is_dataclass(value) and isinstance(value, cls):
        value = to_dict(value)
    if not isinstance(value, dict):
        raise _ConfigValueError(key, f"expected a mapping (fields of {cls.__name__}), got {_describe(value)}")
    cls = _stage_class(cls, value, key)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    hints = typing.get_type_hints(cls)
    for name in value:
        if name not in fields:
            path = f"{key}.{name}" if key else str(name)
            close = difflib.get_close_matches(str(name), list(fields), n=1)
            hint = f"; did you mean {close[0]!r}?" if close else f"; {cls.__name__} has: {', '.join(fields)}"
            raise _ConfigValueError(path, f"unknown key{hint}")
    kwargs = {}
    for name, f in fields.items():
        path = f"{key}.{name}" if key else name
        if name in value:
            kwargs[name] = _convert(hints[name], value[name], path)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise _ConfigValueError(path, "missing (the field has no default)")
    return cls(**kwargs)


# --- files, presets and overrides -------------------------------------------------------------

def load_config(spec: str | os.PathLike):
    """A preset by name, or a saved config: a `config.json` file or a run folder holding one."""
    from ponymitsuba.train.task import ExperimentConfig, preset

    path = Path(spec)
    if path.is_dir():
        path = path / CONFIG_FILE
        if not path.is_file():
            raise InputError(f"folder holds no {CONFIG_FILE} (not a training run)", spec)
    if path.is_file():
        try:
            data = json.loads(path.read_text())
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
            raise InputError(f"cannot read the config: {err}", path) from None
        return from_dict(ExperimentConfig, data, source=path)
    text = os.fspath(spec)
    if text.endswith(".json") or os.sep in text:
        raise InputError("no such config file", path)
    return preset(text)


def _parse_value(raw: str) -> Any:
    try:
        return json.loads(raw)
    except json.JSONDecodeError:
        return raw


def apply_overrides(config, overrides: typing.Iterable[str]):
    """A copy of `config` with dotted overrides `KEY=VALUE` applied in order.

    VALUE is read as a JSON literal (2, 0.5, true, null, "x", [1, 2]); if that does not fit
    the field, the raw text is tried as a string (so `--set model.backend=dino_vit` works).
    """
    from ponymitsuba.train.task import ExperimentConfig

    base = ExperimentConfig if isinstance(config, ExperimentConfig) else type(config)
    for text in overrides:
        key, sep, raw = text.partition("=")
        key = key.strip()
        if not sep or not key:
            raise InputError(f"--set {text!r}: expected KEY=VALUE, e.g. trainer.steps=2")
        data = to_dict(config)
        parts = key.split(".")
        node = data
        for depth, part in enumerate(parts[:-1]):
            child = node.get(part) if isinstance(node, dict) else None
            if not isinstance(child, dict):
                where = ".".join(parts[: depth + 1])
                raise InputError(f"--set {text}: {where} is not a group of settings" if part in node else f"--set {text}: {where}: unknown key")
            node = child
        candidates = [_parse_value(raw)]
        if candidates[0] != raw:
            candidates.append(raw)
        first_error = None
        for candidate in candidates:
            node[parts[-1]] = candidate
            try:
                config = _convert(base, data, "")
                break
            except _ConfigValueError as err:
                first_error = first_error or err
        else:
            raise InputError(f"--set {text}: {first_error}")
    return config


# --- field docstrings -------------------------------------------------------------------------

def field_docs(cls: type, prefix: str = "") -> dict[str, str | None]:
    """{key path: docstring under the field (None if it has none)} of a config class, recursively."""
    own: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if dataclasses.is_dataclass(klass):
            own.update(_class_field_docs(klass))
    hints = typing.get_type_hints(cls)
    docs: dict[str, str | None] = {}
    for f in dataclasses.fields(cls):
        path = f"{prefix}{f.name}"
        docs[path] = own.get(f.name)
        for nested in _dataclasses_in(hints[f.name]):
            docs.update(field_docs(nested, path + "."))
    return docs


def _dataclasses_in(tp: Any) -> list[type]:
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return [tp]
    return [d for arg in typing.get_args(tp) for d in _dataclasses_in(arg)]


def _class_field_docs(cls: type) -> dict[str, str]:
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    body = ast.parse(source).body[0].body
    docs = {}
    for node, after in zip(body, body[1:]):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            if isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str):
                docs[node.target.id] = inspect.cleandoc(after.value.value)
    return docs
