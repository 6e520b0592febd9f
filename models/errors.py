"""ronaf's exception hierarchy: one root, a few typed branches (qpsolvers style)."""

from __future__ import annotations


class RonafError(Exception):
    """Root of every error ronaf raises on purpose."""


class RonafValueError(RonafError, ValueError):
    """An input was malformed, out of range or physically implausible; the message says which."""


class GeometryError(RonafValueError):
    """A shape cannot be milled as given (not a volume, nothing below the surface, ...)."""


class UnreachableError(RonafError):
    """A target cannot be reached by the robot; ``problem`` carries what was asked."""

    def __init__(self, message: str, problem: dict | None = None) -> None:
        super().__init__(message)
        self.problem = problem or {}


class IdentificationError(RonafValueError):
    """Data cannot determine the model asked for."""


class CalibrationError(RonafValueError):
    """Calibration data are degenerate (static pivot, collinear points, too little spread)."""


class InternalError(RonafError):
    """ronaf broke one of its own rules (an illegal state change, an inconsistent plan): a bug, not
    bad input; the stream goes to a safe state."""


class FileFormatError(RonafValueError):
    """A file ronaf reads (plan directory, calibration JSON, TOML, CSV, mesh) is missing, unreadable
    or lacks a field; the message names the file and the field."""
