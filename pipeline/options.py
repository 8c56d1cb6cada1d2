"""``fusemap.toml``: options per stage, an unknown section or key is an error naming it."""

from __future__ import annotations

import dataclasses
import tomllib
from pathlib import Path
from typing import Any, TypeVar

from pipeline.errors import BadInputError

T = TypeVar("T")


def read_options_file(path: Path) -> dict[str, dict[str, Any]]:
    """The sections of a fusemap.toml ({} if the file does not exist)."""
    if not path.exists():
        return {}
    try:
        text = path.read_bytes().decode("utf-8")
        data = tomllib.loads(text)
    except UnicodeDecodeError:
        raise BadInputError("not UTF-8 text", path=str(path),
                            fix="save fusemap.toml as UTF-8") from None
    except tomllib.TOMLDecodeError as e:
        raise BadInputError(f"not valid TOML ({e})", path=str(path),
                            fix="fix the syntax or delete the file") from None
    for k, v in data.items():
        if not isinstance(v, dict):
            raise BadInputError(f"top-level key {k!r} is not a section", path=str(path),
                                fix="put options under [fuse], [sfm], ...")
    return data


def apply_section(options: T, section: dict[str, Any] | None, path: Path, name: str) -> T:
    """A copy of the dataclass ``options`` with the section's keys set (types checked)."""
    if not section:
        return options
    fields = {f.name: f for f in dataclasses.fields(options)}  # type: ignore[arg-type]
    changes = {}
    for k, v in section.items():
        if k not in fields:
            raise BadInputError(f"unknown key {k!r} in [{name}]", path=str(path),
                                fix=f"valid keys: {', '.join(sorted(fields))}")
        cur = getattr(options, k)
        if isinstance(cur, bool) != isinstance(v, bool) or (
                isinstance(cur, (int, float)) and not isinstance(v, (int, float))) or (
                isinstance(cur, str) and not isinstance(v, str)):
            raise BadInputError(f"[{name}] {k} = {v!r} has the wrong type "
                                f"(expected {type(cur).__name__})", path=str(path),
                                fix=f"e.g. {k} = {cur!r}")
        changes[k] = float(v) if isinstance(cur, float) else v
    return dataclasses.replace(options, **changes)  # type: ignore[type-var]
