"""Low-level input for the sensor-log readers: file sets (folder, zip, one file), safe zips,
strict text decoding, CSV tables read by header name, number parsing, and the `Probe` and
`Source` that `pipeline.io.registry` hands to each format's ``sniff`` and ``read``.

Nothing here knows a log format; the format modules build on it.  Every failure is a
`BadInputError` naming the file and the fix; no csv/zip/Unicode exception escapes.
"""

from __future__ import annotations

import csv
import io
import re
import zipfile
import zlib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from pathlib import Path, PurePosixPath

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import BadInputError

#: bytes read from the start of a file to detect its format
SNIFF_BYTES = 8192

_ZIP_MAGIC = (b"PK\x03\x04", b"PK\x05\x06")


@dataclass(frozen=True)
class ZipLimits:
    """Bounds that refuse zip bombs before anything is decompressed."""

    max_total_bytes: int = 2 * 1024**3  # sum of the entries' uncompressed sizes
    max_ratio: float = 200.0  # uncompressed / compressed size of one entry ...
    ratio_min_bytes: int = 10 * 1024**2  # ... checked for entries larger than this
    max_entries: int = 100_000  # number of entries in the archive


DEFAULT_ZIP_LIMITS = ZipLimits()


def is_zip(head: bytes) -> bool:
    """True if the bytes start like a zip archive."""
    return head[:4] in _ZIP_MAGIC


class FileSet:
    """The files of one log, by relative POSIX name; a folder, a zip read in memory, or one file."""

    def __init__(self, label: str, readers: dict[str, Callable[[int | None], bytes]],
                 labels: dict[str, str]) -> None:
        self.label = label
        self._readers = readers
        self._labels = labels

    def names(self) -> list[str]:
        """Relative names, sorted; a name without '/' is at the top level."""
        return sorted(self._readers)

    def read(self, name: str) -> bytes:
        """The whole content of one file."""
        return self._readers[name](None)

    def head(self, name: str, n: int = SNIFF_BYTES) -> bytes:
        """The first `n` bytes of one file (for format detection)."""
        return self._readers[name](n)

    def label_of(self, name: str) -> str:
        """How error messages and `rejected` name the file, e.g. 'sensors/rec.zip:Gravity.csv'."""
        return self._labels[name]


def _hidden(part: str) -> bool:
    return part.startswith(".") or part == "__MACOSX"


def folder_fileset(folder: Path, label: str, max_depth: int = 2) -> FileSet:
    """The regular files of `folder` down to `max_depth` levels, hidden files left out."""
    readers: dict[str, Callable[[int | None], bytes]] = {}
    labels: dict[str, str] = {}

    def reader(p: Path) -> Callable[[int | None], bytes]:
        def read(n: int | None) -> bytes:
            try:
                with p.open("rb") as f:
                    return f.read() if n is None else f.read(n)
            except OSError as e:
                raise BadInputError(f"cannot read the file ({e.strerror or e})", path=str(p),
                                    fix="check that it exists and is readable") from e
        return read

    def walk(d: Path, rel: PurePosixPath, depth: int) -> None:
        try:
            children = sorted(d.iterdir())
        except OSError as e:
            raise BadInputError(f"cannot list the folder ({e.strerror or e})", path=str(d),
                                fix="check that it exists and is readable") from e
        for c in children:
            if _hidden(c.name):
                continue
            if c.is_dir():
                if depth < max_depth:
                    walk(c, rel / c.name, depth + 1)
            elif c.is_file():
                name = str(rel / c.name)
                readers[name] = reader(c)
                labels[name] = f"{label.rstrip('/')}/{name}"

    walk(folder, PurePosixPath(""), 1)
    return FileSet(label, readers, labels)


def single_fileset(name: str, data: bytes, label: str) -> FileSet:
    """One file already in memory, as a file set of one."""
    return FileSet(label, {name: lambda n: data if n is None else data[:n]}, {name: label})


def _unsafe_member(name: str) -> bool:
    n = name.replace("\\", "/")
    if n.startswith("/") or re.match(r"^[A-Za-z]:", n):
        return True
    return any(part == ".." for part in n.split("/"))


