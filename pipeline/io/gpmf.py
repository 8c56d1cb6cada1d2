"""GoPro GPMF telemetry inside an MP4: a reader written from GoPro's public GPMF description.

Sources: the KLV format as GoPro's gpmf-parser README describes it (no code of it is used) and the
real file ``max-heromode.mp4`` (GoPro MAX, firmware H19.03.01.30.00) with an independent
decoding of it, ``reference_decoding/*.csv``, as a cross-check.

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

Time.  Each stream's samples are spread linearly between its payload's ``STMP`` and the next
payload's (the last payload, and one before a skipped payload, take the median spacing of the
others: the reference decoding instead stretches the MAX file's last payload, 0.533 s of
media, over ~1 s); without ``STMP`` in every payload of the streams used (HERO5), over each
payload's MP4 media time span instead.  ``GPSU``
(``yymmddhhmmss.sss``) is taken as the UTC time of the first GPS sample of its payload; UTC =
clock + offset, the offset the median over the payloads with a fix (``GPSF`` >= 2) after
dropping those more than 0.5 s off (the first payload's GPSU is often stale: 14.000 then
16.470 s on the MAX file, whose later payloads agree to +-30 ms, a GPS sample interval).
Recordings of 5 min or more fit a clock rate as well.  GPS9 (HERO11+) carries a UTC time per
sample, used directly.  Without any fix the streams keep camera-clock seconds and
``time_is_utc`` is False, as the other readers do for relative time.

Frames, verified on the MAX file.  ``ORIN`` names the camera axis of each stored channel,
lower case = negated ("XzY": channel 0 = X, 1 = -Z, 2 = Y; consistent with the file's ``ORIO``
"ZXY" and ``MTRX`` [[0,-1,0],[1,0,0],[0,0,1]], output = MTRX x input).  GoPro's camera axes are
then X = left, Y = back (toward the viewer), Z = up, as the evidence shows:

* at rest the stored ACCL reads (0.8, -9.9, 1.3) m/s^2, so channel 1 (= -Z) points down and the
  accelerometer gives the specific force (+g up), like a phone's;
* in the walk's final right turn (the video pans right: image content moves left) GYRO channel
  1 reads +1.6 rad/s: a right-hand rotation about down, i.e. channel 1 = down, consistent with
  the accelerometer; the stabilised image's rotation between frames 304 and 314 (homography,
  camera axes right/down/forward) is (-0.08, +0.19, +0.06) rad and CORI x IORI (the camera's
  rotation composed with the stabiliser's; the video is HyperSmooth-stabilised) over the same
  frames, mapped to those axes by the channel mapping found here, is (-0.18, +0.28, +0.08):
  every axis agrees in sign (channel 0 = left, channel 2 = back; the sizes differ as the wide
  lens was modelled as a pinhole);
* the camera looks slightly down in the video (the sidewalk's vanishing point is ~55 px above
  the image centre) and the specific force has +1.3 m/s^2 on channel 2 (= back): tilted lens
  down, the up vector leans toward the back, as it must.

fusemap's device frame is Android's, the camera held like a phone in portrait with its lens
looking away from the viewer: x = right = -X, y = up = Z, z = toward the viewer = Y
(``DEVICE_FROM_CAMERA``, a proper rotation).  On the MAX that makes device = (-c0, -c1, +c2)
of the stored ACCL/GYRO channels, and the walk's first second reads (-0.55, 9.62, 1.37) m/s^2:
gravity along device +y, 9 deg off it toward +z from the downward look.  GRAV (a unit vector
toward up, like Android's gravity sensor) and CORI are stored in the axis order X, Z, Y (found
on the MAX: GRAV = (c0, -c1, c2) / |a| of the stored ACCL channels' 1 s means within 0.5-3.5
deg; CORI's rates = (g0, -g1, g2) of the GYRO channels): device = (-g0, g1, g2).  The GRAV
mapping is checked against the accelerometer on every file; a camera that disagrees gets no
gravity stream.
Without ORIN (HERO5-7) the axis order documented by GoPro is assumed (HERO5 "ZXY", HERO6/7
"YxZ") and noted in the metadata.

Orientation.  CORI is the camera's orientation relative to its own pose at the start of the
capture (the first sample is ~identity), integrated from the gyroscope: its world frame is
neither levelled nor north-referenced, so it is not the ``world_from_device`` (ENU / magnetic
north) that ``SensorLog.orientation_wxyz`` means and that the fusion turns into compass
headings.  It is left None there; `read_telemetry` returns CORI (and IORI, the stabiliser's
rotation of the image) as stored, and `cori_world0_from_device` converts CORI to quaternions of
world0_from_device in fusemap's device frame, world0 = the device frame at the capture's start:
(w, x, y, z) -> (w, -x, y, z), the one of the 96 signed-permutation / conjugate readings that
matches the gyroscope integrated here (within 1.2 deg over the walk's 19 deg of rotation; the
next best is 12 deg off).

Height.  GoPro's GPMF documentation gives GPS5's altitude as WGS 84; older cameras are said to
have written heights above mean sea level, which the file itself does not tell.  The MAX file
reads -23 m in Carlsbad (CA), ~1-2 km from the coast, where the geoid lies ~35 m below the
ellipsoid: as an MSL height that would be 23 m below sea level on dry land, as an ellipsoidal
one it is ~12 m above sea level, plausible there.  So GPS5 altitude is taken as WGS84
ellipsoidal height (noted in the metadata; an MSL camera would be off by the geoid height,
-35..+65 m worldwide); a 2D fix (GPSF 2) has no valid altitude and gets NaN.

Accuracy.  GPSP is a DOP x 100; the horizontal accuracy is DOP x 5 m (the UERE-like factor the
NMEA and GPX readers use, `sensorlog.HDOP_TO_ACCURACY_M`; 3-5 m is usual for a consumer receiver),
the vertical accuracy unknown (NaN).  Fixes with GPSF < 2 (no lock) are skipped and counted.

Magnetometer.  MAGN is used only when its median |B| is within the Earth's field (15..100 uT).
The MAX's MAGN has 4 channels (the 4th undocumented, ~6840, dropped), no ORIN and a median
|B| of ~520 uT, ten times the Earth's ~46 uT there; during the final ~25 deg turn it changes by
~13 uT, about what the Earth's ~24 uT horizontal field turning by that much gives: a real field
under a ~500 uT hard-iron offset.  Uncalibrated, it would give wrong compass headings, so the
SensorLog has no magnetometer (`read_telemetry` still has MAGN).

Robustness.  An MP4 without ``moov`` (a recording not finalised), with damaged sample tables or
without a gpmd track, and a file whose payloads are all unreadable, raise a one-line
`BadInputError` naming the file and the fix; a single corrupt payload or one past the end of a
cut file is skipped and counted in ``SensorLog.rejected``; unknown keys are skipped.
"""

