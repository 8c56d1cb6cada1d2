"""GoPro GPMF telemetry inside an MP4, first level: the MP4 boxes and the GPMF KLV items of each
payload, as data chunks (one data key of one payload) in stored channels, SCAL applied.

Written from GoPro's public GPMF description (the KLV format as GoPro's gpmf-parser README
describes it; no code of it is used); `pipeline.io.gpmf_telemetry` joins the chunks into
streams and `pipeline.io.gpmf` makes a SensorLog of them.

Container (ISO BMFF, pure Python + struct).  The telemetry is the MP4 track whose handler is
'meta' and whose sample description is 'gpmd'.  Its sample tables give each GPMF payload
(``stsz`` sizes, ``stco``/``co64`` chunk offsets, ``stsc`` sample-to-chunk) and its span of
media time (``stts`` durations over the ``mdhd`` timescale; typically one payload per ~1 s).
Only ``moov`` and the payloads are read, so multi-GB recordings are not loaded whole.

GPMF.  A payload is a sequence of KLV items: a 4-character key, a 1-byte type, a 1-byte struct
size, a 2-byte big-endian repeat count, then struct size x repeat bytes of big-endian data padded
to 32 bits.  Type 0 nests items: ``DEVC`` (a device) holds ``STRM`` (streams); within a stream
the metadata keys (``STNM`` name, ``SIUN``/``UNIT`` units, ``SCAL`` divisor(s), ``TYPE``
struct layout of type '?', ``STMP`` microsecond time stamp of the first sample, ``TSMP`` total
samples so far, ``TMPC`` temperature, ``ORIN``/``ORIO``/``MTRX`` axis order, ``GPSF`` fix,
``GPSU`` UTC, ``GPSP`` DOP x 100) precede the data key they describe.  Read here: ACCL (m/s^2),
GYRO (rad/s), MAGN (uT), GRAV, CORI, IORI (quaternions), GPS5 and GPS9; every other key is
skipped.  Values are divided by SCAL (one divisor, or one per column).

Robustness.  An MP4 without ``moov`` (a recording not finalised), with damaged sample tables or
without a gpmd track, and a file whose payloads are all unreadable, raise a one-line
`BadInputError` naming the file and the fix; a single corrupt payload or one past the end of a
cut file is skipped and counted; unknown keys are skipped.
"""

from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import BadInputError
from pipeline.io.screening import Rejects

__all__ = [
    "DATA_KEYS",
    "Chunk",
    "Payload",
    "camera_from_stored",
    "gpmf_error",
    "has_gpmf_track",
    "is_mp4",
    "read_chunks",
]

logger = logging.getLogger(__name__)

#: the data keys read; every other key is skipped
DATA_KEYS = ("ACCL", "GYRO", "MAGN", "GRAV", "CORI", "IORI", "GPS5", "GPS9")
#: refuse a 'moov' box larger than this (bytes; a GoPro's is a few MB even for hours)
MAX_MOOV_BYTES = 512 * 1024**2
#: refuse a single GPMF payload larger than this (bytes; GoPro's are ~5-50 kB)
MAX_PAYLOAD_BYTES = 64 * 1024**2
MAX_NESTING = 8
#: first box types of an ISO BMFF / QuickTime file
_MP4_FIRST_BOXES = frozenset({b"ftyp", b"moov", b"mdat", b"free", b"skip", b"wide", b"pnot"})
_GPMF_FIX = ("record again with the GoPro (or copy the original .MP4 from its SD card); delete"
             " or move the file out of sensors/ to go on without it")

# GPMF type character -> numpy dtype and the divisor of fixed-point types (q: Q15.16, Q: Q31.32)
_NUMERIC = {"b": (">i1", 1.0), "B": (">u1", 1.0), "s": (">i2", 1.0), "S": (">u2", 1.0),
            "l": (">i4", 1.0), "L": (">u4", 1.0), "f": (">f4", 1.0), "d": (">f8", 1.0),
            "j": (">i8", 1.0), "J": (">u8", 1.0), "q": (">i4", 65536.0),
            "Q": (">i8", 2.0**32)}