def zip_fileset(data: bytes, label: str, limits: ZipLimits = DEFAULT_ZIP_LIMITS) -> FileSet:
    """The files of a zip archive held in memory; nothing is extracted to disk.

    Refuses the whole archive (BadInputError) if an entry's path leaves the archive's folder
    ('../x', '/x', 'C:x'), if it is encrypted, or if it looks like a zip bomb (`limits`).  A single
    top-level folder that holds every entry is stripped from the names.
    """
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        infos = zf.infolist()
    except (zipfile.BadZipFile, zipfile.LargeZipFile, ValueError, EOFError, OSError) as e:
        raise BadInputError(f"not a readable zip archive ({e})", path=label,
                            fix="export the log again, or unzip it into a folder") from e
    if len(infos) > limits.max_entries:
        raise BadInputError(f"the zip has {len(infos)} entries, more than {limits.max_entries}",
                            path=label, fix="unzip it and keep only the sensor files")
    total = 0
    for info in infos:
        if _unsafe_member(info.filename):
            raise BadInputError(
                f"zip entry {info.filename!r} points outside the archive's folder; refusing the"
                " whole zip", path=label, fix="re-create the zip with relative paths only")
        if info.flag_bits & 0x1:
            raise BadInputError(f"zip entry {info.filename!r} is encrypted", path=label,
                                fix="export the log again without a password")
        total += info.file_size
        if total > limits.max_total_bytes:
            raise BadInputError(
                f"the zip would decompress to more than {limits.max_total_bytes} bytes"
                " (zip bomb?)", path=label, fix="unzip it yourself and keep only the sensor files")
        if (info.file_size > limits.ratio_min_bytes
                and info.file_size > limits.max_ratio * max(info.compress_size, 1)):
            ratio = info.file_size / max(info.compress_size, 1)
            raise BadInputError(
                f"zip entry {info.filename!r} compresses {ratio:.0f}:1, more than"
                f" {limits.max_ratio:.0f}:1 (zip bomb?)", path=label,
                fix="unzip it yourself and check the file")

    members = [i for i in infos if not i.is_dir()
               and not any(_hidden(p) for p in i.filename.replace("\\", "/").split("/"))]
    names = {i.filename: i.filename.replace("\\", "/") for i in members}
    tops = {n.split("/", 1)[0] for n in names.values()}
    if len(tops) == 1 and all("/" in n for n in names.values()):
        prefix = next(iter(tops)) + "/"
        names = {k: v[len(prefix):] for k, v in names.items()}

    readers: dict[str, Callable[[int | None], bytes]] = {}
    labels: dict[str, str] = {}

    def reader(info: zipfile.ZipInfo) -> Callable[[int | None], bytes]:
        def read(n: int | None) -> bytes:
            want = info.file_size if n is None else min(n, info.file_size)
            try:
                with zf.open(info) as f:
                    out = f.read(want + 1 if n is None else want)
            except (zipfile.BadZipFile, zlib.error, NotImplementedError, EOFError,
                    OSError, ValueError) as e:
                raise BadInputError(f"cannot decompress the entry ({e})",
                                    path=f"{label}:{info.filename}",
                                    fix="export the log again; the zip is damaged") from e
            if len(out) > info.file_size:
                raise BadInputError("the entry is larger than its header says (zip bomb?)",
                                    path=f"{label}:{info.filename}",
                                    fix="unzip it yourself and check the file")
            return out
        return read

    for info in members:
        name = names[info.filename]
        readers[name] = reader(info)
        labels[name] = f"{label}:{info.filename}"
    return FileSet(label, readers, labels)


@dataclass(frozen=True)
class Probe:
    """What format detection shows a format's ``sniff``: exactly one field is set.

    path: one file on disk, before anything is read (formats read by seeks: a GoPro MP4);
    text: a text file, whole (`read_log` of a file) or its first `SNIFF_BYTES` (a file of a
        folder or zip);
    header: the first non-blank line of a file of a folder, zip or sensors/ folder, split at
        its delimiter and `norm`-alised (`csv_header`): how the files of a CSV export are known.
    """

    path: Path | None = None
    text: str | None = None
    header: tuple[str, ...] | None = None


