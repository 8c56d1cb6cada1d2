"""fusemap's exceptions: one root, `FusemapError`, and a subclass per kind of failure.

Like laspy's `LaspyException`: callers catch `FusemapError` to handle every expected failure;
each message is one line that names the file (and row) and says how to fix the problem.
"""

from __future__ import annotations


class FusemapError(Exception):
    """Root of every exception fusemap raises on purpose."""


class BadInputError(FusemapError):
    """An input file cannot be used: unreadable, wrong format, missing columns, no valid rows.

    `str()` is one line: ``"<path>, row <row>: <message>; <fix>"`` (parts that are unknown are
    left out), e.g. ``"sensors/Location.csv, row 17: latitude 123.4 out of range -90..90; fix or
    delete the row"``.
    """

    def __init__(self, message: str, *, path: str | None = None, row: int | None = None,
                 fix: str = "") -> None:
        self.message = " ".join(message.split())
        self.path = None if path is None else str(path)
        self.row = row
        self.fix = " ".join(fix.split())
        super().__init__(str(self))

    def __str__(self) -> str:
        where = self.path or ""
        if self.row is not None:
            where = f"{where}, row {self.row}" if where else f"row {self.row}"
        text = f"{where}: {self.message}" if where else self.message
        return f"{text}; {self.fix}" if self.fix else text