from __future__ import annotations

import logging
import math
import struct
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray

from pipeline.errors import BadInputError
from pipeline.io.sensorlog import (
    G0_M_S2,
    HDOP_TO_ACCURACY_M,
    GnssFixes,
    SensorLog,
    Vector3Stream,
    _check_gravity,
    _finish,
    _fixes,
    _Rejects,
    _vector,
)

__all__ = [
    "DEVICE_FROM_CAMERA",
    "GpmfStream",
    "GpmfTelemetry",
    "Payload",
    "camera_from_stored",
    "cori_world0_from_device",
    "has_gpmf_track",
    "is_mp4",
    "read_gpmf_log",
    "read_telemetry",
]

logger = logging.getLogger(__name__)

FORMAT = "gopro-gpmf"
#: fusemap device axes (rows: x right, y up, z toward the viewer) in GoPro camera axes (X left,
#: Y back, Z up): x = -X, y = Z, z = Y
DEVICE_FROM_CAMERA = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
#: axis order of GRAV and CORI in camera axes (found on the GoPro MAX, see the module docstring)
GRAV_CORI_ORDER = "XZY"
#: stored axis order (ORIN) documented by GoPro for cameras that do not write ORIN
DOCUMENTED_ORIN = (("hero5", "ZXY"), ("hero6", "YxZ"), ("hero7", "YxZ"))
#: the data keys read; every other key is skipped
DATA_KEYS = ("ACCL", "GYRO", "MAGN", "GRAV", "CORI", "IORI", "GPS5", "GPS9")
#: a GPSU more than this far (s) from the median payload offset is stale and not used
UTC_OUTLIER_S = 0.5
#: recordings whose fixes span this long (s) fit a clock rate too, accepted within RATE_LIMIT
RATE_FIT_MIN_SPAN_S = 300.0
RATE_LIMIT = 1e-3
#: the Earth's field is 22-67 uT everywhere; a MAGN whose median |B| is outside this is raw
EARTH_FIELD_UT = (15.0, 100.0)
#: the GRAV stream must agree with the accelerometer's mean direction within this angle (deg)
GRAV_CHECK_DEG = 15.0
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