@dataclass(frozen=True)
class Source:
    """What a format's ``read`` gets: the input its ``sniff`` recognised.

    label: how messages name the input; then the one of path (a `Probe.path` file), text (the
    whole decoded text of a `Probe.text` file) or files + names (the files of one CSV export:
    those with its header and those named like its files, `LogFormat.OWNS`).
    """

    label: str
    path: Path | None = None
    text: str | None = None
    files: FileSet | None = None
    names: tuple[str, ...] = ()


def decode_text(data: bytes, label: str) -> str:
    """Strict UTF-8 (a BOM is dropped); BadInputError for empty, binary or non-UTF-8 content."""
    if not data.strip():
        raise BadInputError("the file is empty", path=label,
                            fix="export the log again, or remove the empty file")
    if b"\x00" in data[:SNIFF_BYTES]:
        raise BadInputError("binary data, not a text sensor log", path=label,
                            fix="check that this is the exported log, not another file")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b"\n") + 1
        raise BadInputError(f"not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start})",
                            path=label, row=line,
                            fix="save the file as UTF-8 text, or export it again") from e


def sniff_text(head: bytes) -> str | None:
    """The start of a file as text, or None if it is binary / not UTF-8 (a cut at the end of
    `head` is tolerated)."""
    if not head.strip() or b"\x00" in head:
        return None
    try:
        return head.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        if e.start < len(head) - 4:
            return None
        return head[:e.start].decode("utf-8-sig")


def csv_header(head: bytes) -> tuple[str, ...] | None:
    """The first non-blank line of `head` split at its delimiter (',', ';' or tab) and
    `norm`-alised, or None if that line is not text (only that line is decoded: a bad byte
    further down is reported with its row when the file is read)."""
    first_bytes = next((ln for ln in head.splitlines() if ln.strip()), b"")
    text = sniff_text(first_bytes)
    if text is None:
        return None
    first = text.strip("\r\n")
    delim = max((",", ";", "\t"), key=first.count)
    return tuple(norm(c) for c in first.split(delim))


def norm(name: str) -> str:
    """A header name compared loosely: stripped of quotes and spaces, lower case."""
    return name.strip().strip('"').strip().lower()


def base_name(name: str) -> str:
    """A header name without its trailing unit: 'Latitude (°)' -> 'latitude'."""
    return re.sub(r"\s*\([^)]*\)\s*$", "", norm(name))


@dataclass
class Table:
    """Rows of one CSV-like file, read by header name."""

    label: str
    columns: list[str]
    rows: list[list[str]]
    line_numbers: list[int]
    app: str = "the app"  # who wrote the file; named in messages that say how to fix
    bad_field_count: int = 0  # rows whose number of fields differs from the header's (dropped)
    decimal_comma: bool = False
    keys: dict[str, int] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for i, c in enumerate(self.columns):
            self.keys.setdefault(norm(c), i)
            self.keys.setdefault(base_name(c), i)

    def __len__(self) -> int:
        return len(self.rows)

    def find(self, *names: str) -> int | None:
        """Index of the first column whose name (or name without unit) is one of `names`."""
        for n in names:
            i = self.keys.get(norm(n))
            if i is not None:
                return i
        return None

    def require(self, *names: str) -> int:
        """Like `find`, but a missing column is a BadInputError naming it."""
        i = self.find(*names)
        if i is None:
            raise BadInputError(
                f"missing column {names[0]!r} (the header has: {', '.join(self.columns)})",
                path=self.label, row=1,
                fix=f"export the file again from {self.app}; columns are read by header name")
        return i

    def strings(self, i: int) -> list[str]:
        return [r[i] for r in self.rows]

    def floats(self, i: int | None) -> NDArray[np.float64]:
        """A column as float64 (NaN where empty or unreadable; all NaN if `i` is None)."""
        if i is None:
            return np.full(len(self.rows), np.nan)
        vals = self.strings(i)
        if self.decimal_comma:
            vals = [v.replace(",", ".") for v in vals]
        return parse_floats(vals)

    def times_ns(self, i: int) -> NDArray[np.float64]:
        """A column of integer UNIX nanoseconds as float64 seconds (NaN where unreadable)."""
        return ns_to_s(self.strings(i))


