"""Errors of the shared layer: a scenario file that is missing, unreadable or invalid."""

from __future__ import annotations

from dataclasses import dataclass

from design.errors import QuadfdiError


@dataclass(frozen=True)
class Issue:
    """One problem found in a scenario file: where it is and what is wrong."""

    file: str
    line: int | None
    field: str | None
    message: str

    def __str__(self) -> str:
        where = self.file if self.line is None else f"{self.file}:{self.line}"
        what = f"field '{self.field}': " if self.field else ""
        return f"{where}: {what}{self.message}"


class ScenarioError(QuadfdiError, ValueError):
    """A scenario file is missing, unreadable or invalid.

    ``file``, ``line`` (1-based, None when unknown) and ``field`` (dotted path such as
    ``fault[2].sensor``, None for file-level errors) locate the first problem; ``issues``
    holds every problem found (validation does not stop at the first one).
    """

    def __init__(self, issues: list[Issue]) -> None:
        if not issues:
            raise ValueError("ScenarioError needs at least one issue")
        self.issues = tuple(issues)
        first = issues[0]
        self.file, self.line, self.field = first.file, first.line, first.field
        text = str(first) if len(issues) == 1 else (
            f"{len(issues)} problems:\n  " + "\n  ".join(str(i) for i in issues))
        super().__init__(text)
