"""The one error type of the dataset readers (DESIGN §5: bad input gets a clear message)."""
from __future__ import annotations

from pathlib import Path


class DatasetError(ValueError):
    """A dataset file is missing, corrupt or inconsistent; the message names the file."""

    def __init__(self, path: str | Path, problem: str, line: int | None = None):
        """Build the message `<path>[:<line>]: <problem>`.

        Args:
            path: the file (or folder) at fault.
            problem: what is wrong with it, in words.
            line: 1-based line number for text files.
        """
        where = f'{path}:{line}' if line is not None else str(path)
        super().__init__(f'{where}: {problem}')
        self.path = str(path)
        self.problem = problem
        self.line = line