_TYPE_SIZE = {"b": 1, "B": 1, "c": 1, "s": 2, "S": 2, "l": 4, "L": 4, "f": 4, "q": 4, "F": 4,
              "d": 8, "j": 8, "J": 8, "Q": 8, "G": 16, "U": 16}


@dataclass(frozen=True)
class Payload:
    """One GPMF payload: an MP4 sample of the gpmd track."""

    index: int
    offset: int  # byte offset in the file
    size: int  # bytes
    t0_s: float  # media time span [t0, t1), s
    t1_s: float


class _Corrupt(Exception):
    """A structural problem inside one GPMF payload (the payload is skipped)."""


def gpmf_error(label: str, message: str, fix: str = _GPMF_FIX) -> BadInputError:
    """The error for a GoPro file that cannot be used (to be raised); `fix` defaults to "record
    again or move the file out of sensors/"."""
    return BadInputError(message, path=label, fix=fix)


_err = gpmf_error  # the short name used below


# ----------------------------------------------------------------------------- MP4 container
def is_mp4(path: str | Path) -> bool:
    """True if the file starts like an ISO BMFF / QuickTime file (by content, not name)."""
    try:
        with Path(path).open("rb") as f:
            head = f.read(12)
    except OSError:
        return False
    if len(head) < 8:
        return False
    size = struct.unpack(">I", head[:4])[0]
    return head[4:8] in _MP4_FIRST_BOXES and (size in (0, 1) or size >= 8)


def _boxes(buf: bytes, start: int, end: int, label: str) -> list[tuple[bytes, int, int]]:
    """Child boxes of buf[start:end]: (type, payload start, box end)."""
    out = []
    o = start
    while o + 8 <= end:
        size, typ = struct.unpack(">I4s", buf[o:o + 8])
        hdr = 8
        if size == 1:
            if o + 16 > end:
                raise _err(label, f"damaged MP4 box {typ!r} at byte {o}")
            size = struct.unpack(">Q", buf[o + 8:o + 16])[0]
            hdr = 16
        elif size == 0:
            size = end - o
        if size < hdr or o + size > end:
            raise _err(label, f"damaged MP4 box {typ!r} at byte {o} (size {size})")
        out.append((typ, o + hdr, o + size))
        o += size
    return out


def _child(buf: bytes, start: int, end: int, typ: bytes, label: str) -> tuple[int, int] | None:
    for t, s, e in _boxes(buf, start, end, label):
        if t == typ:
            return s, e
    return None


def _read_moov(f: BinaryIO, file_size: int, label: str) -> bytes:
    """The 'moov' box's payload, found by walking the top-level boxes with seeks."""
    o = 0
    while o + 8 <= file_size:
        f.seek(o)
        head = f.read(16)
        size, typ = struct.unpack(">I4s", head[:8])
        hdr = 8
        if size == 1:
            if len(head) < 16:
                break
            size = struct.unpack(">Q", head[8:16])[0]
            hdr = 16
        elif size == 0:
            size = file_size - o
        if size < hdr:
            raise _err(label, f"damaged MP4: box {typ!r} at byte {o} has size {size}")
        if typ == b"moov":
            if o + size > file_size:
                raise _err(label, "the MP4 is cut short inside its 'moov' box (truncated copy?)")
            if size > MAX_MOOV_BYTES:
                raise _err(label, f"the MP4's 'moov' box is implausibly large ({size} bytes)")
            f.seek(o + hdr)
            return f.read(size - hdr)
        if o + size > file_size:
            break  # a box cut short (an unfinished 'mdat'): no moov follows
        o += size
    raise _err(label, "no 'moov' box: the MP4 was not finalised (recording interrupted, or a"
               " truncated copy)", fix="recover it with GoPro Quik or a repair tool such as"
               " untrunc, or move it out of sensors/")


def _u32s(buf: bytes, at: int, n: int, end: int, label: str, what: str) -> NDArray[np.int64]:
    if n < 0 or at + 4 * n > end:
        raise _err(label, f"damaged MP4 sample table '{what}' ({n} entries do not fit)")
    return np.frombuffer(buf, dtype=">u4", count=n, offset=at).astype(np.int64)


