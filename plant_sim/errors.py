"""Exceptions of the plant simulator (one module; each subclasses the right built-in)."""

from __future__ import annotations

from design.errors import QuadfdiError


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