# ----------------------------------------------------------------------------- data model
@dataclass(frozen=True)
class Payload:
    """One GPMF payload: an MP4 sample of the gpmd track."""

    index: int
    offset: int  # byte offset in the file
    size: int  # bytes
    t0_s: float  # media time span [t0, t1), s
    t1_s: float


@dataclass
class GpmfStream:
    """One data key (ACCL, GPS5, ...) over the whole file, as stored (channel order, SCAL
    applied)."""

    key: str
    name: str  # STNM
    t_s: NDArray[np.float64]  # (n,) clock seconds (see GpmfTelemetry.clock)
    values: NDArray[np.float64]  # (n, k)
    payload: NDArray[np.int64]  # (n,) payload index of each sample
    units: str = ""  # SIUN or UNIT
    orin: str = ""  # ORIN as stored ("" if absent)
    #: per-sample copies of per-payload keys: "GPSF" fix, "GPSP" DOP x 100, "TMPC" deg C
    per_sample: dict[str, NDArray[np.float64]] = field(default_factory=dict)
    gpsu: list[str] = field(default_factory=list)  # per payload with this stream: GPSU text
    device: str = ""  # DVNM of the device that wrote it

    def __len__(self) -> int:
        return int(self.t_s.size)


@dataclass
class GpmfTelemetry:
    """Every stream `read_telemetry` decoded from one file."""

    source: str
    payloads: list[Payload]
    streams: dict[str, GpmfStream]
    clock: str  # "STMP" (camera microsecond clock) or "media" (MP4 media time)
    stmp_minus_media_s: float  # media time = clock time - this (0 with the media clock)
    utc_offset_s: float | None  # UTC unix seconds = clock * utc_rate + utc_offset_s
    utc_rate: float = 1.0
    utc_fit: dict[str, float] = field(default_factory=dict)  # payloads used, spread, ...
    device: str = ""
    firmware: str = ""
    rejected: dict[str, int] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)

    def to_utc(self, t_s: NDArray[np.float64]) -> NDArray[np.float64]:
        """Clock seconds as UTC unix seconds (unchanged if there is no UTC)."""
        if self.utc_offset_s is None:
            return np.asarray(t_s, dtype=np.float64)
        return np.asarray(t_s, dtype=np.float64) * self.utc_rate + self.utc_offset_s


class _Corrupt(Exception):
    """A structural problem inside one GPMF payload (the payload is skipped)."""


def _err(label: str, message: str, fix: str = _GPMF_FIX) -> BadInputError:
    return BadInputError(message, path=label, fix=fix)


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
class _Chunk:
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


def _payload_chunks(items: list[_Klv], payload: int) -> list[_Chunk]:
    """The data chunks of one payload's KLV tree (DEVC > STRM > keys)."""
    out: list[_Chunk] = []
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
                    out.append(_Chunk(k.key, dvid, dvnm, payload, v, stmp, dict(meta),
                                      dict(nums)))
                # any other key (TSMP, MTRX, EMPT, SHUT, WBAL, ...) is skipped
    return out