def _gpmd_track(moov: bytes, label: str) -> tuple[int, int, int] | None:
    """(stbl payload start, stbl end, mdhd timescale) of the first 'meta' track with a 'gpmd'
    sample description, or None."""
    for typ, s, e in _boxes(moov, 0, len(moov), label):
        if typ != b"trak":
            continue
        mdia = _child(moov, s, e, b"mdia", label)
        if mdia is None:
            continue
        hdlr = _child(moov, *mdia, b"hdlr", label)
        minf = _child(moov, *mdia, b"minf", label)
        if hdlr is None or minf is None or moov[hdlr[0] + 8:hdlr[0] + 12] != b"meta":
            continue
        stbl = _child(moov, *minf, b"stbl", label)
        stsd = None if stbl is None else _child(moov, *stbl, b"stsd", label)
        if stbl is None or stsd is None or moov[stsd[0] + 12:stsd[0] + 16] != b"gpmd":
            continue
        mdhd = _child(moov, *mdia, b"mdhd", label)
        if mdhd is None:
            raise _err(label, "damaged MP4: the gpmd track has no 'mdhd' box")
        ms = mdhd[0]
        at = ms + (20 if moov[ms] == 1 else 12)
        if at + 4 > mdhd[1]:
            raise _err(label, "damaged MP4: the gpmd track's 'mdhd' box is cut short")
        timescale = struct.unpack(">I", moov[at:at + 4])[0]
        if timescale == 0:
            raise _err(label, "damaged MP4: the gpmd track's timescale is 0")
        return stbl[0], stbl[1], timescale
    return None


def has_gpmf_track(path: str | Path) -> bool:
    """True if the file is an MP4 whose moov has a GoPro GPMF ('gpmd') metadata track."""
    if not is_mp4(path):
        return False
    try:
        p = Path(path)
        with p.open("rb") as f:
            moov = _read_moov(f, p.stat().st_size, str(path))
        return _gpmd_track(moov, str(path)) is not None
    except (OSError, BadInputError):
        return False


def _payloads(moov: bytes, label: str, file_size: int) -> list[Payload]:
    """Every payload of the gpmd track, from its sample tables."""
    track = _gpmd_track(moov, label)
    if track is None:
        raise _err(label, "an MP4 without a GoPro GPMF telemetry track (no 'meta' track with a"
                   " 'gpmd' sample description)", fix="fusemap reads GoPro telemetry from the"
                   " camera's own .MP4; move other videos out of sensors/ (frames go in video/)")
    s, e, timescale = track
    tables = {t: (bs, be) for t, bs, be in _boxes(moov, s, e, label)}
    for need in (b"stsz", b"stsc", b"stts"):
        if need not in tables:
            raise _err(label, f"damaged MP4: the gpmd track has no '{need.decode()}' table")
    # sizes
    bs, be = tables[b"stsz"]
    if be - bs < 12:
        raise _err(label, "damaged MP4 sample table 'stsz'")
    fixed, n = struct.unpack(">II", moov[bs + 4:bs + 12])
    if fixed and n > file_size // 8:  # a payload has at least one 8-byte KLV header
        raise _err(label, f"damaged MP4 sample table 'stsz' ({n} payloads of {fixed} bytes)")
    sizes = (np.full(n, fixed, dtype=np.int64) if fixed
             else _u32s(moov, bs + 12, n, be, label, "stsz"))
    # chunk offsets
    if b"stco" in tables:
        bs, be = tables[b"stco"]
        n_chunks = struct.unpack(">I", moov[bs + 4:bs + 8])[0] if be - bs >= 8 else -1
        offsets = _u32s(moov, bs + 8, n_chunks, be, label, "stco")
    elif b"co64" in tables:
        bs, be = tables[b"co64"]
        n_chunks = struct.unpack(">I", moov[bs + 4:bs + 8])[0] if be - bs >= 8 else -1
        if n_chunks < 0 or bs + 8 + 8 * n_chunks > be:
            raise _err(label, "damaged MP4 sample table 'co64'")
        offsets = np.frombuffer(moov, dtype=">u8", count=n_chunks,
                                offset=bs + 8).astype(np.int64)
    else:
        raise _err(label, "damaged MP4: the gpmd track has no 'stco'/'co64' table")
    # samples per chunk
    bs, be = tables[b"stsc"]
    n_stsc = struct.unpack(">I", moov[bs + 4:bs + 8])[0] if be - bs >= 8 else -1
    stsc = _u32s(moov, bs + 8, 3 * n_stsc, be, label, "stsc").reshape(-1, 3)
    per_chunk = np.zeros(offsets.size, dtype=np.int64)
    for i, (first, spc, _) in enumerate(stsc):
        last = int(stsc[i + 1, 0]) - 1 if i + 1 < len(stsc) else offsets.size
        if first < 1 or last < first - 1 or last > offsets.size:
            raise _err(label, "damaged MP4 sample table 'stsc' (chunk numbers out of order)")
        per_chunk[first - 1:last] = spc
    if int(per_chunk.sum()) < n:
        raise _err(label, f"damaged MP4 sample tables: {n} payloads but chunks for"
                   f" {int(per_chunk.sum())}")
    # media times
    bs, be = tables[b"stts"]
    n_stts = struct.unpack(">I", moov[bs + 4:bs + 8])[0] if be - bs >= 8 else -1
    stts = _u32s(moov, bs + 8, 2 * n_stts, be, label, "stts").reshape(-1, 2)
    if int(stts[:, 0].sum()) < n:
        raise _err(label, f"damaged MP4 sample table 'stts': durations for"
                   f" {int(stts[:, 0].sum())} of {n} payloads")
    runs, need = [], n
    for count, delta in stts:
        take = min(int(count), need)
        runs.append(np.full(take, int(delta), dtype=np.int64))
        need -= take
        if need == 0:
            break
    durations = np.concatenate(runs) if runs else np.zeros(0, dtype=np.int64)
    edges = np.concatenate([[0], np.cumsum(durations)]) / float(timescale)
    out: list[Payload] = []
    k = 0
    for c in range(offsets.size):
        off = int(offsets[c])
        for _ in range(int(per_chunk[c])):
            if k == n:
                break
            out.append(Payload(k, off, int(sizes[k]), float(edges[k]), float(edges[k + 1])))
            off += int(sizes[k])
            k += 1
    return out


