"""Compliance models: the 3x3 translational compliance at the burr centre T, in W (m/N).

A pure force F_W acting on the burr (contacts only at the tool tip, as in the paper) moves T by
dp_W = C_W(q) @ F_W. Three models:

- ``ToolDiagonal``: the paper's model, diagonal and constant in the tool frame T (Table 1).
- ``ToolMatrix``: a full symmetric 3x3 constant in the tool frame.
- ``JointStiffness``: pose dependent, C_W(q) = Jv Kq^-1 Jv^T + R_WT C_tool R_WT^T, with Jv the
  translational Jacobian at T (virtual-joint method) and C_tool a tool/holder/sensor compliance in
  the tool frame. This is the "true" arm of the simulator.

Default joint stiffnesses (``DEFAULT_KQ``) and tool compliance (``DEFAULT_TOOL_K``) were chosen so
that at the nominal milling pose the tool-frame diagonal of C equals the paper's Table 1 within a few
percent: the joints carry about 85 % of the axial (z) compliance with the ratio
k1 = k2 = 1.5 k3 = 5 k4..6, and the spindle holder's lateral bending carries most of the lateral
(x, y) compliance. The off-diagonal terms come out of the kinematics (x-z coupling through joints 2,
3 and 5).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from ronaf.models.errors import RonafValueError
from ronaf.models.jit import njit, warms_up

# The paper's Table 1, N/m (17.52, 19.27, 86.66 N/mm).
PAPER_K = (17.52e3, 19.27e3, 86.66e3)
# Joint stiffnesses of the simulated RX90, N m/rad.
DEFAULT_KQ = (62.8e3, 62.8e3, 41.85e3, 12.56e3, 12.56e3, 12.56e3)
# Tool, holder and sensor stiffness in the tool frame, N/m (in series with the joints).
DEFAULT_TOOL_K = (20.67e3, 22.44e3, 578.0e3)


class RobotLike(Protocol):
    def fk_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]: ...


class ComplianceModel(Protocol):
    """Anything that gives C_W(q), the 3x3 compliance at T in W (m/N), from q or from an already
    evaluated burr pose X_WT and 6x6 world-aligned Jacobian J at T."""

    name: str

    def compliance_W(self, robot: RobotLike, q: np.ndarray) -> np.ndarray: ...

    def compliance_from_fk(self, X_WT: np.ndarray, J: np.ndarray) -> np.ndarray: ...


class _FromFk:
    """compliance_W(robot, q) through compliance_from_fk (one FK + Jacobian evaluation)."""

    def compliance_W(self, robot: RobotLike, q: np.ndarray) -> np.ndarray:
        return self.compliance_from_fk(*robot.fk_jacobian(q))  # type: ignore[attr-defined]


def _check_k(k: tuple[float, ...] | np.ndarray, n: int, what: str, allow_rigid: bool = False) -> np.ndarray:
    """Stiffnesses > 0; with ``allow_rigid`` +inf (a rigid joint) is accepted too."""
    k = np.asarray(k, dtype=float)
    ok = np.isfinite(k) | (allow_rigid & (k == np.inf))
    if k.shape != (n,) or not np.all(ok) or np.any(np.isnan(k)) or np.any(k <= 0):
        raise RonafValueError(f"{what}: expected {n} {'' if allow_rigid else 'finite '}stiffnesses > 0, got {k}")
    return k


def _check_sym_psd(C: np.ndarray, what: str) -> np.ndarray:
    C = np.asarray(C, dtype=float)
    if C.shape != (3, 3) or not np.all(np.isfinite(C)):
        raise RonafValueError(f"{what}: expected a finite 3x3 matrix, got shape {C.shape}")
    if np.abs(C - C.T).max() > 1e-9 * max(np.abs(C).max(), 1e-30):
        raise RonafValueError(f"{what}: compliance must be symmetric")
    if np.linalg.eigvalsh(C).min() < -1e-12 * np.abs(C).max():
        raise RonafValueError(f"{what}: compliance must be positive semi-definite")
    return 0.5 * (C + C.T)


def to_tool_frame(C_W: np.ndarray, R_WT: np.ndarray) -> np.ndarray:
    """Express a compliance given in W in the tool frame T."""
    return R_WT.T @ C_W @ R_WT


@dataclass(frozen=True)
class ToolDiagonal(_FromFk):
    """Diagonal stiffness (kx, ky, kz) in N/m in the tool frame; the paper's model."""

    k: tuple[float, float, float] = PAPER_K
    name: str = "paper"

    def __post_init__(self) -> None:
        _check_k(self.k, 3, "ToolDiagonal.k")

    @property
    def C_T(self) -> np.ndarray:
        return np.diag(1.0 / np.asarray(self.k, dtype=float))

    def compliance_from_fk(self, X_WT: np.ndarray, J: np.ndarray) -> np.ndarray:
        R = X_WT[:3, :3]
        return R @ self.C_T @ R.T


@dataclass(frozen=True)
class ToolMatrix(_FromFk):
    """Full symmetric compliance C_T (3x3, m/N) in the tool frame."""

    C_T: np.ndarray
    name: str = "matrix"

    def __post_init__(self) -> None:
        object.__setattr__(self, "C_T", _check_sym_psd(self.C_T, "ToolMatrix.C_T"))

    def compliance_from_fk(self, X_WT: np.ndarray, J: np.ndarray) -> np.ndarray:
        R = X_WT[:3, :3]
        return R @ self.C_T @ R.T


