"""``fusemap.toml``: options per stage, an unknown section or key is an error naming it.

A value must have its option's type (an integer option takes an integer; a float option an integer
or a float), be finite, and lie in the option's range (e.g. ``0 < rate_hz``): a NaN, a zero
thread count or a negative rate is refused here, naming the file and the key, instead of
failing deep inside a stage.

One source per option: every field of the sections' dataclasses (``[run]``
:class:`pipeline.run.RunOptions`, ``[fuse]`` :class:`pipeline.stages.fuse_types.FuseOptions`,
``[sfm]`` :class:`pipeline.stages.sfm_options.SfmOptions`, ``[dense]``
:class:`pipeline.stages.dense.DenseOptions`) is made with :func:`option` and carries its help,
range, choices or check in its metadata (:func:`option_spec`).  :func:`load_options` is the
one loader: fusemap.toml, then the command-line flags, for every command.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any, NamedTuple, TypeVar

from pipeline.errors import BadInputError

T = TypeVar("T")

#: the sections a fusemap.toml may have
KNOWN_SECTIONS = ("fuse", "run", "sfm", "dense")
#: integer options beyond this are refused (thread counts, sizes, seeds all fit in 32 bits)
MAX_INT = 2**31 - 1


class Range(NamedTuple):
    """Allowed values ``lo < v`` (or ``lo <= v`` if `lo_closed`) and ``v <= hi`` (or ``<``)."""

    lo: float | None = None
    lo_closed: bool = True
    hi: float | None = None
    hi_closed: bool = True

    def holds(self, v: float) -> bool:
        if self.lo is not None and not (v >= self.lo if self.lo_closed else v > self.lo):
            return False
        return self.hi is None or (v <= self.hi if self.hi_closed else v < self.hi)

    def text(self, key: str) -> str:
        lo = "" if self.lo is None else f"{self.lo:g} {'<=' if self.lo_closed else '<'} "
        hi = "" if self.hi is None else f" {'<=' if self.hi_closed else '<'} {self.hi:g}"
        return f"{lo}{key}{hi}"


#: positive, non-negative, counts and thread counts (the common ranges)
POSITIVE = Range(0.0, False)
NON_NEGATIVE = Range(0.0)
COUNT = Range(1)
THREADS = Range(1, hi=256)


def option(default: Any, help: str, *, range: Range | None = None,  # noqa: A002
           choices: tuple[str, ...] | None = None,
           check: tuple[Callable[[str], str | None], str] | None = None) -> Any:
    """A dataclass field carrying its own help text, range, choices or check (a function that
    returns why a string is refused, and an example)."""
    meta: dict[str, Any] = {"help": help}
    if range is not None:
        meta["range"] = range
    if choices is not None:
        meta["choices"] = choices
    if check is not None:
        meta["check"] = check
    return dataclasses.field(default=default, metadata=meta)


class OptionSpec(NamedTuple):
    """What is known of one option: its help, and the values it may take."""

    help: str
    range: Range | None = None
    choices: tuple[str, ...] | None = None
    check: tuple[Callable[[str], str | None], str] | None = None


def option_spec(f: dataclasses.Field[Any], section: str = "") -> OptionSpec:
    """An option's spec, from its field's metadata (:func:`option`)."""
    m = f.metadata
    return OptionSpec(m.get("help", ""), m.get("range"), m.get("choices"), m.get("check"))


_FIX_SYNTAX = "fix the syntax (see https://toml.io) or delete the file"


def read_options_file(path: Path) -> dict[str, dict[str, Any]]:
    """The sections of a fusemap.toml ({} if the file does not exist).

    Raises BadInputError for an unreadable file, bytes that are not UTF-8, a TOML error, a
    top-level key that is not a section, or a section not in `KNOWN_SECTIONS`.
    """
    if not path.exists():
        return {}
    where = str(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise BadInputError(f"cannot read the file ({e.strerror or e})", path=where,
                            fix="make fusemap.toml a readable file, or delete it") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise BadInputError(f"not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start})",
                            path=where, row=data[:e.start].count(b"\n") + 1,
                            fix="save fusemap.toml as UTF-8") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise BadInputError(f"not valid TOML ({e})", path=where, fix=_FIX_SYNTAX) from None
    except RecursionError:
        raise BadInputError("not valid TOML (nested too deeply)", path=where,
                            fix=_FIX_SYNTAX) from None
    except ValueError as e:  # tomllib: an integer of more than 4300 digits
        raise BadInputError(f"not valid TOML ({str(e).split(';')[0]})", path=where,
                            fix=_FIX_SYNTAX) from None
    for k, v in doc.items():
        if not isinstance(v, dict):
            raise BadInputError(f"top-level key {k!r} is not a section", path=where,
                                fix="put options under [fuse], [sfm], ...")
        if k not in KNOWN_SECTIONS:
            known = ", ".join(f"[{s}]" for s in KNOWN_SECTIONS)
            raise BadInputError(f"unknown section [{k}]", path=where,
                                fix=f"valid sections: {known}")
    return doc


def _toml(value: Any) -> str:
    """A value as it is written in TOML (true/false, quoted strings)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return f'"{value}"'
    return repr(value)