def _firmware(moov: bytes, label: str) -> str:
    udta = _child(moov, 0, len(moov), b"udta", label)
    if udta is None:
        return ""
    firm = _child(moov, *udta, b"FIRM", label)
    if firm is None:
        return ""
    return moov[firm[0]:firm[1]].split(b"\0", 1)[0].decode("latin-1").strip()


# ----------------------------------------------------------------------------- GPMF KLV
@dataclass
class _Klv:
    key: str
    type: str  # "\0" nests
    size: int  # struct size, bytes
    repeat: int
    data: bytes
    children: list[_Klv]


def _parse_klv(buf: bytes, start: int, end: int, depth: int = 0) -> list[_Klv]:
    """The KLV items of buf[start:end]; _Corrupt if a size runs past the end."""
    out: list[_Klv] = []
    o = start
    while o < end:
        if end - o < 8:
            if buf[o:end].strip(b"\0"):
                raise _Corrupt(f"{end - o} stray bytes at the end")
            break
        key = buf[o:o + 4]
        if key == b"\0\0\0\0":  # zero padding to the end of the payload
            if buf[o:end].strip(b"\0"):
                raise _Corrupt(f"a null key followed by data at byte {o}")
            break
        if not all(0x20 < c < 0x7F for c in key):
            raise _Corrupt(f"not a GPMF key ({key!r}) at byte {o}")
        typ, size = chr(buf[o + 4]), buf[o + 5]
        repeat = (buf[o + 6] << 8) | buf[o + 7]
        n = size * repeat
        body = o + 8
        if body + n > end:
            raise _Corrupt(f"{key.decode()} claims {n} bytes, {end - body} left")
        if typ == "\0":
            if depth >= MAX_NESTING:
                raise _Corrupt("nested too deeply")
            kids = _parse_klv(buf, body, body + n, depth + 1)
            out.append(_Klv(key.decode(), typ, size, repeat, b"", kids))
        else:
            out.append(_Klv(key.decode(), typ, size, repeat, buf[body:body + n], []))
        o = body + ((n + 3) & ~3)
    return out


