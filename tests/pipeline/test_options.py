"""One source per option (pipeline.options): every option of every section has a help text and
a range or a type; one loader reads fusemap.toml and the command-line flags."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from pipeline.errors import BadInputError
from pipeline.options import (
    KNOWN_SECTIONS,
    Range,
    load_options,
    option_spec,
)
from pipeline.run import RunOptions
from pipeline.stages.dense import DenseOptions
from pipeline.stages.fuse import FuseOptions
from pipeline.stages.sfm import SfmOptions

SECTIONS = {"run": RunOptions, "fuse": FuseOptions, "sfm": SfmOptions, "dense": DenseOptions}


def test_every_section_is_known() -> None:
    assert set(SECTIONS) == set(KNOWN_SECTIONS)


@pytest.mark.parametrize("section", sorted(SECTIONS))
def test_every_option_has_help_and_a_range_or_type(section: str) -> None:
    missing = []
    for f in dataclasses.fields(SECTIONS[section]):
        spec = option_spec(f, section)
        if not spec.help:
            missing.append(f.name)
        default = getattr(SECTIONS[section](), f.name)
        numeric = isinstance(default, int | float) and not isinstance(default, bool)
        # a range where one is given, else the field's own type is what is checked
        assert spec.range is None or numeric, (section, f.name)
        assert spec.choices is None or isinstance(default, str), (section, f.name)
        assert f.type, (section, f.name)
    assert missing == []


@pytest.mark.parametrize("section", sorted(SECTIONS))
def test_every_option_is_made_with_option(section: str) -> None:
    """The help, range and choices live in the field itself: one source per option."""
    assert [f.name for f in dataclasses.fields(SECTIONS[section])
            if "help" not in f.metadata] == []


def test_options_carry_their_range_in_the_field() -> None:
    f = {x.name: x for x in dataclasses.fields(RunOptions)}
    assert f["sfm_position_sigma_m"].metadata["range"] == Range(0.0, False)
    assert f["las_format"].metadata["choices"] == ("las", "laz")
    assert "IANA" in f["timezone"].metadata["help"]
    sf = {x.name: x for x in dataclasses.fields(SfmOptions)}
    assert sf["extractor"].metadata["choices"] == ("opencv", "colmap")
    ff = {x.name: x for x in dataclasses.fields(FuseOptions)}
    assert ff["gnss_outlier_prob"].metadata["range"] == Range(0.0, True, 1.0, False)


def test_one_loader_reads_the_file_then_the_flags(tmp_path: Path) -> None:
    path = tmp_path / "fusemap.toml"
    path.write_text("[run]\nlas_format = \"laz\"\n[sfm]\nthreads = 3\n[fuse]\nrate_hz = 4.0\n"
                    "[dense]\nenabled = false\n")
    o = load_options(RunOptions(), path, "run")
    assert (o.las_format, o.sfm.threads, o.fuse.rate_hz, o.dense.enabled) == ("laz", 3, 4.0,
                                                                               False)
    o = load_options(RunOptions(), path, "run", {"sfm": {"threads": 1, "max_image_size": None},
                                                 "run": {"render_view": False}})
    assert (o.sfm.threads, o.sfm.max_image_size, o.render_view) == (1, 1024, False)
    f = load_options(FuseOptions(), path, "fuse", {"fuse": {"threads": 4}})
    assert (f.rate_hz, f.threads) == (4.0, 4)
    assert load_options(RunOptions(), tmp_path / "none.toml", "run") == RunOptions()


def test_the_loader_refuses_a_bad_value_naming_the_file(tmp_path: Path) -> None:
    path = tmp_path / "fusemap.toml"
    path.write_text("[run]\nsfm_position_sigma_m = -1.0\n")
    with pytest.raises(BadInputError, match="out of range: 0 < sfm_position_sigma_m"):
        load_options(RunOptions(), path, "run")
    path.write_text("[sfm]\nthreads = 0\n")
    with pytest.raises(BadInputError, match=r"\[sfm\] threads = 0 is out of range"):
        load_options(RunOptions(), path, "run")
