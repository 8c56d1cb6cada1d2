"""The photos of a run (pipeline.stages.photo_set): the errors and the helpers."""

from __future__ import annotations

import datetime
from pathlib import Path

import numpy as np
import pytest

from pipeline.errors import BadInputError
from pipeline.project import Project
from pipeline.stages.photo_set import capture_date, read_photos, timezone_problem


def test_no_images_folder_and_no_usable_photos(tmp_path: Path) -> None:
    project = Project(tmp_path / "p")
    with pytest.raises(BadInputError, match="no images/ folder") as e:
        read_photos(project)
    assert "fusemap fuse" not in str(e.value)
    project.sensors_dir.mkdir(parents=True)  # a log alone: say how to fuse it
    (project.sensors_dir / "Location.csv").write_text("time\n")
    with pytest.raises(BadInputError, match="fuse the log alone with: fusemap fuse PROJECT"):
        read_photos(project)
    project.images_dir.mkdir(parents=True)
    (project.images_dir / "a.txt").write_text("x")
    with pytest.raises(BadInputError, match="no usable photos"):
        read_photos(project)
    with pytest.raises(BadInputError, match="timezone 'Mars/Olympus'"):
        read_photos(project, "Mars/Olympus")


def test_capture_date_and_timezone_problem() -> None:
    assert capture_date(np.array([np.nan])) is None
    t = datetime.datetime(2024, 5, 1, 23, 30, tzinfo=datetime.UTC).timestamp()
    assert capture_date(np.array([np.nan, t + 7200.0, t])) == datetime.date(2024, 5, 1)
    assert timezone_problem("") is None and timezone_problem("+02:00") is None
    assert "IANA" in (timezone_problem("Mars/Olympus") or "")
