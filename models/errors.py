"""ronaf's exception hierarchy: one root, a few typed branches (qpsolvers style)."""

from __future__ import annotations

import math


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


SCALARS = {"float", "int", "bool", "str", "None"}


def checked_value(section: str, key: str, value, annotation: str):
    """A config value checked against its field's annotation ("float", "int | None", "bool", "str",
    ...): the value, or RonafValueError naming the table, the key and what it is instead."""
    kinds = {a.strip() for a in str(annotation).split("|")}
    if value is None and "None" in kinds:
        return None
    if isinstance(value, bool):
        if "bool" in kinds:
            return value
    elif isinstance(value, (int, float)) and kinds & {"float", "int"}:
        if not math.isfinite(value):
            raise RonafValueError(f"[{section}] {key} = {value!r}: a finite number expected")
        if "int" in kinds and "float" not in kinds and value != int(value):
            raise RonafValueError(f"[{section}] {key} = {value!r}: a whole number expected")
        return int(value) if "float" not in kinds else float(value)
    elif isinstance(value, str) and "str" in kinds:
        return value
    want = " or ".join(sorted({"bool": "true/false", "float": "a number", "int": "a whole number", "str": "a string"}.get(k, k)
                              for k in kinds if k != "None"))
    raise RonafValueError(f"[{section}] {key} = {value!r}: {want} expected")


def is_scalar(annotation) -> bool:
    """Whether a dataclass field's annotation (a string, as ``from __future__ import annotations``
    leaves it) is one ``checked_value`` checks: float, int, bool, str, or a union of them with None."""
    return isinstance(annotation, str) and {a.strip() for a in annotation.split("|")} <= SCALARS
