"""Progress of long stages, as log records: the stages say how far they are, the front end
decides how to show it (a live bar with counts and ETA on a terminal, one line per finished
task in a pipe, JSON lines with ``--log-json``, nothing with ``--quiet``).

A progress record is an INFO record of the ``fusemap.progress`` logger whose ``progress``
attribute is a dict ``{"task", "done", "total", "unit"}`` (``total`` None when unknown).
"""

from __future__ import annotations

import logging

log = logging.getLogger("fusemap.progress")
log.addHandler(logging.NullHandler())


def progress(task: str, done: int, total: int | None, unit: str = "") -> None:
    """Say that ``done`` of ``total`` ``unit`` of ``task`` are finished."""
    if not log.isEnabledFor(logging.INFO):
        return
    log.info("%s: %d/%s %s", task, done, "?" if total is None else total, unit,
             extra={"progress": {"task": task, "done": int(done),
                                 "total": None if total is None else int(total), "unit": unit}})
