"""``fusemap.toml``: options per stage, an unknown section or key is an error naming it.

A value must have its option's type (an integer option takes an integer; a float option an integer
or a float), be finite, and lie in the option's range (`RANGES`, e.g. ``0 < rate_hz``): a NaN,
a zero thread count or a negative rate is refused here, naming the file and the key, instead of
failing deep inside a stage.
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


_POSITIVE = Range(0.0, False)
_NON_NEGATIVE = Range(0.0)
_COUNT = Range(1)
_THREADS = Range(1, hi=256)

#: allowed values of the numeric options, by section and key (keys not listed here are checked
#: for type and finiteness only)
RANGES: dict[str, dict[str, Range]] = {
    "fuse": {
        "rate_hz": _POSITIVE, "jerk_psd": _NON_NEGATIVE, "accel_sigma_m_s2": _POSITIVE,
        "gyro_sigma_rad_s": _POSITIVE, "gnss_outlier_prob": Range(0.0, True, 1.0, False),
        "reject_fix_chi2": _NON_NEGATIVE, "default_gnss_accuracy_m": _POSITIVE,
        "max_imu_gap_s": _POSITIVE, "refine_rate_hz": _POSITIVE, "motion_window_s": _POSITIVE,
        "max_iterations": _COUNT, "threads": _THREADS, "kernels": Range(1, hi=100),
    },
    "sfm": {
        "max_image_size": _COUNT, "max_num_features": _COUNT,
        "exhaustive_max_images": Range(0), "sequential_overlap": _COUNT, "threads": _THREADS,
        "seed": Range(0), "min_model_size": Range(2), "init_max_forward_motion":
            Range(0.0, False, 1.0), "init_min_tri_angle_deg": Range(0.0, False, 90.0),
        "init_min_num_inliers": _COUNT, "spatial_neighbours": Range(0),
        "mapping_attempts": Range(1, hi=20),
    },
    "run": {
        "default_geotag_accuracy_m": _POSITIVE, "time_offset_search_s": _NON_NEGATIVE,
        "sfm_heading_min_sigma_deg": _POSITIVE, "sfm_heading_photo_sigma_deg": _POSITIVE,
        "sfm_position_sigma_m": _POSITIVE, "compass_default_sigma_deg": _POSITIVE,
    },
    # pipeline.stages.dense.DenseOptions (0 for max_image_size / source_views: the preset's)
    "dense": {
        "max_image_size": Range(0), "source_views": Range(0, hi=32),
        "min_consistent_views": Range(2, hi=100), "max_reproj_error_px": _POSITIVE,
        "max_depth_error": Range(0.0, False, 1.0), "max_normal_error_deg": Range(0.0, False, 180.0),
        "min_triangulation_deg": Range(0.0, True, 90.0, False), "threads": _THREADS,
        "seed": Range(0),
    },
}

#: allowed values of the string options, by section and key (the same as pipeline.outputs.export's
#: LAS_HEIGHTS and LAS_FORMATS)
CHOICES: dict[str, dict[str, tuple[str, ...]]] = {
    "run": {"las_heights": ("ellipsoidal", "egm2008"), "las_format": ("las", "laz")},
    # pipeline.stages.sfm's EXTRACTORS and PAIRINGS
    "sfm": {"extractor": ("opencv", "colmap"), "pairing": ("auto", "exhaustive", "geotagged")},
    # pipeline.stages.dense's QUALITIES
    "dense": {"quality": ("fast", "default", "high")},
}


def _timezone_problem(value: str) -> str | None:
    """Why ``[run] timezone`` cannot be used, None when it can ("" leaves it unset)."""
    if not value:
        return None
    from pipeline.photos.exif import parse_timezone

    try:
        parse_timezone(value)
    except ValueError as e:
        return str(e)
    return None


#: string options checked by a function (the reason it is refused, or None), by section and key
CHECKS: dict[str, dict[str, tuple[Callable[[str], str | None], str]]] = {
    "run": {"timezone": (_timezone_problem, 'e.g. timezone = "Europe/Berlin" or "+02:00"')},
}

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
    `RANGES` checked)."""
    if not section:
        return options
    fields = {f.name: f for f in dataclasses.fields(options)}  # type: ignore[arg-type]
    ranges = RANGES.get(name, {})
    changes = {}
    for k, v in section.items():
        if k not in fields:
            raise BadInputError(f"unknown key {k!r} in [{name}]", path=str(path),
                                fix=f"valid keys: {', '.join(sorted(fields))}")
        cur = getattr(options, k)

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
        choices = CHOICES.get(name, {}).get(k)
        if choices is not None and v not in choices:
            raise bad(f"is not one of {', '.join(_toml(c) for c in choices)}",
                      f"e.g. {k} = {_toml(cur)}")
        check = CHECKS.get(name, {}).get(k)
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
        rng = ranges.get(k)
        if rng is not None and not rng.holds(x):
            raise bad(f"is out of range: {rng.text(k)}", f"e.g. {k} = {_toml(cur)}")
        changes[k] = x if isinstance(cur, float) else v
    return dataclasses.replace(options, **changes)  # type: ignore[type-var]
