"""One error type for bad data files, so every rejection names where and why."""

from __future__ import annotations

import os


class DataFormatError(ValueError):
    """A data file that cannot be read as it stands.

    Carries the file, the 1-based line (None for whole-file problems), what is wrong and
    what was expected, so a user can open the file at the right line and fix it.
    """

    def __init__(
        self, path: str | os.PathLike, line: int | None, problem: str, expected: str
    ) -> None:
        self.path = str(path)
        self.line = line
        self.problem = problem
        self.expected = expected
        where = self.path if line is None else f"{self.path}:{line}"
        super().__init__(f"{where}: {problem}; expected {expected}")

    def __reduce__(self):  # keep the fields through pickling (multiprocessing)
        return (type(self), (self.path, self.line, self.problem, self.expected))