# ----------------------------------------------------------------------------- time
def _spread(chunks: list[_Chunk], payloads: dict[int, Payload], clock: str
            ) -> NDArray[np.float64]:
    """Sample times of one stream's chunks (sorted by payload)."""
    parts: list[NDArray[np.float64]] = []
    if clock == "media":
        for c in chunks:
            p = payloads[c.payload]
            n = len(c.values)
            parts.append(p.t0_s + (p.t1_s - p.t0_s) * np.arange(n, dtype=np.float64) / n)
        return np.concatenate(parts) if parts else np.zeros(0)
    starts = [float(c.stmp_s) for c in chunks if c.stmp_s is not None]
    steps: list[float | None] = []
    for j, c in enumerate(chunks):
        nxt = chunks[j + 1] if j + 1 < len(chunks) else None
        if nxt is not None and nxt.payload == c.payload + 1:
            steps.append((starts[j + 1] - starts[j]) / len(c.values))
        else:
            steps.append(None)
    known = [s for s in steps if s is not None and s > 0]
    for j, c in enumerate(chunks):
        n = len(c.values)
        step = steps[j]
        if step is None or step <= 0:
            if known:
                step = float(np.median(known))
            else:
                p = payloads[c.payload]
                step = (p.t1_s - p.t0_s) / n
        parts.append(starts[j] + step * np.arange(n, dtype=np.float64))
    return np.concatenate(parts) if parts else np.zeros(0)


def _gpsu_unix(text: str) -> float | None:
    """GPSU "yymmddhhmmss.sss" (UTC) as unix seconds, or None."""
    s = text.strip()
    if len(s) < 12 or not s[:12].isdigit():
        return None
    try:
        base = datetime(2000 + int(s[0:2]), int(s[2:4]), int(s[4:6]), int(s[6:8]), int(s[8:10]),
                        tzinfo=UTC)
        sec = float(s[10:])
    except ValueError:
        return None
    if not 0.0 <= sec < 61.0:
        return None
    return base.timestamp() + sec


def _utc_fit(t: NDArray[np.float64], utc: NDArray[np.float64]
             ) -> tuple[float, float, dict[str, float]] | None:
    """(rate, offset, report) of utc = t * rate + offset, robust to stale GPSU values."""
    ok = np.isfinite(t) & np.isfinite(utc)
    t, utc = t[ok], utc[ok]
    if t.size == 0:
        return None
    d = utc - t
    med = float(np.median(d))
    inl = np.abs(d - med) < UTC_OUTLIER_S
    t, d = t[inl], d[inl]
    rate, offset = 1.0, float(np.mean(d))
    if t.size >= 10 and float(t.max() - t.min()) >= RATE_FIT_MIN_SPAN_S:
        slope, icpt = np.polyfit(t, d, 1)
        if abs(slope) < RATE_LIMIT:
            rate, offset = 1.0 + float(slope), float(icpt)
    resid = (t * rate + offset) - (t + d)
    return rate, offset, {"used": float(t.size), "stale_dropped": float((~inl).sum()),
                          "spread_s": float(np.max(np.abs(resid))) if resid.size else 0.0}


# ----------------------------------------------------------------------------- frames
def camera_from_stored(orin: str) -> NDArray[np.float64]:
    """The 3x3 matrix taking stored channels to GoPro camera axes (X, Y, Z) for an ORIN-style
    string: character i names the camera axis of channel i, lower case = negated."""
    if len(orin) != 3 or sorted(orin.upper()) != ["X", "Y", "Z"]:
        raise ValueError(f"not an axis order: {orin!r}")
    m = np.zeros((3, 3))
    for i, ch in enumerate(orin):
        m["XYZ".index(ch.upper()), i] = 1.0 if ch.isupper() else -1.0
    return m


