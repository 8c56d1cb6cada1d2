"""``report.json`` and ``timings.json``: what a run did, as JSON.  report.json leaves out the
wall-clock times (every ``timings_s``), so that equal inputs give equal bytes; they go to
timings.json, keyed by where they were (``"timings_s"``, ``"log.timings_s"``, ...).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np


def split_timings(report: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """report.json's content without wall-clock times (so that equal inputs give equal bytes)
    and the times, which go to timings.json."""
    def strip(d: Any, path: str, out: dict[str, Any]) -> Any:
        if not isinstance(d, dict):
            return d
        keep = {}
        for k, v in d.items():
            where = f"{path}.{k}" if path else k
            if k == "timings_s":
                out[where] = v
            else:
                keep[k] = strip(v, where, out)
        return keep

    times: dict[str, Any] = {}
    return strip(report, "", times), times


def json_default(x: Any) -> Any:
    """``json.dumps``'s ``default`` for numpy scalars and arrays (as Python numbers, lists)."""
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x))


def json_bytes(content: Any) -> bytes:
    """The bytes of a fusemap JSON output: indented by 2, numpy values as plain numbers, a
    final newline."""
    return (json.dumps(content, indent=2, default=json_default) + "\n").encode()


def report_files(report: dict[str, Any]) -> tuple[bytes, bytes]:
    """(report.json, timings.json) bytes of a report (:func:`split_timings`)."""
    plain, times = split_timings(report)
    return json_bytes(plain), json_bytes(times)


def read_json(path: Path | str) -> Any:
    """A JSON output read back."""
    return json.loads(Path(path).read_text(encoding="utf-8"))


def fix_counts(fusion: Mapping[str, Any]) -> tuple[int, int]:
    """(rejected, checked): the GNSS fixes the fusion rejected, of those it checked against
    its track (the fixes inside the IMU's span), from a fusion's report.json part: the one
    pair of counts the summary and report.html show."""
    res = fusion.get("gnss_fix_residuals") or {}
    rejected = int(res.get("rejected", fusion.get("gnss_fixes_rejected_3d", 0)) or 0)
    checked = res.get("fixes_checked")
    if checked is None:
        checked = (fusion.get("constant_nodes") or {}).get("gnss_fixes")
    if checked is None:
        checked = (fusion.get("sensors") or {}).get("gnss_fixes", 0)
    return rejected, int(checked)


def fix_sources(fusion: Mapping[str, Any]) -> str:
    """What the fusion's position fixes were made of when the run added the photos' geotags
    or SfM camera centres to the GNSS fixes ("GNSS 66, photo geotags 30, SfM cameras 30"),
    else "" (GNSS fixes only)."""
    sensors = fusion.get("sensors") or {}
    parts = [(label, sensors.get(key)) for label, key in (
        ("GNSS", "gnss_fixes"), ("photo geotags", "photo_geotags"),
        ("SfM cameras", "sfm_camera_positions"))]
    if not any(n for _, n in parts[1:]):
        return ""
    return ", ".join(f"{label} {n}" for label, n in parts if n)


def fix_counts_row(fusion: Mapping[str, Any]) -> tuple[str, str]:
    """The summary row of :func:`fix_counts`: ("GNSS fixes rejected", "3 of 60"), or, when the
    run fused the photos' geotags and SfM camera centres as more position fixes, ("position
    fixes rejected", "3 of 125 (GNSS 66, photo geotags 30, SfM cameras 30; 1 outside the fused
    track's time span, not checked)")."""
    rejected, checked = fix_counts(fusion)
    sources = fix_sources(fusion)
    label = "position fixes rejected" if sources else "GNSS fixes rejected"
    outside = int((fusion.get("gnss_fix_residuals") or {}).get("fixes_outside_track") or 0)
    notes = [sources] if sources else []
    if outside:  # so that the counts add up
        notes.append(f"{outside} outside the fused track's time span, not checked")
    return label, f"{rejected} of {checked}" + (f" ({'; '.join(notes)})" if notes else "")


def geotags_row(fusion: Mapping[str, Any]) -> tuple[str, str] | None:
    """The summary row for photo geotags the run left out of the fusion because they repeat
    the log's own fixes (report.json ``log.photo_geotags``), else None."""
    g = fusion.get("photo_geotags")
    if not isinstance(g, Mapping) or g.get("fused", True):
        return None
    return "photo geotags", (f"left out of the fusion: they repeat the log's GNSS fixes "
                             f"(median {g.get('median_distance_m')} m apart at "
                             f"{g.get('photos')} photos)")


def focal_row(report: Mapping[str, Any]) -> tuple[str, str] | None:
    """The summary row of the SfM camera's focal length (report.json ``sfm``; the most used
    camera): the value used and where it came from, else None."""
    s = report.get("sfm")
    if not isinstance(s, Mapping) or not isinstance(s.get("focal_px"), int | float):
        return None
    f, exif, change = s["focal_px"], s.get("focal_exif_px"), s.get("focal_change_rel")
    if s.get("focal_held") and isinstance(exif, int | float) and abs(f / exif - 1) < 1e-6:
        text = f"{f:.1f} px, the EXIF's"
        if isinstance(s.get("focal_refined_px"), int | float) and isinstance(change, float) \
                and abs(change) >= 5e-4:  # (held in the mapper: nothing refined)
            text += f" (SfM refined it to {s['focal_refined_px']:.1f} px, {change:+.1%}; held)"
        return "focal length", text
    if s.get("focal_held"):
        return "focal length", f"{f:.1f} px, held"
    if isinstance(exif, int | float) and isinstance(change, float):
        return "focal length", f"{f:.1f} px, self-calibrated ({change:+.1%} from the EXIF's " \
                               f"{exif:.1f} px)"
    return "focal length", f"{f:.1f} px, self-calibrated (no EXIF focal length)"


def radial_row(report: Mapping[str, Any]) -> tuple[str, str] | None:
    """The summary row of the lens's radial distortion (report.json ``sfm.radial`` and
    ``radial_rule``), else None."""
    s = report.get("sfm")
    if not isinstance(s, Mapping):
        return None
    k = s.get("radial")
    if not isinstance(k, list) or not k or not all(isinstance(v, int | float) for v in k):
        return None
    values = ", ".join(f"{v:+.4f}" if v else "0" for v in k)
    if s.get("refine_radial") is False:
        return "lens distortion", f"k {values}, held ([sfm] refine_radial = false)"
    if not any(k):  # refined terms are never exactly 0: the rule held them
        return "lens distortion", f"k {values}, held: the photos show none"
    return "lens distortion", f"k {values}, self-calibrated"


def control_row(report: Mapping[str, Any]) -> tuple[str, str] | None:
    """The summary row of report.json's ``control_points`` (None without any): ("control
    points", "5 of 5 used (gcp_list.txt), residual 0.031 m RMS"), with the points not used."""
    cp = report.get("control_points")
    if not isinstance(cp, Mapping):
        return None
    text = f"{cp.get('used', 0)} of {cp.get('listed', 0)} used ({cp.get('file', '')})"
    if cp.get("residual_rms_m") is not None:
        text += f", residual {cp['residual_rms_m']:.3f} m RMS"
    if cp.get("skipped"):
        text += f"; {len(cp['skipped'])} not used (see the warnings)"
    return "control points", text