def parse_csv(text: str, label: str, app: str = "the app") -> Table:
    """A CSV text (delimiter ',', ';' or tab, from the header) as a Table.

    Blank lines are skipped; rows with a different number of fields than the header (a truncated
    file) are dropped and counted in `bad_field_count`.
    """
    lines = text.splitlines()
    first = next((ln for ln in lines if ln.strip()), "")
    delim = max((",", ";", "\t"), key=first.count)
    try:
        reader = csv.reader(io.StringIO(text, newline=""), delimiter=delim)
        header: list[str] | None = None
        rows: list[list[str]] = []
        numbers: list[int] = []
        bad = 0
        for row in reader:
            if not row or all(not c.strip() for c in row):
                continue
            if header is None:
                header = [c.strip() for c in row]
                continue
            if len(row) != len(header):
                bad += 1
                continue
            rows.append(row)
            numbers.append(reader.line_num)
    except csv.Error as e:
        raise BadInputError(f"malformed CSV ({e})", path=label, row=reader.line_num,
                            fix=f"export the file again from {app}") from e
    if header is None:
        raise BadInputError("the file is empty", path=label, fix="export the log again")
    dec_comma = delim != "," and any("," in c for c in (rows[0] if rows else []))
    return Table(label, header, rows, numbers, app=app, bad_field_count=bad,
                 decimal_comma=dec_comma)


def parse_floats(values: Sequence[str]) -> NDArray[np.float64]:
    """Strings as float64; NaN where a value is empty or not a number."""
    try:
        return np.array(values, dtype=np.float64).reshape(len(values))
    except (ValueError, TypeError):
        pass
    out = np.empty(len(values))
    for i, v in enumerate(values):
        try:
            out[i] = float(v)
        except (ValueError, TypeError):
            out[i] = np.nan
    return out


def ns_to_s(values: Sequence[str]) -> NDArray[np.float64]:
    """Integer nanosecond strings as float64 seconds, without losing precision on the way.

    int64 ns are split into whole seconds and a remainder so the float64 result is the value
    nearest the exact time (float64 itself resolves ~0.2 us at 2020s epoch seconds).
    """
    n = len(values)
    ok = np.ones(n, dtype=bool)
    try:
        ns = np.array(values, dtype=np.int64).reshape(n)
    except (ValueError, TypeError, OverflowError):
        ns = np.zeros(n, dtype=np.int64)
        for i, v in enumerate(values):
            iv: int | None
            try:
                iv = int(v)
            except ValueError:
                try:
                    d = Decimal(v.strip())  # e.g. "1.7e18"; huge exponents are refused
                    iv = int(d.to_integral_value()) if d.is_finite() and d.adjusted() < 19 \
                        else None
                except (InvalidOperation, AttributeError):
                    iv = None
            except TypeError:
                iv = None
            if iv is None or not -(2**62) < iv < 2**62:
                ok[i] = False
            else:
                ns[i] = iv
    whole, rest = np.divmod(ns, 1_000_000_000)
    t = whole.astype(np.float64) + rest.astype(np.float64) * 1e-9
    t[~ok] = np.nan
    return t


def s_to_ns(t_s: NDArray[np.float64]) -> NDArray[np.int64]:
    """float64 seconds as int64 nanoseconds (the inverse of `ns_to_s`, exact to the float)."""
    t = np.asarray(t_s, dtype=np.float64)
    whole = np.floor(t)
    rest = np.rint((t - whole) * 1e9).astype(np.int64)  # t - floor(t) is exact in float64
    return whole.astype(np.int64) * 1_000_000_000 + rest
