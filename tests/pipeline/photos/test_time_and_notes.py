"""Capture times and time zones (pipeline.photos.timestamps), the folder's notes summarised
(pipeline.photos.meta.summarize_notes), and the --timezone / [run] timezone option."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from pathlib import Path
from zoneinfo import ZoneInfo

import numpy as np
import piexif
import pytest
from photo_samples import (
    jpeg_bytes,
    rewrite_exif,
    time_atol_s,
)

from pipeline.errors import BadInputError, FusemapError
from pipeline.photos import (
    parse_timezone,
    read_photo_meta,
    summarize_notes,
    write_photo_exif,
)


def test_time_zone_fallbacks(tmp_path: Path, rng: np.random.Generator) -> None:
    out = tmp_path / "naive.jpg"
    local = datetime(2014, 6, 7, 10, 24, 5, 656_000)  # a clock without a zone (old camera)
    expected_unix_s = datetime(2014, 6, 7, 8, 24, 5, 656_000, tzinfo=UTC).timestamp()
    write_photo_exif(jpeg_bytes(rng), out, lat_deg=55.7, lon_deg=13.2, capture_time=local)

    for tz in (2.0, ZoneInfo("Europe/Stockholm")):  # hours, or a zone that knows summer time
        meta = read_photo_meta(out, tz_offset_h=tz)
        assert abs(meta.time_unix_s - expected_unix_s) <= time_atol_s
        assert meta.time_source == "DateTimeOriginal+timezone option"
        # the note names the options a person can set, and the offset it gave
        assert any("--timezone or [run] timezone" in w and "+0200" in w for w in meta.warnings)
        assert not any("argument" in w for w in meta.warnings)

    meta = read_photo_meta(out)  # no zone anywhere: taken as UTC, loudly
    assert abs(meta.time_unix_s - (expected_unix_s + 7200)) <= time_atol_s
    assert meta.time_source == "DateTimeOriginal taken as UTC"
    assert any("taken as UTC" in w and "--timezone" in w for w in meta.warnings)

    def add_gps_time(exif: dict) -> None:  # the GPS fix 3 s before the shutter, in UTC
        exif["GPS"][piexif.GPSIFD.GPSDateStamp] = b"2014:06:07"
        exif["GPS"][piexif.GPSIFD.GPSTimeStamp] = ((8, 1), (24, 1), (2656, 1000))

    rewrite_exif(out, add_gps_time)
    meta = read_photo_meta(out)
    assert abs(meta.time_unix_s - expected_unix_s) <= time_atol_s
    assert meta.time_source == "DateTimeOriginal+offset from GPS time"
    # a given zone wins over the GPS time, and a GPS time that disagrees with it is reported
    meta = read_photo_meta(out, tz_offset_h=ZoneInfo("Europe/Stockholm"))
    assert meta.time_source == "DateTimeOriginal+timezone option"
    assert not any("disagrees" in w for w in meta.warnings)
    meta = read_photo_meta(out, tz_offset_h=ZoneInfo("Europe/London"))  # +01:00 in June
    assert abs(meta.time_unix_s - (expected_unix_s + 3600)) <= time_atol_s
    assert any("disagrees with the GPS time stamp" in w and "+0200" in w for w in meta.warnings)

    def drop_dates(exif: dict) -> None:
        for tag in (piexif.ExifIFD.DateTimeOriginal, piexif.ExifIFD.DateTimeDigitized):
            exif["Exif"].pop(tag, None)

    rewrite_exif(out, drop_dates)
    meta = read_photo_meta(out)
    assert abs(meta.time_unix_s - (expected_unix_s - 3.0)) <= time_atol_s
    assert meta.time_source == "GPSDateStamp+GPSTimeStamp"
    assert any(w.startswith("no DateTimeOriginal") for w in meta.warnings)

    with pytest.raises(ValueError, match="-14 <= tz_offset_h <= 14"):
        read_photo_meta(out, tz_offset_h=15)


# ----------------------------------------------------------------------------- notes, timezone
def test_summarize_notes() -> None:
    same = "DateTimeOriginal has no time zone: UTC offset -0700 inferred from the GPS time"
    notes = {f"IMG_{i:04d}.jpg": [same] for i in range(1, 24)}
    notes["IMG_0003.jpg"] = [same, "EXIF Make is damaged (type 1, count 9, offset 9): ignored"]
    notes["IMG_0030.jpg"] = ["EXIF PixelX/YDimension 10x20 differ from the image's 64x48: "
                             "using the image's"]
    for i, (w, h) in enumerate([(11, 21), (12, 22), (13, 23), (14, 24)]):
        notes[f"IMG_004{i}.jpg"] = [f"EXIF PixelX/YDimension {w}x{h} differ from the image's "
                                    f"64x48: using the image's"]
    lines = summarize_notes(notes)
    assert lines[0] == f"23 photos: {same} (first: IMG_0001.jpg)"
    assert lines[1] == "IMG_0003.jpg: EXIF Make is damaged (type 1, count 9, offset 9): ignored"
    # five photos whose values differ: one line, the first photo's text
    assert lines[2].startswith("5 photos: EXIF PixelX/YDimension 10x20 differ")
    assert "(first: IMG_0030.jpg; the values differ" in lines[2] and "photos.notes" in lines[2]
    assert len(lines) == 3
    # two zones on one trip, or three photos' compasses with their own values: still one
    # line for the kind (each photo's text in report.json)
    two = {"a.jpg": [same], "b.jpg": [same.replace("-0700", "+0200")], "c.jpg": [same]}
    assert summarize_notes(two) == [f"3 photos: {same} (first: a.jpg; the values differ from "
                                    "photo to photo: each photo's notes are under photos.notes "
                                    "in report.json)"]
    assert summarize_notes({}) == []


def naive_photos(folder: Path, rng: np.random.Generator, n: int) -> None:
    """``n`` photos as an older iPhone writes them: DateTimeOriginal without an offset, GPS time
    in UTC (the camera in California, -07:00 in summer)."""
    folder.mkdir(parents=True)
    for i in range(n):
        local = datetime(2016, 8, 1, 10, 0, 2 * i)
        path = folder / f"IMG_{i + 1:04d}.jpg"
        write_photo_exif(jpeg_bytes(rng), path, lat_deg=37.77, lon_deg=-122.42,
                         capture_time=local, focal_length_35mm=29, orientation=1)
        utc = local + timedelta(hours=7)

        def gps_time(exif: dict, utc: datetime = utc) -> None:
            exif["GPS"][piexif.GPSIFD.GPSDateStamp] = utc.strftime("%Y:%m:%d").encode()
            exif["GPS"][piexif.GPSIFD.GPSTimeStamp] = ((utc.hour, 1), (utc.minute, 1),
                                                      (utc.second, 1))
        rewrite_exif(path, gps_time)


def test_run_reports_each_kind_of_note_once(tmp_path: Path, rng: np.random.Generator) -> None:
    from pipeline.project import Project
    from pipeline.stages.photo_set import photo_notes, read_photos

    def _photos(project: Project, timezone: str = "") -> tuple:
        photos = read_photos(project, timezone)
        return photos.paths, photos.metas, photos.warnings

    n = 23
    project = Project(tmp_path / "proj")
    naive_photos(project.images_dir, rng, n)
    (project.images_dir / "notes.txt").write_text("not a photo\n")
    paths, metas, warnings = _photos(project)
    note = "DateTimeOriginal has no time zone: UTC offset -0700 inferred from the GPS time"
    assert warnings == ["skipped notes.txt: not a JPEG, PNG or TIFF, nor HEIC/HEIF (starts with "
                        "b'not a ph')",
                        f"{n} photos: {note} (first: IMG_0001.jpg)"]
    assert all(m.time_source == "DateTimeOriginal+offset from GPS time" for m in metas)
    # report.json keeps each photo's notes
    notes = photo_notes(paths, metas)
    assert sorted(notes) == [f"IMG_{i + 1:04d}.jpg" for i in range(n)]
    assert all(v == [note] for v in notes.values())
    # without a sensor log the photo times meet nothing: the clock's zone is an info note
    quiet = read_photos(project, "", with_log=False)
    assert quiet.warnings == warnings[:1]
    assert all(v == [note] for v in photo_notes(quiet.paths, quiet.metas).values())
    assert all(m.warnings == [] and m.info == [note] for m in quiet.metas)

    # the camera's zone given: used, said once, and no inference
    paths, metas, warnings = _photos(project, "America/Los_Angeles")
    expected = datetime(2016, 8, 1, 17, 0, 0, tzinfo=UTC).timestamp()
    assert metas[0].time_unix_s == pytest.approx(expected, abs=time_atol_s)
    assert all(m.time_source == "DateTimeOriginal+timezone option" for m in metas)
    assert warnings[1] == (f"{n} photos: DateTimeOriginal has no time zone: used the given "
                           "timezone America/Los_Angeles (--timezone or [run] timezone), UTC "
                           "offset -0700 (first: IMG_0001.jpg)")
    assert len(warnings) == 2
    # a fixed offset that the GPS time contradicts: counted once too
    _, metas, warnings = _photos(project, "+02:00")
    assert metas[0].time_unix_s == pytest.approx(expected - 9 * 3600, abs=time_atol_s)
    assert any(w.startswith(f"{n} photos: DateTimeOriginal: the given timezone +02:00")
               and "implies UTC offset -0700" in w for w in warnings)
    with pytest.raises(BadInputError, match="timezone 'Mars/Olympus' is not an IANA"):
        _photos(project, "Mars/Olympus")


@pytest.mark.parametrize(("text", "offset_h"), [
    ("+02:00", 2.0), ("-0700", -7.0), ("+5:45", 5.75), ("UTC+2", 2.0), ("-03", -3.0),
    ("UTC", 0.0), ("Z", 0.0)])
def test_parse_timezone_offsets(text: str, offset_h: float) -> None:
    assert parse_timezone(text).utcoffset(None) == timedelta(hours=offset_h)


def test_parse_timezone_names_and_errors() -> None:
    berlin = parse_timezone(" Europe/Berlin ")
    assert datetime(2024, 7, 1, tzinfo=berlin).utcoffset() == timedelta(hours=2)  # summer
    assert datetime(2024, 1, 1, tzinfo=berlin).utcoffset() == timedelta(hours=1)
    for bad in ("Mars/Olympus", "Europe", "../etc/passwd", "+15:00", "+02:75", "", "2"):
        with pytest.raises(ValueError) as err:
            parse_timezone(bad)
        assert "\n" not in str(err.value)


def test_timezone_option_in_fusemap_toml(tmp_path: Path) -> None:
    from pipeline.options import apply_section
    from pipeline.run import RunOptions

    path = tmp_path / "fusemap.toml"
    opts = apply_section(RunOptions(), {"timezone": "Europe/Berlin"}, path, "run")
    assert opts.timezone == "Europe/Berlin"
    assert apply_section(RunOptions(), {"timezone": ""}, path, "run").timezone == ""
    with pytest.raises(BadInputError) as err:
        apply_section(RunOptions(), {"timezone": "Berlin"}, path, "run")
    text = str(err.value)
    assert "\n" not in text and "[run] timezone = 'Berlin' is not an IANA time zone" in text
    assert str(path) in text and 'e.g. timezone = "Europe/Berlin"' in text


def test_timezone_option_on_the_command_line(tmp_path: Path, rng: np.random.Generator,
                                             capsys, monkeypatch) -> None:
    from cli.main import EXIT_FAILED, EXIT_USAGE, main
    from pipeline import run as run_stage

    project = tmp_path / "proj"
    naive_photos(project / "images", rng, 2)
    assert main(["--quiet", "run", str(project), "--timezone", "Mars/Olympus"]) == EXIT_USAGE
    err = capsys.readouterr().err.strip()
    assert err == ("fusemap run: --timezone 'Mars/Olympus' is not an IANA time zone name "
                   "(e.g. Europe/Berlin) or a UTC offset (e.g. +02:00)")
    seen = []

    def fake_run(project, options, **kwargs):
        seen.append(options.timezone)
        raise FusemapError("stopped by the test")

    monkeypatch.setattr(run_stage, "run", fake_run)
    (project / "fusemap.toml").write_text('[run]\ntimezone = "+02:00"\n')
    assert main(["--quiet", "run", str(project)]) == EXIT_FAILED
    assert main(["--quiet", "run", str(project), "--timezone", "America/Denver"]) == EXIT_FAILED
    assert seen == ["+02:00", "America/Denver"]  # the command line wins over the file


def test_mapillary_photos_read_as_the_format_means_are_no_warning(tmp_path: Path) -> None:
    """Real Mapillary photos (Lund) carry make, model and a zoned capture time in their
    Mapillary fields and no GPSAltitudeRef (EXIF's default: above sea level).  Reading them
    so is right: each photo's notes in report.json still say where a value came from, but
    the run's warnings do not (a warning on good data is a defect); the compass disagreement
    of those photos stays a warning."""
    import shutil

    from pipeline.project import Project
    from pipeline.stages.photo_set import read_photos

    src = Path(__file__).resolve().parents[2] / "data" / "real" / "mapillary_lund"
    project = Project(tmp_path / "lund")
    project.images_dir.mkdir(parents=True)
    for p in sorted(src.glob("*.jpg")):
        shutil.copyfile(p, project.images_dir / p.name)
    photos = read_photos(project, "")
    joined = "\n".join(photos.warnings)
    for quiet in ("MAPDeviceMake", "MAPDeviceModel", "GPSAltitudeRef",
                  "time from MAPCaptureTime+MAPLocalTimeZone"):
        assert quiet not in joined, quiet
        assert any(quiet in n for notes in photos.notes().values() for n in notes), quiet
    assert "MAPCompassHeading TrueHeading" in joined
