"""The command line's logging: plain lines (pipes, CI, --verbose), JSON lines (--log-json) or
live progress bars on an interactive terminal (:func:`status`)."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import sys
import time
from collections.abc import Iterator

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.text import Text


class PlainHandler(logging.StreamHandler):
    """Pipes, CI and --verbose: messages as lines; a progress task only when it finishes."""

    def __init__(self, stream) -> None:
        super().__init__(stream)
        self.finished: set[tuple[str, int]] = set()

    def emit(self, record: logging.LogRecord) -> None:
        pr = getattr(record, "progress", None)
        if pr is not None:
            if pr["total"] is None or pr["done"] < pr["total"]:
                return
            if (pr["task"], pr["total"]) in self.finished:
                return
            self.finished.add((pr["task"], pr["total"]))
        super().emit(record)


class JsonHandler(logging.Handler):
    """--log-json: one JSON object per line on stderr (progress records included)."""

    def __init__(self, t0: float) -> None:
        super().__init__(logging.DEBUG)
        self.t0 = t0

    def emit(self, record: logging.LogRecord) -> None:
        d = {"t_s": round(time.perf_counter() - self.t0, 3), "level": record.levelname.lower(),
             "logger": record.name, "message": record.getMessage()}
        pr = getattr(record, "progress", None)
        if pr is not None:
            d["progress"] = pr
        sys.stderr.write(json.dumps(d) + "\n")
        sys.stderr.flush()


class LiveHandler(logging.Handler):
    """An interactive terminal: the current stage on a spinner line, one bar per progress task
    (counts, elapsed, ETA), warnings printed above them."""

    def __init__(self, live) -> None:
        super().__init__(logging.INFO)
        self.live = live
        self.stage = live.add_task("starting", total=None, unit="")
        self.tasks: dict[str, int] = {}

    def emit(self, record: logging.LogRecord) -> None:
        pr = getattr(record, "progress", None)
        if pr is not None:
            tid = self.tasks.get(pr["task"])
            if tid is None:
                tid = self.tasks[pr["task"]] = self.live.add_task(
                    pr["task"], total=pr["total"], unit=pr["unit"])
            self.live.update(tid, completed=pr["done"], total=pr["total"])
            return
        if record.levelno >= logging.WARNING:
            self.live.console.print(f"[yellow]warning:[/] {record.getMessage()}",
                                    highlight=False)
            return
        self.live.update(self.stage, description=record.getMessage())


def output_mode(args: argparse.Namespace) -> str:
    if args.log_json:
        return "json"
    if args.quiet:
        return "quiet"
    if args.verbose or not sys.stderr.isatty():
        return "plain"
    return "live"


def configure_logging(args: argparse.Namespace) -> None:
    root = logging.getLogger()
    for h in list(root.handlers):
        root.removeHandler(h)
    mode = output_mode(args)
    level = logging.DEBUG if args.verbose else logging.ERROR if mode == "quiet" else logging.INFO
    root.setLevel(level)
    if mode == "json":
        root.addHandler(JsonHandler(time.perf_counter()))
    else:
        h = PlainHandler(sys.stderr)
        h.setFormatter(logging.Formatter("%(message)s"))
        root.addHandler(h)
    if not args.verbose:
        # per-photo EXIF fallbacks land in report.json's warnings; the summary counts them
        logging.getLogger("pipeline.photos").setLevel(logging.ERROR)
    for noisy in ("numba", "matplotlib", "PIL"):
        logging.getLogger(noisy).setLevel(logging.WARNING)


@contextlib.contextmanager
def status(args: argparse.Namespace, first: str) -> Iterator[None]:
    """Live progress bars on an interactive terminal; the configured log lines otherwise."""
    if output_mode(args) != "live":
        yield
        return
    class Counts(MofNCompleteColumn):
        def render(self, task):  # the stage line has no count
            return Text("") if task.total is None else super().render(task)

    class Eta(TimeRemainingColumn):
        def render(self, task):
            return Text("") if task.total is None else Text.assemble(
                "eta ", super().render(task))

    console = Console(stderr=True)
    root = logging.getLogger()
    old = list(root.handlers)
    with Progress(SpinnerColumn(), TextColumn("{task.description}"), BarColumn(), Counts(),
                  TextColumn("{task.fields[unit]}"), TimeElapsedColumn(), Eta(),
                  console=console) as live:
        handler = LiveHandler(live)
        live.update(handler.stage, description=first)
        for h in old:
            root.removeHandler(h)
        root.addHandler(handler)
        try:
            yield
        finally:
            root.removeHandler(handler)
            for h in old:
                root.addHandler(h)
            live.update(handler.stage, description="done", total=1, completed=1)