def _orin_for(stream: GpmfStream, device: str, notes: dict[str, str]) -> str:
    if stream.orin:
        return stream.orin
    low = device.lower().replace(" ", "")
    for name, orin in DOCUMENTED_ORIN:
        if name in low:
            notes[f"gpmf {stream.key} axes"] = (f"no ORIN: GoPro's documented order {orin} for"
                                                f" {device} assumed")
            return orin
    notes[f"gpmf {stream.key} axes"] = f"no ORIN and unknown camera {device!r}: ZXY assumed"
    logger.warning("%s: %s has no ORIN and the camera %r is not known: axis order ZXY assumed",
                   stream.key, stream.key, device)
    return "ZXY"


def _to_device(values: NDArray[np.float64], order: str) -> NDArray[np.float64]:
    return values[:, :3] @ (DEVICE_FROM_CAMERA @ camera_from_stored(order)).T


def cori_world0_from_device(tel: GpmfTelemetry
                            ) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """CORI as (UTC or clock seconds, (n, 4) unit quaternions w, x, y, z of world0_from_device):
    device = fusemap's frame, world0 = the device frame at the start of the capture (not
    levelled, no north).  None if the file has no CORI."""
    c = tel.streams.get("CORI")
    if c is None or len(c) == 0 or c.values.shape[1] != 4:
        return None
    q = c.values * np.array([1.0, -1.0, 1.0, 1.0])
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    return tel.to_utc(c.t_s), q


# ----------------------------------------------------------------------------- reading
def read_telemetry(path: str | Path, label: str | None = None) -> GpmfTelemetry:
    """Decode every GPMF stream fusemap knows from a GoPro MP4, in stored axes.

    Raises
    ------
    BadInputError : not a finalised MP4, damaged sample tables, no gpmd track, or no readable
        payload; the message names the file and the fix
    """
    p = Path(path)
    label = str(path) if label is None else label
    try:
        size = p.stat().st_size
        f = p.open("rb")
    except OSError as e:
        raise BadInputError(f"cannot read the file ({e.strerror or e})", path=label,
                            fix="check that it exists and is readable") from e
    rej = _Rejects()
    chunks: list[_Chunk] = []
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
    by_payload = {pl.index: pl for pl in payloads}

    # one device per key: the one with the most samples (a camera on a Karma drone has two)
    per_key: dict[str, dict[str, list[_Chunk]]] = {}
    for c in chunks:
        per_key.setdefault(c.key, {}).setdefault(c.device_id, []).append(c)
    picked: dict[str, list[_Chunk]] = {}
    notes: dict[str, str] = {}
    for key, devs in per_key.items():
        best = max(devs, key=lambda d: sum(len(c.values) for c in devs[d]))
        picked[key] = sorted(devs[best], key=lambda c: c.payload)
        if len(devs) > 1:
            notes[f"gpmf {key}"] = f"{len(devs)} devices wrote {key}; device {best} used"
        first = picked[key][0]
        for c in list(picked[key]):  # a column count or axis order that changes is corrupt
            if c.values.shape[1] != first.values.shape[1]:
                rej.add(f"{label} [{key}]", "payload with a different column count, skipped",
                        len(c.values))
                picked[key].remove(c)
            elif c.meta.get("ORIN") != first.meta.get("ORIN"):
                rej.add(f"{label} [{key}]", "payload with a different ORIN, skipped",
                        len(c.values))
                picked[key].remove(c)

    def stmp_ok(cs: list[_Chunk]) -> bool:
        st = [c.stmp_s for c in cs]
        return all(s is not None for s in st) and bool(np.all(np.diff(
            np.array(st, dtype=float)) > 0))  # (None and NaN were dropped when read)

    clock = "STMP" if picked and all(stmp_ok(cs) for cs in picked.values()) else "media"
    stmp_minus_media = 0.0
    if clock == "STMP":
        # frame-locked streams (one sample per video frame) time the video best
        ref = next((picked[k] for k in ("CORI", "GRAV", "IORI") if k in picked), None)
        if ref is not None:
            diffs = [float(c.stmp_s or 0.0) - by_payload[c.payload].t0_s for c in ref]
        else:
            firsts: dict[int, float] = {}
            for cs in picked.values():
                for c in cs:
                    firsts[c.payload] = min(firsts.get(c.payload, math.inf), float(c.stmp_s or 0))
            diffs = [v - by_payload[k].t0_s for k, v in firsts.items()]
        stmp_minus_media = float(np.median(diffs))

    streams: dict[str, GpmfStream] = {}
    for key, cs in picked.items():
        if not cs:
            continue
        t = _spread(cs, by_payload, clock)
        vals = np.vstack([c.values for c in cs])
        pay = np.concatenate([np.full(len(c.values), c.payload, dtype=np.int64) for c in cs])
        per_sample = {}
        for nk in ("GPSF", "GPSP", "TMPC"):
            if any(nk in c.numbers for c in cs):
                per_sample[nk] = np.concatenate([np.full(len(c.values),
                                                         c.numbers.get(nk, np.nan))
                                                 for c in cs])
        first = cs[0]
        streams[key] = GpmfStream(
            key, first.meta.get("STNM", ""), t, vals, pay,
            units=first.meta.get("SIUN", first.meta.get("UNIT", "")),
            orin=first.meta.get("ORIN", ""), per_sample=per_sample,
            gpsu=[c.meta.get("GPSU", "") for c in cs], device=first.device)

    device = next((s.device for s in streams.values() if s.device), "")
    tel = GpmfTelemetry(label, payloads, streams, clock, stmp_minus_media, None,
                        device=device, firmware=firmware, rejected=dict(rej.counts), notes=notes)
    _fit_utc(tel, picked)
    return tel


