"""Exceptions of the plant simulator (one module; each subclasses the right built-in)."""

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


class CommandError(QuadfdiError, ValueError):
    """A motor command is malformed (not 4 finite values in the allowed range)."""


class LockstepTimeoutError(QuadfdiError, TimeoutError):
    """No valid command answered tick ``tick`` (sim time ``t_us``) within ``timeout_s``."""

    def __init__(self, tick: int, t_us: int, timeout_s: float) -> None:
        self.tick, self.t_us, self.timeout_s = tick, t_us, timeout_s
        super().__init__(f"lockstep: no valid HIL_ACTUATOR_CONTROLS answered tick {tick} "
                         f"(t = {t_us / 1e6:.3f} s, time_usec = {t_us}) within {timeout_s} s")


class PeerTimeoutError(QuadfdiError, TimeoutError):
    """No peer HEARTBEAT arrived within the waiting time."""
