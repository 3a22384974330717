"""Error types shared by every command: a VioError is printed as one clear sentence by the
CLI (no traceback); a SequenceError also names the file and line that caused it."""
from __future__ import annotations

from pathlib import Path


class VioError(Exception):
    """An error the user can act on; the CLI prints str(err) and exits non-zero."""


class SequenceError(VioError):
    """Bad input in a sequence file: names the file, the (1-based) line and the problem."""

    def __init__(self, file: str | Path, line: int | None, problem: str):
        self.file = str(file)
        self.line = line
        self.problem = problem
        where = f"{self.file}:{line}" if line is not None else self.file
        super().__init__(f"{where}: {problem}")
