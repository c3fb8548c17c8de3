"""Exceptions of the design pipeline (one module, each a subclass of the right built-in)."""

from __future__ import annotations


class QuadfdiError(Exception):
    """Base class of every error quadfdi raises on purpose."""


class AirframeError(QuadfdiError, ValueError):
    """An airframe file is missing, unreadable, or has a bad field (message names both)."""


class InfeasibleLMIError(QuadfdiError, RuntimeError):
    """An LMI synthesis found no solution.  ``which`` names the LMI, ``hint`` what to relax."""

    def __init__(self, which: str, status: str, hint: str) -> None:
        self.which, self.status, self.hint = which, status, hint
        super().__init__(f"LMI '{which}' not solved (solver status: {status}). {hint}")


class GainsFileError(QuadfdiError, ValueError):
    """A gains file is unreadable, of an unknown schema version, or inconsistent."""


class CertificateError(QuadfdiError, RuntimeError):
    """A gain set failed its independent certificate check."""


class SigningKeyError(QuadfdiError, ValueError):
    """A MAVLink signing key file is missing, empty or unreadable (message names the file)."""