def _short(value: Any, limit: int = 40) -> str:
    try:
        text = repr(value)
    except ValueError:  # an int too long to print
        text = f"<integer of {value.bit_length()} bits>"
    return text if len(text) <= limit else text[:limit - 3] + "..."


def apply_section(options: T, section: dict[str, Any] | None, path: Path, name: str) -> T:
    """A copy of the dataclass ``options`` with the section's keys set (types, finiteness and
    ranges checked)."""
    if not section:
        return options
    fields = {f.name: f for f in dataclasses.fields(options)}  # type: ignore[arg-type]
    changes = {}
    for k, v in section.items():
        if k not in fields:
            raise BadInputError(f"unknown key {k!r} in [{name}]", path=str(path),
                                fix=f"valid keys: {', '.join(sorted(fields))}")
        cur = getattr(options, k)
        spec = option_spec(fields[k], name)

        def bad(what: str, fix: str, k: str = k, v: Any = v) -> BadInputError:
            return BadInputError(f"[{name}] {k} = {_short(v)} {what}", path=str(path), fix=fix)

        if isinstance(cur, bool):
            ok = isinstance(v, bool)
        elif isinstance(cur, int):
            ok = isinstance(v, int) and not isinstance(v, bool)
        elif isinstance(cur, float):
            ok = isinstance(v, int | float) and not isinstance(v, bool)
        elif isinstance(cur, str):
            ok = isinstance(v, str)
        else:
            raise bad("cannot be set in fusemap.toml", f"remove {k} from [{name}]")
        if not ok:
            raise bad(f"has the wrong type (expected {type(cur).__name__})",
                      f"e.g. {k} = {_toml(cur)}")
        choices = spec.choices
        if choices is not None and v not in choices:
            raise bad(f"is not one of {', '.join(_toml(c) for c in choices)}",
                      f"e.g. {k} = {_toml(cur)}")
        check = spec.check
        problem = check[0](v) if check is not None else None
        if check is not None and problem:
            raise bad(problem, check[1])
        if isinstance(cur, bool) or isinstance(cur, str):
            changes[k] = v
            continue
        if isinstance(cur, int) and abs(v) > MAX_INT:
            raise bad(f"is too large (more than {MAX_INT})", f"e.g. {k} = {_toml(cur)}")
        try:
            x = float(v)
        except OverflowError:
            x = math.inf
        if not math.isfinite(x):
            raise bad("is not a finite number", f"e.g. {k} = {_toml(cur)}")
        rng = spec.range
        if rng is not None and not rng.holds(x):
            raise bad(f"is out of range: {rng.text(k)}", f"e.g. {k} = {_toml(cur)}")
        changes[k] = x if isinstance(cur, float) else v
    return dataclasses.replace(options, **changes)  # type: ignore[type-var]


def load_options(defaults: T, path: Path, section: str,
                 flags: dict[str, dict[str, Any]] | None = None) -> T:
    """The one loader of every command's options: ``defaults`` with fusemap.toml's
    ``[section]`` (``path``; each field of ``defaults`` that is itself the dataclass of a
    section, RunOptions.sfm for ``[sfm]``, gets its section), then the command-line ``flags``
    by section and key (a None value is a flag not given)."""
    return _load(defaults, read_options_file(path), path, section, flags or {})


def _load(defaults: T, sections: dict[str, dict[str, Any]], path: Path, section: str,
          flags: dict[str, dict[str, Any]]) -> T:
    # the nested sections first ([sfm], [fuse], [dense]), then the command's own: an error
    # names the first bad section in that order
    nested = {f.name: _load(getattr(defaults, f.name), sections, path, f.name, flags)
              for f in dataclasses.fields(defaults)  # type: ignore[arg-type]
              if f.name in KNOWN_SECTIONS and dataclasses.is_dataclass(getattr(defaults, f.name))}
    out = apply_section(defaults, sections.get(section), path, section)
    given = {k: v for k, v in flags.get(section, {}).items() if v is not None}
    return dataclasses.replace(out, **nested, **given)  # type: ignore[type-var]
