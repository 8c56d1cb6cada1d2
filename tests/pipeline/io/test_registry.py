"""The registry is the only dispatch: every format module is in `FORMATS`, has the interface,
recognises its own sample, and is picked for it by `read_log` (no earlier format claims it)."""

from __future__ import annotations

import ast
import types
from pathlib import Path

import pytest
import reader_inputs as ri

import pipeline.io as pio
from pipeline.io import gpmf, read_log, registry
from pipeline.io.files import SNIFF_BYTES, Probe, csv_header, sniff_text

IO_DIR = Path(pio.__file__).resolve().parent
MP4 = ri.REAL / "gopro_max_walk" / "max-heromode.mp4"


def _defines(path: Path, name: str) -> bool:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    return any(isinstance(n, ast.FunctionDef) and n.name == name for n in tree.body)


def test_every_module_with_sniff_is_registered():
    with_sniff = {p.stem for p in IO_DIR.glob("*.py") if _defines(p, "sniff")}
    registered = {f.__name__.rsplit(".", 1)[-1] for f in registry.FORMATS
                  if isinstance(f, types.ModuleType)}
    assert with_sniff == registered
    assert len(registry.FORMATS) == len(set(map(id, registry.FORMATS)))


@pytest.mark.parametrize("fmt", registry.FORMATS, ids=lambda f: f.NAME)
def test_format_interface(fmt):
    assert isinstance(fmt.NAME, str) and fmt.NAME
    assert isinstance(fmt.OWNS, frozenset)
    assert all(n == n.lower() for n in fmt.OWNS)
    assert callable(fmt.sniff) and callable(fmt.read)
    assert not fmt.sniff(Probe())  # an empty probe is nobody's


def test_names_are_unique():
    names = [f.NAME for f in registry.FORMATS]
    assert len(names) == len(set(names))


def test_format_modules_are_imported_only_by_the_registry():
    """No other module of the project dispatches on a format (the writer takes Sensor Logger's
    headers; gpmf's own layers import each other)."""
    root = IO_DIR.parents[1]
    formats = {f.__name__ for f in registry.FORMATS if isinstance(f, types.ModuleType)}
    allowed = {"pipeline.io.registry", "pipeline.io.writer"}
    bad = []
    sources = [*root.joinpath("pipeline").rglob("*.py"), *root.joinpath("cli").rglob("*.py")]
    for p in sorted(sources):
        mod = ".".join(p.relative_to(root).with_suffix("").parts)
        if mod in allowed:
            continue
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.ImportFrom) and node.module:
                targets = {node.module} | {f"{node.module}.{a.name}" for a in node.names}
            elif isinstance(node, ast.Import):
                targets = {a.name for a in node.names}
            else:
                continue
            bad += [f"{mod} imports {t}" for t in sorted(targets & formats) if t != mod]
    assert bad == []


def _samples(root: Path) -> list[tuple[str, str, Path, Probe]]:
    """(expected format, expected SensorLog.format, input, probe) for each format's own sample."""
    for d in ("sl", "js", "px", "gnsslogger", "gpx", "nmea"):
        (root / d).mkdir()
    out = []
    sl = ri.sensorlogger_folder(root / "sl")
    out.append(("sensorlogger", "sensorlogger", sl.path,
                Probe(header=csv_header(sl.file().read_bytes()[:SNIFF_BYTES]))))
    js = ri.sensorlogger_json(root / "js")
    out.append(("sensorlogger", "sensorlogger-json", js.path,
                Probe(text=js.path.read_text(encoding="utf-8"))))
    px = ri.phyphox_folder(root / "px")
    out.append(("phyphox", "phyphox", px.path,
                Probe(header=csv_header(px.file().read_bytes()[:SNIFF_BYTES]))))
    for name, make in (("gnsslogger", ri.gnsslogger), ("gpx", ri.gpx), ("nmea", ri.nmea)):
        s = make(root / name)
        out.append((name, name, s.path, Probe(text=s.path.read_text(encoding="utf-8"))))
    if MP4.exists():
        out.append(("gopro-gpmf", "gopro-gpmf", MP4, Probe(path=MP4)))
    return out


def test_each_format_sniffs_its_own_sample_and_is_picked(tmp_path):
    if not ri.PHYPHOX.exists() or not ri.GNSSLOGGER.exists():
        pytest.skip("the real samples of tests/data/real are not available")
    samples = _samples(tmp_path)
    assert {name for name, *_ in samples} >= {f.NAME for f in registry.FORMATS} - {gpmf.NAME}
    for name, log_format, path, probe in samples:
        claims = [f.NAME for f in registry.FORMATS if f.sniff(probe)]
        assert claims[:1] == [name], (path, claims)
        assert read_log(path).format == log_format


def test_text_sniffs_see_only_text_and_header_sniffs_only_headers(tmp_path):
    """A format answers the step it belongs to: a CSV header is no text format's, a text of a
    CSV header no CSV export's unless it is also that format's text (Sensor Logger's JSON)."""
    sl = ri.sensorlogger_folder(tmp_path)
    head = sl.file().read_bytes()[:SNIFF_BYTES]
    by_text = [f.NAME for f in registry.FORMATS if f.sniff(Probe(text=sniff_text(head)))]
    assert by_text == []
    by_path = [f.NAME for f in registry.FORMATS if f.sniff(Probe(path=sl.file()))]
    assert by_path == []