def _fit_utc(tel: GpmfTelemetry, picked: dict[str, list[_Chunk]]) -> None:
    """UTC from GPS9's per-sample time, else from GPSU over the payloads with a fix."""
    t_pairs: list[float] = []
    u_pairs: list[float] = []
    source = ""
    g9 = tel.streams.get("GPS9")
    if g9 is not None and g9.values.shape[1] >= 9:
        fix = g9.values[:, 8]
        epoch = datetime(2000, 1, 1, tzinfo=UTC).timestamp()
        utc = epoch + g9.values[:, 5] * 86400.0 + g9.values[:, 6]
        ok = (fix >= 2) & (g9.values[:, 5] > 0)
        t_pairs, u_pairs = list(g9.t_s[ok]), list(utc[ok])
        source = "GPS9 per-sample time"
    if not t_pairs and "GPS5" in tel.streams:
        g5 = tel.streams["GPS5"]
        for c, text in zip(picked["GPS5"], g5.gpsu, strict=True):
            u = _gpsu_unix(text)
            if u is None or c.numbers.get("GPSF", 3.0) < 2:  # no GPSF: taken as a fix
                continue
            t_pairs.append(float(g5.t_s[np.flatnonzero(g5.payload == c.payload)[0]]))
            u_pairs.append(u)
        source = "GPSU of the payloads with a fix"
    fit = _utc_fit(np.array(t_pairs), np.array(u_pairs)) if t_pairs else None
    if fit is not None and not all(math.isfinite(x) for x in fit[:2]):
        fit = None
    if fit is None:
        tel.notes["gpmf time"] = ("no GPS fix: times are camera-clock seconds"
                                  f" ({tel.clock}), not UTC")
        return
    tel.utc_rate, tel.utc_offset_s, tel.utc_fit = fit
    tel.utc_fit["source_is_gps9"] = float(source.startswith("GPS9"))
    media0 = tel.to_utc(np.array([tel.stmp_minus_media_s]))[0]
    tel.notes["gpmf time"] = (
        f"UTC from {source}: {int(tel.utc_fit['used'])} used,"
        f" {int(tel.utc_fit['stale_dropped'])} stale dropped, spread"
        f" {tel.utc_fit['spread_s'] * 1000:.0f} ms; clock {tel.clock}")
    try:
        tel.notes["gpmf video start utc"] = (datetime.fromtimestamp(media0, tz=UTC)
                                             .isoformat(timespec="milliseconds"))
    except (OverflowError, OSError, ValueError):  # a clock far outside 1970..9999
        pass


