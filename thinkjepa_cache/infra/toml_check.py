"""One validator for every TOML file the tools read (pipelines, `fit --config` run configs, grid files):
a parse error, an unknown section or key, or a value of the wrong type is one line that names the
file and the dotted key. Types come from the dataclass that holds the settings."""

from __future__ import annotations

import tomllib
import typing
from pathlib import Path
from typing import Any

from .errors import UserError


def read_toml(path, what: str = "file") -> dict:
    """The parsed file; a missing or unparsable one is a UserError naming it."""
    try:
        return tomllib.loads(Path(path).read_text())
    except FileNotFoundError:
        raise UserError(f"{path}: {what} not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: cannot read the {what} ({type(e).__name__}: {e})") from None
    except tomllib.TOMLDecodeError as e:
        raise UserError(f"{path}: not valid TOML ({e})") from None


def fits(value: Any, hint: Any) -> bool:
    """Whether a TOML value may set a field of type `hint` (ints pass as floats; bools are never numbers)."""
    if typing.get_origin(hint) is list:
        (item,) = typing.get_args(hint)
        return isinstance(value, list) and all(fits(v, item) for v in value)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, hint)


def type_name(hint: Any) -> str:
    if typing.get_origin(hint) is list:
        return f"a list of {type_name(typing.get_args(hint)[0])}s"
    return {int: "int", float: "float", str: "str", bool: "bool"}.get(hint, getattr(hint, "__name__", str(hint)))


def field_types(cls) -> dict[str, Any]:
    """A settings dataclass's fields and their types."""
    import dataclasses

    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def check_table(data: Any, types: dict[str, Any], where: str, section: str = "") -> dict:
    """`data`, one table of settings, checked against `types` (name -> type); ints given for float
    fields become floats. `where` names the file (or flags); `section` prefixes the dotted key."""
    prefix = f"{section}." if section else ""
    if not isinstance(data, dict):
        raise UserError(f"{where}: [{section}] must be a table, got {type(data).__name__}")
    out = {}
    for key, value in data.items():
        if key not in types:
            raise UserError(f"{where}: unknown key '{prefix}{key}' (known: {', '.join(types)})")
        if not fits(value, types[key]):
            raise UserError(f"{where}: '{prefix}{key}' must be {type_name(types[key])}, got {value!r}")
        out[key] = float(value) if types[key] is float else value
    return out


def check_sections(raw: dict, known: list[str], where: str) -> None:
    """Every top-level section of a file is one of `known`."""
    for key in raw:
        if key not in known:
            raise UserError(f"{where}: unknown section [{key}] (known: {', '.join(f'[{k}]' for k in known)})")