def _text(k: _Klv) -> str:
    return k.data.decode("latin-1").replace("\0", "").strip()


def _texts(k: _Klv) -> list[str]:
    """A 'c' item of struct size s as `repeat` strings of s characters (e.g. UNIT)."""
    s = max(k.size, 1)
    return [k.data[i:i + s].decode("latin-1").replace("\0", "").strip()
            for i in range(0, len(k.data), s)]


def _type_fields(spec: str) -> list[str]:
    """A TYPE string ("lllllllSS", "f[3]L") as one type character per field."""
    out: list[str] = []
    i = 0
    while i < len(spec):
        ch = spec[i]
        if ch not in _TYPE_SIZE:
            raise _Corrupt(f"unknown type {ch!r} in TYPE {spec!r}")
        i += 1
        count = 1
        if i < len(spec) and spec[i] == "[":
            j = spec.find("]", i)
            if j < 0 or not spec[i + 1:j].isdigit():
                raise _Corrupt(f"bad TYPE {spec!r}")
            count, i = int(spec[i + 1:j]), j + 1
        out.extend(ch * count)
    return out


def _numbers(k: _Klv, type_spec: str | None) -> NDArray[np.float64] | None:
    """A numeric item as (repeat, columns) float64; None if it is not numeric."""
    if k.type in _NUMERIC:
        dt, div = _NUMERIC[k.type]
        item = np.dtype(dt).itemsize
        if k.size % item:
            raise _Corrupt(f"{k.key}: struct size {k.size} is not a multiple of {item}")
        cols = k.size // item
        if cols == 0:
            return None
        arr = np.frombuffer(k.data, dtype=dt).astype(np.float64).reshape(k.repeat, cols)
        return arr / div if div != 1.0 else arr
    if k.type == "?" and type_spec:
        fields = _type_fields(type_spec)
        if any(f not in _NUMERIC for f in fields):
            return None
        dtype = np.dtype([(f"f{i}", _NUMERIC[f][0]) for i, f in enumerate(fields)])
        if dtype.itemsize != k.size:
            raise _Corrupt(f"{k.key}: TYPE {type_spec!r} is {dtype.itemsize} bytes, the struct"
                           f" {k.size}")
        rec = np.frombuffer(k.data, dtype=dtype, count=k.repeat)
        cols_out = [rec[f"f{i}"].astype(np.float64) / _NUMERIC[f][1]
                    for i, f in enumerate(fields)]
        return np.column_stack(cols_out).reshape(k.repeat, len(fields))
    return None


@dataclass
class Chunk:
    """One data key in one payload."""

    key: str
    device_id: str
    device: str
    payload: int
    values: NDArray[np.float64]
    stmp_s: float | None
    meta: dict[str, str]
    numbers: dict[str, float]


_META_TEXT = ("STNM", "SIUN", "ORIN", "ORIO", "GPSU", "TYPE")