def read_gpmf_log(path: str | Path, label: str | None = None) -> SensorLog:
    """A GoPro MP4's telemetry as a SensorLog (format "gopro-gpmf"), in fusemap's device
    frame and SI units; see the module docstring for frames, datum, accuracy and time.

    Raises
    ------
    BadInputError : the file cannot be used; the message names the file and the fix
    """
    label = str(path) if label is None else label
    tel = read_telemetry(path, label)
    rej = _Rejects()
    rej.counts.update(tel.rejected)
    meta: dict[str, str] = {"device": tel.device or "GoPro", "platform": "gopro"}
    if tel.firmware:
        meta["gopro firmware"] = tel.firmware
    meta.update(tel.notes)
    utc = tel.utc_offset_s is not None
    st = tel.streams

    def vec(key: str, name: str, order: str | None = None, factor: float = 1.0,
            optional: bool = False) -> Vector3Stream | None:
        """A stream in the device frame; an optional one (GRAV, MAGN) without a valid row is
        left out with a note, a main one (ACCL, GYRO) fails the file as in the other readers."""
        s = st.get(key)
        if s is None or len(s) == 0:
            return None
        if s.values.shape[1] < 3:
            rej.add(f"{label} [{key}]", "fewer than 3 columns, stream skipped", len(s))
            return None
        o = order if order is not None else _orin_for(s, tel.device, meta)
        xyz = _to_device(s.values, o) * factor
        try:
            return _vector(f"{label} [{key}]", name, tel.to_utc(s.t_s), xyz, rej, utc)
        except BadInputError as e:
            if not optional:
                raise
            meta[f"gpmf {key}"] = f"not used: {e.message}"
            logger.warning("%s", e)
            return None

    accel = vec("ACCL", "accelerometer")
    if accel is not None:
        _check_gravity(accel, "check that the file is a GoPro recording with ACCL telemetry")
        meta["gpmf ACCL axes"] = (f"ORIN {st['ACCL'].orin or '-'} -> device (x right, y up, z"
                                  " toward the viewer) = (-X, Z, Y)")
    gyro = vec("GYRO", "gyroscope")
    gravity = vec("GRAV", "gravity", GRAV_CORI_ORDER, G0_M_S2, optional=True)
    if gravity is not None and accel is not None:
        gravity = _checked_gravity(gravity, accel, meta)
    mag = None
    if "MAGN" in st and len(st["MAGN"]):
        m = st["MAGN"]
        med = float(np.median(np.linalg.norm(m.values[:, :3], axis=1)))
        if not EARTH_FIELD_UT[0] <= med <= EARTH_FIELD_UT[1]:
            meta["gpmf MAGN"] = (f"not used: median |B| {med:.0f} uT is not the Earth's field"
                                 f" ({EARTH_FIELD_UT[0]:.0f}-{EARTH_FIELD_UT[1]:.0f} uT):"
                                 " uncalibrated (hard-iron offset)")
            logger.info("%s: MAGN not used (median |B| %.0f uT: uncalibrated)", label, med)
        elif not m.orin:
            meta["gpmf MAGN"] = "not used: no ORIN, the magnetometer's axis order is unknown"
        else:
            mag = vec("MAGN", "magnetometer", optional=True)
    gnss = _gnss(tel, label, rej, utc, meta)
    if "CORI" in st:
        meta["gpmf CORI"] = ("not used as orientation: relative to the camera's pose at the"
                             " start of the capture, not to east-north-up")
    if accel is None and gyro is None and gnss is None:
        raise _err(label, "the GoPro telemetry has no ACCL, GYRO or GPS stream")
    log = SensorLog(FORMAT, accel, gyro, mag, gravity, gnss, metadata=meta, time_is_utc=utc,
                    source=label)
    return _finish(log, rej)


