"""Files the user hands to ronaf: identified stiffness (JSON) and the implant placement X_WI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from ronaf.models.errors import FileFormatError, RonafValueError
from ronaf.models.robot import Robot, check_pose
from ronaf.models.stiffness import (
    DEFAULT_KQ,
    DEFAULT_TOOL_K,
    PAPER_K,
    ComplianceModel,
    JointStiffness,
    ToolDiagonal,
    ToolMatrix,
    to_tool_frame,
)

COMPENSATIONS = ("none", "paper", "matrix", "joint")


def read_stiffness(path: str | Path) -> dict:
    """Read a stiffness JSON as written by ``ronaf calibrate stiffness``; checks what it holds."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError as e:
        raise FileFormatError(f"stiffness file not found: {path}") from e
    except json.JSONDecodeError as e:
        raise FileFormatError(f"{path.name} is not JSON: {e}") from e
    if not isinstance(d, dict) or "k" not in d or "C" not in d:
        raise RonafValueError(f"{path.name}: expected at least 'k' (N/m) and 'C' (m/N, tool frame), as ronaf "
                              f"calibrate stiffness writes")
    return d


def compliance_model(which: str, robot: Robot, stiffness: dict | None = None) -> ComplianceModel | None:
    """The compliance model a plan is compensated with.

    Without a stiffness file: paper = Table 1 of the paper; matrix = the tool-frame compliance of the
    default RX90 joint model at the nominal pose; joint = the default RX90 joint model."""
    if which not in COMPENSATIONS:
        raise RonafValueError(f"compensation must be one of {', '.join(COMPENSATIONS)}, got {which!r}")
    if which == "none":
        return None
    if which == "paper":
        return ToolDiagonal(tuple(stiffness["k"]) if stiffness else PAPER_K)
    if which == "matrix":
        if stiffness:
            return ToolMatrix(np.asarray(stiffness["C"], dtype=float))
        q = robot.nominal_q
        return ToolMatrix(to_tool_frame(JointStiffness().compliance_W(robot, q), robot.X_WT(q)[:3, :3]))
    if stiffness is None:
        return JointStiffness(DEFAULT_KQ, DEFAULT_TOOL_K)
    if stiffness.get("kq") is None:
        raise RonafValueError("the stiffness file has no joint model ('kq'): identify from pushes at several poses, "
                              "or use --compensation matrix")
    kq = tuple(np.inf if v is None else float(v) for v in stiffness["kq"])
    return JointStiffness(kq, tuple(stiffness["tool_k"]))


def read_placement(path: str | Path) -> np.ndarray:
    """X_WI (4x4, metres) from a placement file: JSON with "X_WI" (as ``ronaf register`` writes),
    or text with 16 numbers (row-major 4x4, translation in metres)."""
    path = Path(path)
    if not path.is_file():
        raise FileFormatError(f"placement file not found: {path}")
    text = path.read_text()
    try:
        d = json.loads(text)
    except json.JSONDecodeError:
        d = None
    if isinstance(d, dict) and "X_WI" not in d:
        held = ", ".join(k for k in d if k.startswith("X_")) or "no pose"
        how = (" (the implant in the patient reference's frame): compose X_WI with `ronaf calibrate place X_WO.json "
               f"{path.name} --reference POSES --out X_WI.json`") if "X_DI" in d else ""
        raise FileFormatError(f"{path.name}: a placement needs X_WI, the implant in the robot frame; it holds {held}{how}")
    X = None
    if d is not None:
        try:
            X = np.asarray(d["X_WI"] if isinstance(d, dict) else d, dtype=float)
        except (TypeError, ValueError):
            X = None
    if X is None:  # not JSON of a pose: 16 numbers
        try:
            X = np.array(text.replace(",", " ").split(), dtype=float)
        except ValueError as e:
            raise FileFormatError(f"{path.name}: neither JSON with 'X_WI' nor 16 numbers") from e
    if X.size != 16:
        raise RonafValueError(f"{path.name}: a placement is a 4x4 transform (16 numbers), got {X.size}")
    X = check_pose(X.reshape(4, 4), f"{path.name} X_WI")
    if np.linalg.norm(X[:3, 3]) > 2.0:
        raise RonafValueError(f"{path.name}: the implant origin is {np.linalg.norm(X[:3, 3]):.3g} m from the robot base; "
                              "translations must be in metres")
    return X


def read_poses(path: str | Path, units: str = "mm") -> np.ndarray:
    """Tracker poses (N, 4, 4) with translations in metres from a text file: one pose per line as 16
    numbers (row-major 4x4), stacked 4x4 blocks (4 lines of 4 numbers, blank lines allowed), or CSV
    of either (a header line is skipped). Translations are in ``units`` (mm by default)."""
    path = Path(path)
    if units not in ("mm", "m"):
        raise RonafValueError(f"units must be mm or m, got {units!r}")
    if not path.is_file():
        raise FileFormatError(f"pose file not found: {path}")
    rows: list[list[float]] = []
    for no, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").replace(";", " ").split()
        try:
            rows.append([float(v) for v in parts])
        except ValueError:
            if rows:
                raise FileFormatError(f"{path.name} line {no}: not numbers: {line[:60]!r}") from None
            continue  # a header
    if not rows:
        raise FileFormatError(f"{path.name}: no poses")
    widths = {len(r) for r in rows}
    if widths == {16}:
        X = np.array(rows).reshape(-1, 4, 4)
    elif widths == {4}:
        if len(rows) % 4:
            raise RonafValueError(f"{path.name}: {len(rows)} rows of 4 numbers do not make whole 4x4 blocks")
        X = np.array(rows).reshape(-1, 4, 4)
    else:
        raise RonafValueError(f"{path.name}: expected 16 numbers per line or 4x4 blocks, got rows of {sorted(widths)} numbers")
    if not np.allclose(X[:, 3], [0, 0, 0, 1], atol=1e-6):
        raise RonafValueError(f"{path.name}: the last row of every pose must be 0 0 0 1 (are the matrices transposed?)")
    X[:, :3, 3] *= 1e-3 if units == "mm" else 1.0
    return X


def mean_pose(X: np.ndarray) -> np.ndarray:
    """The mean of poses X (N, 4, 4) of one body held still: the mean translation and the rotation
    nearest the mean rotation matrix."""
    from ronaf.models.poses import make_pose, nearest_rotation

    X = np.asarray(X, float)
    return make_pose(nearest_rotation(X[:, :3, :3].mean(axis=0)), X[:, :3, 3].mean(axis=0))


def compose_placement(X_WO: np.ndarray, X_OD: np.ndarray, X_DI: np.ndarray) -> np.ndarray:
    """X_WI, the implant in the robot base frame W: the tracker O in W (robot-tracker registration),
    the patient reference D in O (as the tracker sees it) and the implant I in D (the patient
    registration)."""
    return X_WO @ X_OD @ X_DI

