"""Stiffness identification from push experiments (the paper's: tool against a rigid obstacle).

Data: samples of force F (N) and displacement d (m) of the burr centre, both in the tool frame T,
optionally with the joint configuration q (rad) of each sample. Three models, all linear least
squares:

- diagonal (the paper): d_i = F_i / k_i per axis, 1/k_i = sum(F_i d_i) / sum(F_i^2);
- matrix: d = C F with C a symmetric 3x3 (fit, then symmetrised);
- joint: d_T = R^T Jv diag(1/kq) Jv^T R F + diag(c_tool) F, non-negative in (1/kq, c_tool), which
  needs samples from several poses. The last joint turns the tool about an axis fixed in the tool
  frame, so its deflection at T is always along the same tool axis (tool y for the RX90 tool) and
  cannot be told apart from the tool's own compliance there: it is folded into the tool term and
  reported as rigid (kq6 = inf, null in JSON). The model predicts the same deflection either way.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.optimize import nnls

from ronaf.models.errors import FileFormatError, IdentificationError
from ronaf.models.robot import Robot
from ronaf.models.stiffness import JointStiffness, ToolDiagonal, ToolMatrix


@dataclass(frozen=True)
class PushData:
    """Samples of F_T (N, 3) [N] and d_T (N, 3) [m] in the tool frame, and optional q (N, 6) [rad]."""

    F: np.ndarray
    d: np.ndarray
    q: np.ndarray | None = None

    def __post_init__(self) -> None:
        F, d = np.asarray(self.F, float), np.asarray(self.d, float)
        if F.ndim != 2 or F.shape[1] != 3 or d.shape != F.shape:
            raise IdentificationError(f"forces and displacements must be (N, 3) each, got {F.shape} and {d.shape}")
        if not (np.all(np.isfinite(F)) and np.all(np.isfinite(d))):
            raise IdentificationError("forces or displacements contain NaN or inf")
        if self.q is not None:
            q = np.asarray(self.q, float)
            if q.shape != (len(F), 6) or not np.all(np.isfinite(q)):
                raise IdentificationError(f"q must be (N, 6) finite, got {q.shape}")


def _csv_columns(path: str | Path, need: list[str], optional: list[str], error: type[Exception]) -> dict[str, np.ndarray]:
    """The columns ``need`` (and ``optional``, when all of them are there) of a CSV file as floats;
    a missing file or column, a value that is not a number or no rows: ``error`` naming it."""
    path = Path(path)
    if not path.is_file():
        raise error(f"file not found: {path}")
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        cols = reader.fieldnames or []
        missing = [c for c in need if c not in cols]
        if missing:
            raise error(f"{path.name}: missing columns {missing} (have {cols})")
        names = need + (optional if optional and all(c in cols for c in optional) else [])
        rows = list(reader)
    try:
        arr = np.array([[float(r[c]) for c in names] for r in rows])
    except (ValueError, TypeError) as e:
        raise error(f"{path.name}: non-numeric value ({e})") from e
    if len(arr) == 0:
        raise error(f"{path.name}: no samples")
    return {c: arr[:, i] for i, c in enumerate(names)}


def read_push_csv(path: str | Path) -> PushData:
    """Read columns fx,fy,fz,dx,dy,dz (tool frame, N and m) and optional q1..q6 (rad)."""
    q_cols = [f"q{i}" for i in range(1, 7)]
    c = _csv_columns(path, ["fx", "fy", "fz", "dx", "dy", "dz"], q_cols, IdentificationError)
    q = np.stack([c[k] for k in q_cols], axis=1) if "q1" in c else None
    return PushData(np.stack([c["fx"], c["fy"], c["fz"]], axis=1), np.stack([c["dx"], c["dy"], c["dz"]], axis=1), q)


def read_tool_bench_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(loads (n,) N, displacements (n,) m) from a tool bench's CSV with the columns load_n and
    displacement_mm (``lateral_compliance_fit``'s input)."""
    c = _csv_columns(path, ["load_n", "displacement_mm"], [], FileFormatError)
    return c["load_n"], c["displacement_mm"] * 1e-3


