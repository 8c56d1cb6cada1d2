"""Stage results cached by a hash of everything they depend on, so that a rerun after a crash
or an option change redoes only the stages whose inputs changed (``--force`` redoes all).

The cache lives in ``OUT/.cache/``: one entry per stage and key, a file or a folder, made
under a temporary name and renamed into place (a half-made entry is never seen).  Only the
newest entry of each stage is kept.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from pathlib import Path
from typing import Any

from pipeline.outputs.atomic import atomic_copy, remove_path, remove_stale_temporaries

log = logging.getLogger(__name__)
log.addHandler(logging.NullHandler())

#: bump when a stage's cached format or meaning changes
CACHE_VERSION = 1


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def tree_digest(paths: list[Path], root: Path | None = None) -> list[tuple[str, str]]:
    """(name relative to ``root``, SHA-256) of each file, sorted by name."""
    out = []
    for p in paths:
        name = str(p.relative_to(root)) if root is not None else p.name
        out.append((name, file_digest(p)))
    return sorted(out)


def _plain(x: Any) -> Any:
    if dataclasses.is_dataclass(x) and not isinstance(x, type):
        return {k: _plain(v) for k, v in dataclasses.asdict(x).items()}
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in sorted(x.items())}
    if isinstance(x, list | tuple):
        return [_plain(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    if hasattr(x, "tolist"):
        return x.tolist()
    return x


def key(*parts: Any) -> str:
    """The hash of the parts (dataclasses, dicts, lists, numbers, strings)."""
    text = json.dumps([CACHE_VERSION, *(_plain(p) for p in parts)], sort_keys=True,
                      default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:24]


class StageCache:
    """``get`` / ``put`` stage results in a folder; ``force`` ignores what is there (and
    replaces it); ``folder`` None disables caching."""

    def __init__(self, folder: Path | None, force: bool = False) -> None:
        self.folder = folder
        self.force = force
        self.hits: list[str] = []

    def _entry(self, stage: str, k: str) -> Path:
        assert self.folder is not None
        return self.folder / f"{stage}-{k}"

    def get(self, stage: str, k: str) -> Path | None:
        """The cached entry of ``stage`` under key ``k``, or None (miss, forced, disabled)."""
        if self.folder is None or self.force:
            return None
        p = self._entry(stage, k)
        if not p.exists():
            return None
        self.hits.append(stage)
        log.info("%s: reusing the cached result", stage)
        return p

    def put(self, stage: str, k: str, src: Path) -> Path | None:
        """Move ``src`` (a file or folder) into the cache as the entry of ``stage``/``k`` and
        drop that stage's older entries; returns the entry (None when caching is off)."""
        if self.folder is None:
            return None
        self.folder.mkdir(parents=True, exist_ok=True)
        dst = self._entry(stage, k)
        atomic_copy(src, dst)
        for old in self.folder.glob(f"{stage}-*"):
            if old != dst:
                remove_path(old)
        return dst

    def clean_temporaries(self) -> None:
        """Remove what a killed run left half-made."""
        if self.folder is not None:
            remove_stale_temporaries(self.folder)

