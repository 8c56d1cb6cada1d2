"""A phone compass that rides with a magnetic disturbance (pipeline.stages.compass_check):
found against the motion's own heading, taken out, and said; a good compass is left alone."""

from __future__ import annotations

import dataclasses
import json
import re

import numpy as np
import pytest

from cli.main import EXIT_OK, main
from fusion_core.rotation import heading_of
from pipeline.project import Project
from pipeline.simulate.options import SimulationOptions
from pipeline.simulate.orientation import rotation_vector
from pipeline.simulate.walk import simulate
from pipeline.simulate.write import write_project
from pipeline.stages.compass_check import OFFSET_MIN_DEG
from pipeline.stages.fuse import FuseOptions, fuse_streams, load_log

#: the compass's own white noise, degrees (a phone's rotation vector, sample to sample)
NOISE_DEG = 3.0


def _drive(tmp_path, seed: int, bias_deg: float, scenario: str = "drive"):
    """A simulated Galaxy-rate drive (59 Hz, moving from the first sample) with the phone's
    rotation vector (Orientation.csv's stream) turned by ``bias_deg`` from magnetic north,
    as a car's body or a magnetic mount turns it.  Returns the streams and the truth."""
    o = SimulationOptions(scenario=scenario, seed=seed, duration_s=120.0, accel_hz=59.0,
                          gyro_hz=59.0, start_still_s=0.0 if scenario == "drive" else None)
    sim = simulate(o)
    proj = Project(tmp_path / f"{scenario}{seed}")
    write_project(sim, proj)
    streams, _ = load_log(proj)
    ori = rotation_vector(sim, np.random.default_rng(seed + 50), turn_deg=bias_deg,
                          noise_deg=NOISE_DEG)
    return dataclasses.replace(streams, orientation=ori), sim


def _heading_error_deg(res, sim) -> np.ndarray:
    t = res.t_unix_s - sim.options.start_unix_s
    idx = np.clip(np.searchsorted(sim.truth_t_s, t), 0, sim.truth_t_s.size - 1)
    d = heading_of(res.world_from_device) - heading_of(sim.truth_world_from_device[idx])
    return np.degrees(np.abs((d + np.pi) % (2 * np.pi) - np.pi))


@pytest.mark.parametrize("seed", [0, 1])
def test_a_compass_turned_by_the_car_is_found_and_taken_out(tmp_path, seed):
    """Turned 25 deg, the compass's 120 readings outvoted the motion's heading before this
    check (heading 15-18 deg off with a 1-degree sigma, no warning).  Now the offset is
    measured within 3 deg, taken out, and one warning names it; the heading is within 3 deg."""
    streams, sim = _drive(tmp_path, seed, 25.0)
    res = fuse_streams(streams, FuseOptions())
    off = res.report["heading"]["compass_offset"]
    assert off["removed"] is True and abs(off["offset_deg"] - 25.0) < 3.0
    warned = [w for w in res.report["warnings"] if "off the heading the motion gives" in w]
    assert len(warned) == 1
    said = re.search(r"reads ([+-]\d+) deg off", warned[0])
    assert said is not None and abs(int(said.group(1)) - 25) <= 3
    assert "offset taken out" in res.report["heading"]["source"]
    err = _heading_error_deg(res, sim)
    assert np.median(err) < 3.0


def test_a_good_compass_is_left_alone(tmp_path):
    """A compass with white noise only agrees with the motion: no warning, nothing removed,
    and its measured offset is within the threshold."""
    streams, sim = _drive(tmp_path, 0, 0.0)
    res = fuse_streams(streams, FuseOptions())
    off = res.report["heading"]["compass_offset"]
    assert off["removed"] is False and abs(off["offset_deg"]) < OFFSET_MIN_DEG
    assert not [w for w in res.report["warnings"] if "motion gives" in w]
    assert np.median(_heading_error_deg(res, sim)) < 3.0


def test_a_still_phone_has_no_reference_for_its_compass(tmp_path):
    """Standing still, the motion gives no heading: the offset is unobservable.  The heading
    is the compass's (25 deg off), and its sigma is one compass reading's (10 deg), not that
    over the square root of 120 readings (0.9 deg, which called a 25-degree error certain)."""
    streams, sim = _drive(tmp_path, 0, 25.0, scenario="stationary")
    res = fuse_streams(streams, FuseOptions())
    off = res.report["heading"]["compass_offset"]
    assert off["observable"] is False and off["removed"] is False
    assert not [w for w in res.report["warnings"] if "motion gives" in w]
    assert abs(np.median(_heading_error_deg(res, sim)) - 25.0) < 5.0
    assert 7.0 < float(np.degrees(np.median(res.heading_sigma_rad))) < 15.0


def test_simulate_writes_a_turned_compass_that_fuse_warns_about(tmp_path, capsys):
    """End to end as a user meets it: `fusemap simulate drive --compass-turn 30` writes
    Orientation.csv; `fusemap fuse` finds the turn, says so once, and the terminal's warning
    count is report.json's."""
    proj = tmp_path / "car"
    assert main(["--quiet", "simulate", "drive", "--out", str(proj), "--duration", "120",
                 "--start-still", "0", "--accel-hz", "59", "--gyro-hz", "59",
                 "--compass-turn", "30"]) == EXIT_OK
    assert (proj / "sensors" / "Orientation.csv").is_file()
    truth = json.loads((tmp_path / "car_truth" / "truth.json").read_text())
    assert truth["orientation_stream"] == {"turn_deg": 30.0, "noise_deg": 3.0}
    capsys.readouterr()
    assert main(["--log-json", "fuse", str(proj)]) == EXIT_OK
    rep = json.loads((proj / "out" / "report.json").read_text())
    off = rep["heading"]["compass_offset"]
    assert off["removed"] is True and abs(off["offset_deg"] - 30.0) < 3.0
    assert len([w for w in rep["warnings"] if "off the heading the motion gives" in w]) == 1
    summary = [json.loads(ln) for ln in capsys.readouterr().out.splitlines()
               if ln.startswith("{") and '"summary"' in ln][-1]
    assert summary["warnings"] == str(len(rep["warnings"]))
