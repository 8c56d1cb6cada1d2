"""Crash safety and repeatability, through the command line as a user runs it:

- the same inputs give the same bytes (``fusemap fuse`` by default on two threads, ``fusemap
  run`` with ``--threads 1``), freshly computed or from the stage cache;
- the stage cache is reused when nothing changed and redone when an input or option changes
  (``--force`` redoes all);
- a run killed at any moment (SIGKILL, SIGINT) leaves every earlier output whole: each file is
  either the earlier run's or the new run's complete file, never half of one.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FUSEMAP = [sys.executable, "-m", "cli"]
RUN_OUTPUTS = ("cloud.ply", "cloud.las", "cameras.geojson", "trajectory.csv",
               "trajectory.geojson", "report.json", "report.html", "view.png",
               "sparse/cameras.bin", "sparse/images.bin", "sparse/points3D.bin")
FUSE_OUTPUTS = ("trajectory.csv", "trajectory.geojson", "report.json", "report.html")
#: the files that say whether the cache was used (so differ between a fresh and a cached run)
SAYS_CACHE = ("report.json", "report.html")


def fusemap(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    r = subprocess.run([*FUSEMAP, *args], cwd=ROOT, capture_output=True, text=True,
                       timeout=900)
    if check:
        assert r.returncode == 0, r.stderr
    return r


def snapshot(folder: Path, names: tuple[str, ...]) -> dict[str, bytes]:
    return {n: (folder / n).read_bytes() for n in names}


def reused(out: Path) -> list[str]:
    return json.loads((out / "report.json").read_text())["cache"]["reused"]


FAST_DENSE = '[dense]\nquality = "fast"\n'


@pytest.fixture(scope="module")
def photo_project(tmp_path_factory) -> Path:
    """A short simulated walk with 12 rendered photos and its phone log."""
    root = tmp_path_factory.mktemp("rel") / "walk"
    fusemap("simulate", "walk", "--photos", "--duration", "28", "--seed", "5", "--out",
            str(root))
    assert len(list((root / "images").iterdir())) >= 10
    # the fast dense preset: these tests are about caching and whole files, and run fusemap
    # a dozen times (its depth maps take half the time of a default one)
    (root / "fusemap.toml").write_text(FAST_DENSE)
    return root


@pytest.fixture(scope="module")
def log_project(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("rel") / "walk"
    fusemap("simulate", "walk", "--duration", "60", "--seed", "2", "--outliers", "0.05",
            "--out", str(root))
    return root


def test_fuse_is_byte_identical_fresh_and_cached(log_project, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    fusemap("fuse", str(log_project), "--out", str(a))  # two engine threads (the default)
    fusemap("fuse", str(log_project), "--out", str(b), "--threads", "2")
    first = snapshot(a, FUSE_OUTPUTS)
    assert first == snapshot(b, FUSE_OUTPUTS)
    fusemap("fuse", str(log_project), "--out", str(a))  # from the cache
    assert reused(a) == ["fusion"]
    cached = snapshot(a, FUSE_OUTPUTS)
    assert {n: v for n, v in cached.items() if n not in SAYS_CACHE} == \
        {n: v for n, v in first.items() if n not in SAYS_CACHE}
    # the report differs only in saying that the cache was used
    ra, rb = json.loads(cached["report.json"]), json.loads(first["report.json"])
    assert ra.pop("cache") == {"reused": ["fusion"]} and rb.pop("cache") == {"reused": []}
    assert ra == rb
    fusemap("fuse", str(log_project), "--out", str(a), "--force")
    assert reused(a) == [] and snapshot(a, FUSE_OUTPUTS) == first


def test_fuse_cache_follows_inputs_and_options(log_project, tmp_path):
    out = tmp_path / "o"
    fusemap("fuse", str(log_project), "--out", str(out))
    fusemap("fuse", str(log_project), "--out", str(out), "--rate", "5")  # an option changed
    assert reused(out) == []
    fusemap("fuse", str(log_project), "--out", str(out), "--rate", "5")
    assert reused(out) == ["fusion"]
    # an input changed: one more (valid) row in the GNSS file
    loc = log_project / "sensors" / "Location.csv"
    original = loc.read_bytes()
    try:
        lines = original.decode().splitlines()
        loc.write_text("\n".join(lines[:-1]) + "\n")  # drop the last fix
        fusemap("fuse", str(log_project), "--out", str(out), "--rate", "5")
        assert reused(out) == []
    finally:
        loc.write_bytes(original)


def test_run_threads_1_is_byte_identical_and_cached(photo_project, tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    fusemap("run", str(photo_project), "--out", str(a), "--threads", "1")
    fusemap("run", str(photo_project), "--out", str(b), "--threads", "1")
    first = snapshot(a, RUN_OUTPUTS)
    assert first == snapshot(b, RUN_OUTPUTS)
    r = fusemap("run", str(photo_project), "--out", str(a), "--threads", "1")
    # every stage from the cache (the second fusion, with the SfM cameras' headings, when the
    # first run made one, and the trajectory's fusion with their centres)
    second = json.loads(first["report.json"])["log"]["heading"]["source"].startswith(
        "georeferenced SfM")
    hits = reused(a)
    # the exchange between the fit and the fusion: one or two more fusions with the SfM
    # cameras' headings (refusion, refusion2), each from the cache
    refusions = [h for h in hits if h.startswith("refusion")]
    assert bool(refusions) == second and refusions == ["refusion", "refusion2"][:len(refusions)]
    assert hits == ["sfm", "fusion"] + refusions + ["trajectory", "dense"]
    assert "cached stages reused" in r.stdout
    cached = snapshot(a, RUN_OUTPUTS)
    assert {n: v for n, v in cached.items() if n not in SAYS_CACHE} == \
        {n: v for n, v in first.items() if n not in SAYS_CACHE}
    # a mapper option changed: features and matches come from the cache, mapping is redone
    (photo_project / "fusemap.toml").write_text(FAST_DENSE + "[sfm]\ninit_min_num_inliers = 25\n")
    try:
        fusemap("run", str(photo_project), "--out", str(a), "--threads", "1", "--no-view")
        assert reused(a)[:2] == ["matches", "fusion"]
    finally:
        (photo_project / "fusemap.toml").write_text(FAST_DENSE)
    fusemap("run", str(photo_project), "--out", str(a), "--threads", "1", "--force")
    assert reused(a) == [] and snapshot(a, RUN_OUTPUTS) == first


def _kill_at(args: list[str], after_s: float, sig: int) -> tuple[int, str]:
    p = subprocess.Popen([*FUSEMAP, *args], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    time.sleep(after_s)
    if p.poll() is None:
        os.kill(p.pid, sig)
    _, err = p.communicate(timeout=600)
    return p.returncode, err


def test_killed_run_leaves_earlier_outputs_whole(photo_project, tmp_path):
    """Outputs of run A (one image size) are in OUT; run B (another size, so every output
    differs) is killed at several moments; each output must stay A's file or be B's whole
    file, and the next run must finish and clean up."""
    ref_b = tmp_path / "ref_b"
    t0 = time.perf_counter()
    fusemap("run", str(photo_project), "--out", str(ref_b), "--threads", "1",
            "--max-image-size", "480", "--force")
    b_secs = time.perf_counter() - t0
    new = snapshot(ref_b, RUN_OUTPUTS)
    out = tmp_path / "out"
    fusemap("run", str(photo_project), "--out", str(out), "--threads", "1")
    old = snapshot(out, RUN_OUTPUTS)
    assert all(old[n] != new[n] for n in ("cloud.ply", "cloud.las", "cameras.geojson"))
    args = ["run", str(photo_project), "--out", str(out), "--threads", "1",
            "--max-image-size", "480", "--force"]
    outcomes = []
    for frac, sig in ((0.15, signal.SIGKILL), (0.4, signal.SIGKILL), (0.6, signal.SIGINT),
                      (0.8, signal.SIGKILL), (0.95, signal.SIGKILL)):
        code, err = _kill_at(args, frac * b_secs, sig)
        outcomes.append(code)
        assert "Traceback" not in err
        if sig == signal.SIGINT and code != 0:
            assert code == 130 and "interrupted" in err, err
        for n in RUN_OUTPUTS:
            got = (out / n).read_bytes()
            assert got in (old[n], new[n]), f"{n} is neither the earlier nor the new file"
        json.loads((out / "report.json").read_text())
    assert any(c != 0 for c in outcomes)  # at least one kill landed mid-run
    # a run after the kills finishes, with B's outputs, and leaves no temporary files
    fusemap("run", str(photo_project), "--out", str(out), "--threads", "1",
            "--max-image-size", "480")
    got = snapshot(out, RUN_OUTPUTS)
    assert {n: v for n, v in got.items() if n not in SAYS_CACHE} == \
        {n: v for n, v in new.items() if n not in SAYS_CACHE}
    leftovers = [p.name for p in out.rglob(".*") if p.name != ".cache"
                 and ".cache" not in p.parent.parts]
    assert leftovers == []
    assert [p.name for p in (out / ".cache").glob(".*")] == []


def test_log_json_quiet_and_summary(log_project, tmp_path):
    out = tmp_path / "j"
    r = fusemap("--log-json", "fuse", str(log_project), "--out", str(out))
    records = [json.loads(line) for line in r.stderr.splitlines()]  # every line is JSON
    assert records and all({"t_s", "level", "logger", "message"} <= set(x) for x in records)
    sweeps = [x["progress"] for x in records if x.get("progress", {}).get("task")
              == "fusion sweeps"]
    assert sweeps and sweeps[-1]["done"] == sweeps[-1]["total"] > 0
    assert all(a["done"] <= b["done"] for a, b in zip(sweeps, sweeps[1:], strict=False))
    summary = json.loads(r.stdout.strip().splitlines()[-1])
    assert summary["summary"] == "fusemap fuse" and str(out / "report.json") in summary["outputs"]
    assert "rows rejected" in summary and "accuracy (median 1 sigma)" in summary
    q = fusemap("--quiet", "fuse", str(log_project), "--out", str(out))
    assert q.stdout == "" and q.stderr == ""
    plain = fusemap("fuse", str(log_project), "--out", str(out), "--force")
    # in a pipe a progress task is one line when it finishes, on stderr
    assert "fusion sweeps" in plain.stderr and "fusion sweeps" not in plain.stdout
    assert "rigid bodies" in plain.stdout and "wrote:" in plain.stdout