@dataclass(frozen=True)
class Identified:
    """Result: k (N/m, tool-frame diagonal), C (3x3 m/N, tool frame, full fit), r2 per axis of the
    matrix fit, residual RMS (m), and kq (N m/rad) + tool_k (N/m) when the joint model was fitted."""

    k: np.ndarray
    C: np.ndarray
    r2: np.ndarray
    rms_residual: float
    rms_residual_diag: float
    linearity: float
    n: int
    kq: np.ndarray | None = None
    tool_k: np.ndarray | None = None
    rms_residual_joint: float | None = None
    r2_joint: np.ndarray | None = None
    notes: list = field(default_factory=list)
    max_residual: float = 0.0  # m, the matrix model's largest residual over the samples
    max_residual_joint: float | None = None

    @property
    def choice(self) -> tuple[str, str]:
        """(model, why): the model a user should compensate with, judged by the residual. The joint
        model where it was fitted and explains the pushes at least as well as the constant 3x3 (it
        also follows the pose); else the 3x3 matrix, with the reason."""
        if self.kq is None:
            why = next((n for n in self.notes if "joint model" in n), "the joint model was not fitted")
            return "matrix", why
        if self.rms_residual_joint <= self.rms_residual:
            return "joint", (f"joint model residual {self.rms_residual_joint * 1e3:.4f} mm RMS <= 3x3 "
                             f"{self.rms_residual * 1e3:.4f} mm")
        return "matrix", (f"the 3x3 model fits better ({self.rms_residual * 1e3:.4f} mm RMS against the joint model's "
                          f"{self.rms_residual_joint * 1e3:.4f} mm)")

    def model(self, which: str):
        """The compliance model of a kind: 'paper' (diagonal), 'matrix' or 'joint'."""
        if which == "paper":
            return ToolDiagonal(tuple(self.k))
        if which == "matrix":
            return ToolMatrix(self.C)
        if which == "joint":
            if self.kq is None:
                raise IdentificationError("the joint model was not identified (needs samples with q from several poses)")
            return JointStiffness(tuple(self.kq), tuple(self.tool_k))
        raise IdentificationError(f"unknown model {which!r}")

    def to_json(self) -> dict:
        model, why = self.choice
        r2 = self.r2_joint if model == "joint" else self.r2
        d = {"model": model, "model_reason": why, "r2_model": float(np.min(r2)),
             "max_residual_model_m": float(self.max_residual_joint if model == "joint" else self.max_residual),
             "units": {"k": "N/m", "C": "m/N", "kq": "N m/rad"},
             "frame": "T (tool)", "k": self.k.tolist(), "C": self.C.tolist(), "r2": self.r2.tolist(),
             "rms_residual_m": self.rms_residual, "rms_residual_diag_m": self.rms_residual_diag,
             "linearity": self.linearity, "n_samples": self.n, "notes": self.notes}
        if self.kq is not None:
            d |= {"kq": [None if not np.isfinite(v) else float(v) for v in self.kq], "tool_k": self.tool_k.tolist(),
                  "rms_residual_joint_m": self.rms_residual_joint, "r2_joint": self.r2_joint.tolist()}
        return d