def _checked_gravity(gravity: Vector3Stream, accel: Vector3Stream, meta: dict[str, str]
                     ) -> Vector3Stream | None:
    """The GRAV stream if its direction agrees with the accelerometer's (averaged at the
    GRAV sample times over +-0.5 s), else None with a note."""
    t = accel.t_s
    cs = np.vstack([np.zeros((1, 3)), np.cumsum(accel.xyz, axis=0)])
    lo = np.searchsorted(t, gravity.t_s - 0.5)
    hi = np.searchsorted(t, gravity.t_s + 0.5)
    ok = hi > lo
    if not ok.any():
        return gravity
    mean_a = (cs[hi[ok]] - cs[lo[ok]]) / (hi[ok] - lo[ok])[:, None]
    g = gravity.xyz[ok]
    cosang = np.sum(mean_a * g, axis=1) / (np.linalg.norm(mean_a, axis=1)
                                            * np.linalg.norm(g, axis=1))
    with np.errstate(invalid="ignore"):
        ang = float(np.degrees(np.arccos(np.clip(np.nanmedian(cosang), -1.0, 1.0))))
    if not ang <= GRAV_CHECK_DEG:  # NaN too
        meta["gpmf GRAV"] = (f"not used: {ang:.0f} deg from the accelerometer's direction"
                             " (this camera's GRAV axis order is not the MAX's)")
        logger.warning("%s: GRAV disagrees with ACCL by %.0f deg; not used", gravity.source, ang)
        return None
    meta["gpmf GRAV"] = f"median angle to the accelerometer's 1 s mean {ang:.1f} deg"
    return gravity


def _gnss(tel: GpmfTelemetry, label: str, rej: _Rejects, utc: bool, meta: dict[str, str]
          ) -> GnssFixes | None:
    """GPS9 if present, else GPS5; fixes with GPSF < 2 are counted and skipped."""
    g9, g5 = tel.streams.get("GPS9"), tel.streams.get("GPS5")
    if g9 is not None and g9.values.shape[1] >= 9 and len(g9):
        v = g9.values
        fix, dop = v[:, 8], v[:, 7]
        src, s = "GPS9", g9
    elif g5 is not None and g5.values.shape[1] >= 5 and len(g5):
        v = g5.values
        fix = g5.per_sample.get("GPSF", np.full(len(g5), np.nan))
        dop = g5.per_sample.get("GPSP", np.full(len(g5), np.nan)) / 100.0
        src, s = "GPS5", g5
    else:
        return None
    lab = f"{label} [{src}]"
    # a camera that writes no GPSF: every sample is taken as a fix (screened as usual below)
    fix = np.where(np.isfinite(fix), fix, 3.0)
    no_lock = fix < 2
    h = np.where(fix >= 3, v[:, 2], np.nan)  # a 2D fix has no valid altitude
    with np.errstate(invalid="ignore", over="ignore"):
        hacc = np.where(np.isfinite(dop) & (dop > 0), dop * HDOP_TO_ACCURACY_M, np.nan)
    meta["gnss height"] = (f"{src} altitude taken as WGS84 ellipsoidal height (GoPro's datum;"
                           " NaN for 2D fixes)")
    meta["gnss accuracy"] = f"horizontal = GPSP DOP x {HDOP_TO_ACCURACY_M:g} m; vertical unknown"
    if no_lock.all():
        rej.add(lab, "GPSF < 2 (no GPS lock)", int(no_lock.sum()))
        meta["gnss"] = f"no {src} fix with GPSF >= 2 (no GPS lock)"
        return None
    nan = np.full(len(s), np.nan)
    return _fixes(lab, tel.to_utc(s.t_s), v[:, 0], v[:, 1], h, hacc, nan, v[:, 3], nan, rej,
                  utc, checks=[(no_lock, "GPSF < 2 (no GPS lock)")])