@dataclass(frozen=True)
class JointStiffness(_FromFk):
    """Pose-dependent compliance from joint stiffnesses kq (N m/rad; +inf for a rigid joint) plus a
    tool compliance.

    C_W(q) = Jv(q) diag(1/kq) Jv(q)^T + R_WT(q) C_tool R_WT(q)^T.
    """

    kq: tuple[float, ...] = DEFAULT_KQ
    tool_k: tuple[float, float, float] = DEFAULT_TOOL_K
    name: str = "joint"
    C_tool: np.ndarray = field(init=False, repr=False, compare=False)
    inv_kq: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "inv_kq", 1.0 / _check_k(self.kq, len(self.kq), "JointStiffness.kq", allow_rigid=True))
        object.__setattr__(self, "C_tool", np.diag(1.0 / _check_k(self.tool_k, 3, "JointStiffness.tool_k")))

    def compliance_from_fk(self, X_WT: np.ndarray, J: np.ndarray) -> np.ndarray:
        if J.shape != (6, len(self.inv_kq)) or X_WT.shape != (4, 4):
            raise RonafValueError(f"JointStiffness with {len(self.inv_kq)} joints got a Jacobian of shape {J.shape}")
        return joint_compliance(X_WT, J, self.inv_kq, self.C_tool)  # compiled: it runs every cycle


@dataclass(frozen=True)
class Scaled(_FromFk):
    """Another compliance model multiplied by a scalar (the simulator's 'true over nominal')."""

    base: ComplianceModel
    scale: float
    name: str = "scaled"

    def __post_init__(self) -> None:
        if not np.isfinite(self.scale) or self.scale <= 0:
            raise RonafValueError(f"compliance scale must be > 0, got {self.scale}")

    def compliance_from_fk(self, X_WT: np.ndarray, J: np.ndarray) -> np.ndarray:
        return self.scale * self.base.compliance_from_fk(X_WT, J)


def model_to_params(model: ComplianceModel | None) -> dict | None:
    """A compliance model as plan.json records it ({"name": ..., and its parameters in SI}); None
    for none. ``model_from_params`` reads it back."""
    if model is None:
        return None
    d = {"name": model.name}
    for k in ("k", "C_T", "kq", "tool_k"):
        v = getattr(model, k, None)
        if v is not None:
            d[k] = [None if not np.isfinite(x) else float(x) for x in np.ravel(v)] if k != "C_T" else np.asarray(v).tolist()
    return d


def model_from_params(p: dict | None) -> ComplianceModel | None:
    """The compliance model a ``model_to_params`` record describes (None: no model). An unknown
    name, or a missing or malformed parameter: RonafValueError naming it."""
    if not p:
        return None
    name = p.get("name")
    try:
        if name == "joint":
            return JointStiffness(tuple(np.inf if v is None else float(v) for v in p["kq"]), tuple(p["tool_k"]))
        if name == "paper":
            return ToolDiagonal(tuple(p["k"]))
        if name == "matrix":
            return ToolMatrix(np.asarray(p["C_T"], float))
    except KeyError as e:
        raise RonafValueError(f"compensation model {name!r}: parameter {e} is missing") from None
    except (TypeError, ValueError) as e:
        raise RonafValueError(f"compensation model {name!r}: {e}") from None
    raise RonafValueError(f"unknown compensation model {name!r} (known: joint, paper, matrix)")


def compliance_fields(model) -> tuple[np.ndarray, np.ndarray, float]:
    """(inv_kq (nq,), C_T (3, 3), scale) of a compliance model for the compiled step:
    C_W = scale (Jv diag(inv_kq) Jv^T + R_WT C_T R_WT^T)."""
    scale = 1.0
    while hasattr(model, "base") and hasattr(model, "scale"):  # models.stiffness.Scaled
        scale *= float(model.scale)
        model = model.base
    if isinstance(model, JointStiffness):
        return np.asarray(model.inv_kq, float), np.asarray(model.C_tool, float), scale
    if isinstance(model, (ToolDiagonal, ToolMatrix)):
        return None, np.asarray(model.C_T, float), scale
    raise RonafValueError(f"no compiled form of the compliance model {getattr(model, 'name', model)!r} "
                          "(joint, paper, matrix, or one of them scaled)")


# ---------------------------------------------------------------- compiled
@njit(cache=True)
def joint_compliance(X_WT: np.ndarray, J: np.ndarray, inv_kq: np.ndarray, C_tool: np.ndarray) -> np.ndarray:
    """C_W = Jv diag(inv_kq) Jv^T + R_WT C_tool R_WT^T (m/N), Jv the translational rows of J (m/rad),
    inv_kq (n,) rad/(N m), C_tool (3x3, m/N) in the tool frame T."""
    n = J.shape[1]
    C = np.zeros((3, 3))
    RC = np.zeros((3, 3))
    for r in range(3):
        for c in range(3):
            acc = 0.0
            for k in range(3):
                acc += X_WT[r, k] * C_tool[k, c]
            RC[r, c] = acc
    for r in range(3):
        for c in range(r, 3):
            acc = 0.0
            for j in range(n):
                acc += J[r, j] * inv_kq[j] * J[c, j]
            for k in range(3):
                acc += RC[r, k] * X_WT[c, k]
            C[r, c] = acc
            C[c, r] = acc
    return C



@warms_up
def _warm_up() -> None:
    n = 6
    joint_compliance(np.eye(4), np.zeros((6, n)), np.ones(n), np.eye(3))
