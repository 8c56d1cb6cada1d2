"""GoPro GPMF telemetry, second level: the data chunks of `pipeline.io.gpmf_parse` joined into
one stream per data key (in stored channels), with sample times and the clock's UTC offset.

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
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from pipeline.io.gpmf_parse import Chunk, Payload, read_chunks

__all__ = ["GpmfStream", "GpmfTelemetry", "read_telemetry"]

#: a GPSU more than this far (s) from the median payload offset is stale and not used
UTC_OUTLIER_S = 0.5
#: recordings whose fixes span this long (s) fit a clock rate too, accepted within RATE_LIMIT
RATE_FIT_MIN_SPAN_S = 300.0
RATE_LIMIT = 1e-3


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


# ----------------------------------------------------------------------------- time
def _spread(chunks: list[Chunk], payloads: dict[int, Payload], clock: str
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


# ----------------------------------------------------------------------------- reading
def read_telemetry(path: str | Path, label: str | None = None) -> GpmfTelemetry:
    """Decode every GPMF stream fusemap knows from a GoPro MP4, in stored axes.

    Raises
    ------
    BadInputError : not a finalised MP4, damaged sample tables, no gpmd track, or no readable
        payload; the message names the file and the fix
    """
    label = str(path) if label is None else label
    payloads, chunks, firmware, rej = read_chunks(path, label)
    by_payload = {pl.index: pl for pl in payloads}

    # one device per key: the one with the most samples (a camera on a Karma drone has two)
    per_key: dict[str, dict[str, list[Chunk]]] = {}
    for c in chunks:
        per_key.setdefault(c.key, {}).setdefault(c.device_id, []).append(c)
    picked: dict[str, list[Chunk]] = {}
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

    def stmp_ok(cs: list[Chunk]) -> bool:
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


def _fit_utc(tel: GpmfTelemetry, picked: dict[str, list[Chunk]]) -> None:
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

