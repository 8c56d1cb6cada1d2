"""``fusemap.toml``: options per stage, an unknown section or key is an error naming it.

A value must have its option's type (an integer option takes an integer; a float option an integer
or a float), be finite, and lie in the option's range (e.g. ``0 < rate_hz``): a NaN, a zero
thread count or a negative rate is refused here, naming the file and the key, instead of
failing deep inside a stage.

One source per option: a field made with :func:`option` carries its help, range, choices or
check in its metadata (``[run]``, :class:`pipeline.run.RunOptions`); the stages' own dataclasses
(``[fuse]``, ``[sfm]``, ``[dense]``) have theirs in the tables `HELP`, `RANGES` and `CHOICES`
here, by section and key (:func:`option_spec` reads either).  :func:`load_options` is the one
loader: fusemap.toml, then the command-line flags, for every command.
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


#: allowed values of the numeric options of the stages' dataclasses whose fields do not carry
#: them (:func:`option`), by section and key (keys not listed here are checked for type and
#: finiteness only)
RANGES: dict[str, dict[str, Range]] = {
    "fuse": {
        "rate_hz": POSITIVE, "jerk_psd": NON_NEGATIVE, "accel_sigma_m_s2": POSITIVE,
        "gyro_sigma_rad_s": POSITIVE, "gnss_outlier_prob": Range(0.0, True, 1.0, False),
        "reject_fix_chi2": NON_NEGATIVE, "default_gnss_accuracy_m": POSITIVE,
        "max_imu_gap_s": POSITIVE, "refine_rate_hz": POSITIVE, "motion_window_s": POSITIVE,
        "max_iterations": COUNT, "threads": THREADS, "kernels": Range(1, hi=100),
    },
    "sfm": {
        "max_image_size": COUNT, "max_num_features": COUNT,
        "exhaustive_max_images": Range(0), "sequential_overlap": COUNT, "threads": THREADS,
        "seed": Range(0), "min_model_size": Range(2), "init_max_forward_motion":
            Range(0.0, False, 1.0), "init_min_tri_angle_deg": Range(0.0, False, 90.0),
        "init_min_num_inliers": COUNT, "spatial_neighbours": Range(0),
        "mapping_attempts": Range(1, hi=20),
    },
    # pipeline.stages.dense.DenseOptions (0 for max_image_size / source_views: the preset's)
    "dense": {
        "max_image_size": Range(0), "source_views": Range(0, hi=32),
        "min_consistent_views": Range(2, hi=100), "max_reproj_error_px": POSITIVE,
        "max_depth_error": Range(0.0, False, 1.0), "max_normal_error_deg": Range(0.0, False, 180.0),
        "min_triangulation_deg": Range(0.0, True, 90.0, False), "threads": THREADS,
        "seed": Range(0),
    },
}

#: allowed values of those dataclasses' string options, by section and key
CHOICES: dict[str, dict[str, tuple[str, ...]]] = {
    # pipeline.stages.sfm's EXTRACTORS and PAIRINGS
    "sfm": {"extractor": ("opencv", "colmap"), "pairing": ("auto", "exhaustive", "geotagged")},
    # pipeline.stages.dense's QUALITIES
    "dense": {"quality": ("fast", "default", "high")},
}

#: the help text of those dataclasses' options, by section and key
#: (tests/pipeline/test_options.py checks that every field of every section has one)
HELP: dict[str, dict[str, str]] = {
    "fuse": {
        "mode": 'the engine: "default" (joint inertial chain: motion, IMU biases, heading '
                'mixture), "blocks" (per-axis mixture blocks, IMU summarised) or "paper" '
                "(per-axis blocks, a rigid body per sample)",
        "rate_hz": "default / blocks mode: rigid bodies per second (plus every fix)",
        "jerk_psd": "white jerk PSD of the motion model, (m/s^3)^2/Hz; 0 = from the data",
        "accel_sigma_m_s2": "accelerometer white noise, one sigma, m/s^2 (paper Table 1)",
        "gyro_sigma_rad_s": "gyroscope white noise, one sigma, rad/s (paper Table 1)",
        "gnss_outlier_prob": "prior share of wrong GNSS fixes (the uniform part)",
        "reject_fix_chi2": "a fix whose 3-D residual exceeds this (chi2, 3 dof) after the first "
                           "solve is dropped whole; 0: keep every fix",
        "default_gnss_accuracy_m": "a fix's accuracy when it reports none, m",
        "preintegrate": "default mode: IMU-driven motion model (else point summaries)",
        "max_imu_gap_s": "IMU gaps longer than this (s) are not bridged by preintegration",
        "zero_velocity": "default mode: v = 0 where the IMU shows the phone at rest",
        "heading_from_motion": "resolve the heading from accelerometer + GNSS",
        "refine_heading": "default mode: profile the heading over the whole log",
        "refine_rate_hz": "rigid bodies per second of the heading-profiling graph",
        "motion_window_s": "window of the heading-from-motion fit, s",
        "max_iterations": "engine sweeps",
        "threads": "engine threads",
        "kernels": "Gaussian kernels per message (K)",
        "accel_bias_sigma_m_s2": "default mode: prior one sigma of the residual accelerometer "
                                 "bias, m/s^2",
        "gyro_bias_sigma_deg_s": "default mode: prior one sigma of the gyroscope bias, deg/s",
        "accel_bias_rw": "default mode: accelerometer bias drift, m/s^2 per sqrt(s)",
        "gyro_bias_rw_deg_s": "default mode: gyroscope bias drift, deg/s per sqrt(s)",
        "heading_kernels": "default mode: kernels of the initial heading mixture",
        "gnss_velocity": "default mode: the fixes' speed and bearing as velocity constraints",
        "compass": "default mode: headings from the phone's orientation stream or compass",
    },
    "sfm": {
        "max_image_size": "longest image side for feature extraction, px",
        "max_num_features": "SIFT features per image",
        "extractor": 'feature extractor: "colmap" (pycolmap SIFT) or "opencv"',
        "pairing": 'which photos are matched: "auto", "exhaustive" or "geotagged"',
        "exhaustive_max_images": "up to this many photos every pair is matched",
        "sequential_overlap": "longer sets: each photo against its next N",
        "spatial_neighbours": "longer geotagged sets: also each against its N nearest",
        "threads": "pycolmap threads",
        "seed": "mapper random seed",
        "mapping_attempts": "mapper seeds tried (seed, seed + 1, ...); the best model is kept",
        "min_model_size": "smaller models are dropped",
        "single_camera": "one camera for all photos (one phone); false: one per photo",
        "init_max_forward_motion": "the initial pair may move this much along the view "
                                   "direction",
        "init_min_tri_angle_deg": "the initial pair's least triangulation angle, degrees",
        "init_min_num_inliers": "the initial pair's least verified matches",
        "refine_focal": "refine the focal length where the images can tell it from the "
                        "distance (else held at the EXIF value)",
    },
    "dense": {
        "enabled": "compute the dense cloud (cloud.ply/.las); false: the sparse points",
        "quality": 'preset: "fast", "default" or "high"',
        "max_image_size": "longest side of the depth maps, px; 0: the preset's",
        "source_views": "source photos per photo; 0: the preset's",
        "min_consistent_views": "photos whose pixels must agree on a point",
        "max_reproj_error_px": "fusion: reprojection error between agreeing pixels, px",
        "max_depth_error": "fusion: relative depth difference between agreeing pixels",
        "max_normal_error_deg": "fusion: normal difference between agreeing pixels, degrees",
        "min_triangulation_deg": "fused points whose photos' rays meet at less than this "
                                 "(degrees) are dropped",
        "threads": "numba threads (and COLMAP's)",
        "seed": "PatchMatch random seed",
        "gpu": "with CUDA: pycolmap's patch_match_stereo instead of the CPU kernels",
    },
}


class OptionSpec(NamedTuple):
    """What is known of one option: its help, and the values it may take."""

    help: str
    range: Range | None = None
    choices: tuple[str, ...] | None = None
    check: tuple[Callable[[str], str | None], str] | None = None


def option_spec(f: dataclasses.Field[Any], section: str) -> OptionSpec:
    """An option's spec: from its field's metadata (:func:`option`), else from the tables
    `HELP`, `RANGES` and `CHOICES` of ``section``."""
    m = f.metadata
    if "help" in m:
        return OptionSpec(m["help"], m.get("range"), m.get("choices"), m.get("check"))
    return OptionSpec(HELP.get(section, {}).get(f.name, ""), RANGES.get(section, {}).get(f.name),
                      CHOICES.get(section, {}).get(f.name))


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
