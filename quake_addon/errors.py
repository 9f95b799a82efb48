"""The project's own error types.

Every error a user can cause (a bad file, a bad argument) is raised as a
:class:`QuakeError` subclass whose message names the file (or argument) and
what is wrong.  The command line prints ``str(error)`` on one line and exits
non-zero; nothing else escapes as a traceback.
"""
from __future__ import annotations

import os


class QuakeError(Exception):
    """Base class of every user-facing error of the project."""

    def __init__(self, message: str, path: str | os.PathLike | None = None,
                 line: int | None = None, field: str | None = None):
        self.path = os.fspath(path) if path is not None else None
        self.line = line
        self.field = field
        self.reason = message
        super().__init__(self._format())

    def _format(self) -> str:
        where = []
        if self.path is not None:
            where.append(self.path + (f":{self.line}" if self.line is not None else ""))
        if self.field is not None:
            where.append(f"field '{self.field}'")
        prefix = ", ".join(where)
        return f"{prefix}: {self.reason}" if prefix else self.reason


class RecordError(QuakeError):
    """An earthquake record cannot be read or is not usable."""


class SceneModelError(QuakeError):
    """A scene model folder or its scene.json is invalid."""


class UsageError(QuakeError):
    """A command-line argument or option value is invalid."""