def identify(data: PushData, robot: Robot | None = None, min_samples: int = 6) -> Identified:
    """Fit the diagonal, the matrix and (when q is given from >= 2 poses) the joint model."""
    F, d = np.asarray(data.F, float), np.asarray(data.d, float)
    n = len(F)
    if n < min_samples:
        raise IdentificationError(f"{n} samples cannot determine a 3x3 compliance; give at least {min_samples}")
    sv = np.linalg.svd(F, compute_uv=False)
    if sv[-1] < 1e-3 * sv[0]:
        raise IdentificationError(
            "the forces span fewer than three directions (degenerate push directions); push along tool x, y and z")
    for i, ax in enumerate("xyz"):
        if np.sum(F[:, i] ** 2) < 1e-6 * np.sum(F**2):
            raise IdentificationError(f"no force along tool {ax}: the diagonal model cannot be identified")
    k = np.sum(F**2, axis=0) / np.sum(F * d, axis=0)
    if np.any(k <= 0):
        raise IdentificationError(f"displacement opposes force on some axis (k = {k}); check signs and frames")
    Ct, *_ = np.linalg.lstsq(F, d, rcond=None)
    C = 0.5 * (Ct.T + Ct)
    res = d - F @ C.T
    ss_tot = np.sum((d - d.mean(0)) ** 2, axis=0)
    r2 = 1.0 - np.sum(res**2, axis=0) / np.maximum(ss_tot, 1e-30)
    res_diag = d - F / k
    # linearity: refit with an extra quadratic term |F| F; what it explains beyond the linear fit
    Fq = np.hstack([F, np.linalg.norm(F, axis=1, keepdims=True) * F])
    Bq, *_ = np.linalg.lstsq(Fq, d, rcond=None)
    rms_lin = np.sqrt(np.mean(np.sum((d - F @ Ct) ** 2, 1)))
    rms_quad = np.sqrt(np.mean(np.sum((d - Fq @ Bq) ** 2, 1)))
    signal = np.sqrt(np.mean(np.sum(d**2, 1)))
    quad = float(max(rms_lin - rms_quad, 0.0) / max(signal, 1e-30))
    notes = []
    if round(float(np.min(r2)), 3) < 0.95:  # judged as said: to the digits printed
        notes.append(f"the constant tool-frame models fit poorly (R^2 {np.min(r2):.3f} < 0.95): noisy or non-linear "
                     "data, or samples from poses of different stiffness")
    if quad > 0.02:
        notes.append(f"non-linear: a quadratic term explains {quad * 100:.1f} % of the displacement")
    out = dict(k=k, C=C, r2=r2, rms_residual=float(np.sqrt(np.mean(np.sum(res**2, 1)))),
               max_residual=float(np.linalg.norm(res, axis=1).max()),
               rms_residual_diag=float(np.sqrt(np.mean(np.sum(res_diag**2, 1)))), linearity=float(quad), n=n, notes=notes)
    if data.q is not None:
        q = np.asarray(data.q, float)
        poses = np.unique(np.round(q, 6), axis=0)
        if len(poses) >= 2:
            robot = robot or Robot()
            rows, rhs = [], []
            for Fi, di, qi in zip(F, d, q):
                X, J = robot.fk_jacobian(qi)
                G = X[:3, :3].T @ J[:3, :-1]  # tool-frame translational Jacobian of joints 1..n-1
                rows.append(np.hstack([G * (G.T @ Fi)[None, :], np.diag(Fi)]))
                rhs.append(di)
            M, b = np.vstack(rows), np.concatenate(rhs)
            nj = M.shape[1] - 3
            scale = np.linalg.norm(M, axis=0)
            sv = np.linalg.svd(M / np.maximum(scale, 1e-30), compute_uv=False)
            if sv[-1] < 1e-3 * sv[0]:
                notes.append(f"joint model not identifiable from these {len(poses)} poses (condition {sv[0] / sv[-1]:.3g}); "
                             "vary joints 4-6 more; diagonal and matrix only")
            else:
                x, _ = nnls(M / scale, b)
                x = x / scale
                c_j, c_t = x[:nj], x[nj:]
                if np.any(c_j <= 0) or np.any(c_t <= 0):
                    notes.append("joint model degenerate (a compliance came out zero); diagonal and matrix only")
                else:
                    rj = (b - M @ x).reshape(-1, 3)
                    r2j = 1.0 - np.sum(rj**2, axis=0) / np.maximum(ss_tot, 1e-30)
                    out |= dict(kq=np.append(1.0 / c_j, np.inf), tool_k=1.0 / c_t, r2_joint=r2j,
                                rms_residual_joint=float(np.sqrt(np.mean(np.sum(rj**2, 1)))),
                                max_residual_joint=float(np.linalg.norm(rj, axis=1).max()))
        else:
            notes.append("all samples from one pose: the joint model needs at least two")
    return Identified(**out)



def lateral_compliance_fit(F: np.ndarray, d: np.ndarray) -> tuple[float, float]:
    """The compliance (m/N) of a tool across its axis from a bench experiment: loads F (N) on the
    ball across the shank with the spindle clamped, and the ball's displacement d (m) along each load
    (a dial indicator): the least-squares slope through the origin, and its RMS residual (m).
    Fewer than two loads, a load of zero throughout or a negative slope: IdentificationError."""
    F, d = np.asarray(F, float).ravel(), np.asarray(d, float).ravel()
    if F.shape != d.shape or len(F) < 2 or not (np.all(np.isfinite(F)) and np.all(np.isfinite(d))):
        raise IdentificationError("the tool bench needs at least two finite (load, displacement) pairs of the same length")
    if np.sum(F * F) <= 0:
        raise IdentificationError("the tool bench's loads are all zero")
    c = float(np.sum(F * d) / np.sum(F * F))
    if c < 0:
        raise IdentificationError(f"the ball moved against the load ({c * 1e6:.2f} um/N): check the dial indicator's sign")
    return c, float(np.sqrt(np.mean((d - c * F) ** 2)))
