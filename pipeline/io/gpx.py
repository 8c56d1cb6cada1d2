"""GPX 1.0/1.1 tracks: the <trkpt> points of every track.

Format "gpx".  <ele> plus <geoidheight> gives the ellipsoidal height (<ele> alone is used as
is, noted in the metadata); the accuracies are HDOP/VDOP x `HDOP_TO_ACCURACY_M`.  DTDs and
entities are refused (no XML entity expansion).
"""

from __future__ import annotations

import logging
from datetime import UTC, datetime
from xml.etree import ElementTree

import numpy as np

from pipeline.errors import BadInputError
from pipeline.io.files import Probe, Source, parse_floats
from pipeline.io.model import HDOP_TO_ACCURACY_M, SensorLog
from pipeline.io.screening import Rejects, finish, fixes

__all__ = ["NAME", "OWNS", "read", "sniff"]

logger = logging.getLogger(__name__)

NAME = "gpx"
#: a single-file format: no files belong to it by name
OWNS: frozenset[str] = frozenset()


def sniff(probe: Probe) -> bool:
    """A text that starts like XML."""
    return probe.text is not None and probe.text.lstrip().startswith("<")


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def read(source: Source) -> SensorLog:
    """GPX 1.0/1.1 track points.  DTDs and entities are refused (no XML entity expansion)."""
    if source.text is None:
        raise ValueError("a GPX source needs a text")
    text, label = source.text, source.label
    low = text.lower()
    if "<!doctype" in low or "<!entity" in low:
        raise BadInputError("the GPX declares a DTD or entities; refusing it (XML entity attack?)",
                            path=label, fix="remove the <!DOCTYPE ...> block from the file")
    try:
        root = ElementTree.fromstring(text)
    except ElementTree.ParseError as e:
        raise BadInputError(f"malformed XML ({e})", path=label, row=e.position[0],
                            fix="export the track again as GPX 1.1") from e
    if _local(root.tag) != "gpx":
        raise BadInputError(f"XML root is <{_local(root.tag)}>, not <gpx>", path=label,
                            fix="use a GPX 1.1 track")
    pts = [e for e in root.iter() if _local(e.tag) == "trkpt"]
    n = len(pts)
    vals = np.full((n, 8), np.nan)  # lat, lon, ele, geoidheight, hdop, vdop, speed, course
    t = np.full(n, np.nan)
    bad_time = np.zeros(n, dtype=bool)
    for i, p in enumerate(pts):
        vals[i, :2] = parse_floats([p.get("lat", ""), p.get("lon", "")])
        kids = {_local(c.tag): (c.text or "").strip() for c in p}
        vals[i, 2:] = parse_floats([kids.get(k, "") for k in ("ele", "geoidheight", "hdop",
                                                              "vdop", "speed", "course")])
        try:
            dt = datetime.fromisoformat(kids["time"])
            t[i] = (dt if dt.tzinfo else dt.replace(tzinfo=UTC)).timestamp()
        except (KeyError, ValueError):
            bad_time[i] = True
    rej = Rejects()
    if n == 0:
        raise BadInputError("no track points (<trkpt>)", path=label,
                            fix="export a track (not only waypoints or a route) as GPX")
    ele, geoid = vals[:, 2], vals[:, 3]
    has_geoid = np.isfinite(geoid)
    meta = {}
    if not has_geoid.all() and np.isfinite(ele).any():
        # GPX <ele> is usually above mean sea level; without <geoidheight> it cannot be made
        # ellipsoidal here, so it is used as is (error up to ~100 m in h; noted in metadata)
        meta["gpx height"] = "<ele> used as ellipsoidal height where <geoidheight> is missing"
        logger.warning("%s: no <geoidheight>: <ele> taken as ellipsoidal height", label)
    with np.errstate(over="ignore"):  # absurd heights are screened in `fixes`
        h = np.where(has_geoid, ele + geoid, ele)
    with np.errstate(over="ignore"):  # a huge DOP is an unknown accuracy, made NaN in `fixes`
        hacc, vacc = vals[:, 4] * HDOP_TO_ACCURACY_M, vals[:, 5] * HDOP_TO_ACCURACY_M
    gnss = fixes(label, t, vals[:, 0], vals[:, 1], h, hacc, vacc, vals[:, 6], vals[:, 7], rej,
                 checks=[(bad_time, "missing or unreadable <time>")])
    return finish(SensorLog("gpx", gnss=gnss, metadata=meta, source=label), rej)