def _payload_chunks(items: list[_Klv], payload: int) -> list[Chunk]:
    """The data chunks of one payload's KLV tree (DEVC > STRM > keys)."""
    out: list[Chunk] = []
    for dev in items:
        if dev.key != "DEVC" or dev.type != "\0":
            continue
        dvid, dvnm = "", ""
        for k in dev.children:
            if k.key == "DVID" and k.type in ("F", "c"):
                dvid = _text(k)
            elif k.key == "DVID":
                v = _numbers(k, None)
                dvid = "" if v is None or v.size == 0 else str(int(v.ravel()[0]))
            elif k.key == "DVNM" and k.type == "c":
                dvnm = _text(k)
        for strm in dev.children:
            if strm.key != "STRM" or strm.type != "\0":
                continue
            meta: dict[str, str] = {}
            nums: dict[str, float] = {}
            scal: NDArray[np.float64] | None = None
            stmp: float | None = None
            for k in strm.children:
                if k.key in _META_TEXT and k.type in ("c", "U"):
                    meta[k.key] = _text(k)
                elif k.key == "UNIT" and k.type == "c":
                    meta["UNIT"] = ",".join(_texts(k))
                elif k.key == "SCAL":
                    s = _numbers(k, None)
                    scal = None if s is None else s.ravel()
                elif k.key == "STMP":
                    s = _numbers(k, None)
                    stmp = None if s is None or s.size == 0 else float(s.ravel()[0]) * 1e-6
                    if stmp is not None and not math.isfinite(stmp):
                        stmp = None
                elif k.key in ("GPSF", "GPSP", "TMPC"):
                    s = _numbers(k, None)
                    if s is not None and s.size:
                        nums[k.key] = float(s.ravel()[0])
                elif k.key in DATA_KEYS and k.repeat > 0:
                    if "ORIN" in meta:
                        try:
                            camera_from_stored(meta["ORIN"])
                        except ValueError as e:
                            raise _Corrupt(f"{k.key}: {e}") from e
                    v = _numbers(k, meta.get("TYPE"))
                    if v is None:
                        continue
                    if scal is not None:
                        if scal.size == 1:
                            v = v / scal[0] if scal[0] != 0 else v
                        elif scal.size == v.shape[1]:
                            v = v / np.where(scal == 0, 1.0, scal)
                        else:
                            raise _Corrupt(f"{k.key}: {scal.size} SCAL values for"
                                           f" {v.shape[1]} columns")
                    out.append(Chunk(k.key, dvid, dvnm, payload, v, stmp, dict(meta),
                                      dict(nums)))
                # any other key (TSMP, MTRX, EMPT, SHUT, WBAL, ...) is skipped
    return out


def camera_from_stored(orin: str) -> NDArray[np.float64]:
    """The 3x3 matrix taking stored channels to GoPro camera axes (X, Y, Z) for an ORIN-style
    string: character i names the camera axis of channel i, lower case = negated."""
    if len(orin) != 3 or sorted(orin.upper()) != ["X", "Y", "Z"]:
        raise ValueError(f"not an axis order: {orin!r}")
    m = np.zeros((3, 3))
    for i, ch in enumerate(orin):
        m["XYZ".index(ch.upper()), i] = 1.0 if ch.isupper() else -1.0
    return m


# ----------------------------------------------------------------------------- reading
def read_chunks(path: str | Path, label: str
                ) -> tuple[list[Payload], list[Chunk], str, Rejects]:
    """(payloads, data chunks, firmware, skipped payloads) of a GoPro MP4, read by seeks.

    Raises
    ------
    BadInputError : not a finalised MP4, damaged sample tables, no gpmd track, or no readable
        payload; the message names the file and the fix
    """
    p = Path(path)
    try:
        size = p.stat().st_size
        f = p.open("rb")
    except OSError as e:
        raise BadInputError(f"cannot read the file ({e.strerror or e})", path=label,
                            fix="check that it exists and is readable") from e
    rej = Rejects()
    chunks: list[Chunk] = []
    with f:
        try:
            moov = _read_moov(f, size, label)
            payloads = _payloads(moov, label, size)
            firmware = _firmware(moov, label)
        except (struct.error, IndexError, ValueError) as e:
            raise _err(label, f"damaged MP4 structure ({e})") from e
        n_ok = 0
        for pl in payloads:
            if pl.size > MAX_PAYLOAD_BYTES:
                rej.add(label, "GPMF payload implausibly large, skipped", 1)
                continue
            if pl.offset + pl.size > size:
                rej.add(label, "GPMF payload beyond the end of the file (truncated), skipped", 1)
                continue
            f.seek(pl.offset)
            buf = f.read(pl.size)
            try:
                got = _payload_chunks(_parse_klv(buf, 0, len(buf)), pl.index)
            except (_Corrupt, ValueError, struct.error) as e:
                logger.debug("%s: payload %d: %s", label, pl.index, e)
                rej.add(label, "corrupt GPMF payload, skipped", 1)
                continue
            n_ok += 1
            chunks.extend(got)
    if not payloads:
        raise _err(label, "the GoPro telemetry track has no payloads")
    if n_ok == 0:
        raise _err(label, f"none of the {len(payloads)} GPMF telemetry payloads is readable"
                   f" ({rej.about(label)})")
    return payloads, chunks, firmware, rej
