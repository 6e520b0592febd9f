"""The simulated world of a dry run: its true parameters ([sim]), where the implant really is, the patient's drift, the simulated cell with the cutting force on the true stock."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.models.cell import MillingForce, SimCell
from ronaf.models.errors import RonafValueError
from ronaf.models.milling import MATERIALS, CuttingForceModel, HeightMap
from ronaf.models.poses import invert_pose, make_pose
from ronaf.models.sensors import TrackerConfig
from ronaf.models.stiffness import JointStiffness, Scaled

MM = 1e-3


VARIANTS = ("none", "paper", "precomp", "full")


@dataclass(frozen=True)
class SimTruth:
    """The simulated world's true parameters ([sim] table)."""

    seed: int = 0
    force_scale: float = 1.2
    compliance_scale: float = 1.1
    tracker_noise_mm: float = 0.05
    drift_mm: float = 0.1
    drift_time_s: float = 60.0

    @classmethod
    def from_config(cls, cfg: dict) -> "SimTruth":
        sim = cfg.get("sim", {})
        unknown = set(sim) - set(cls.__dataclass_fields__)
        if unknown:
            raise RonafValueError(f"[sim]: unknown keys {sorted(unknown)} (known: {sorted(cls.__dataclass_fields__)})")
        t = cls(**sim)
        if not (t.force_scale > 0 and t.compliance_scale > 0 and t.tracker_noise_mm >= 0 and t.drift_time_s > 0):
            raise RonafValueError("[sim]: force_scale and compliance_scale must be > 0, tracker_noise_mm >= 0")
        return t


def true_X_WI(robot) -> np.ndarray:
    """Where the implant really is: a little off the nominal pose, turned 8 degrees about z."""
    c, s = np.cos(np.radians(8)), np.sin(np.radians(8))
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return make_pose(R, robot.X_WT(robot.nominal_q)[:3, 3] + np.array([0.004, -0.003, -0.002]))


_EYE4 = np.eye(4)


@dataclass(frozen=True)
class LinearDrift:
    """The patient's slow shift in W: along x by ``d`` (m), linearly over ``T`` (s), then held."""

    d: float
    T: float

    def __call__(self, t: float) -> np.ndarray:
        """The shift at time t (s) as a 4x4 applied in W."""
        X = _EYE4.copy()  # asked once per period: np.eye alone costs 2 us
        X[0, 3] = self.d * min(t / self.T, 1.0)
        return X

    def many(self, t: np.ndarray) -> np.ndarray:
        """The shifts at the times t (n,), (n, 4, 4) at once."""
        X = np.tile(np.eye(4), (len(t), 1, 1))
        X[:, 0, 3] = self.d * np.minimum(np.asarray(t, float) / self.T, 1.0)
        return X


def make_cell(truth: SimTruth, X_WI: np.ndarray, dt: float = 0.004) -> SimCell:
    drift = LinearDrift(truth.drift_mm * MM, truth.drift_time_s) if truth.drift_mm else None
    cell = SimCell(compliance=Scaled(JointStiffness(), truth.compliance_scale), dt=dt, seed=truth.seed, drift=drift,
                   tracker_config=TrackerConfig(noise_rms=truth.tracker_noise_mm * MM))
    cell.X_WD0 = X_WI @ make_pose(np.eye(3), np.array([0.03, 0.02, 0.0]))  # the patient DRB on the skull
    return cell


def true_stock(plan: StreamPlan, r: float, res: float = 0.1e-3) -> HeightMap:
    """Fresh bone (flat at z = 0 in I) over the bed plus a margin."""
    lo, hi = plan.p_I[:, :2].min(0) - r - 1e-3, plan.p_I[:, :2].max(0) + r + 1e-3
    return HeightMap.flat(lo, hi, res)


def attach_true_force(cell: SimCell, plan: StreamPlan, X_WI_true: np.ndarray, force_scale: float, material: str,
                      tool_radius: float) -> HeightMap:
    """Make the cell's force the cutting model on the stock the burr really meets (true over nominal
    ``force_scale``), in the implant frame that moves with the patient's DRB; return the stock."""
    X_DW0 = invert_pose(cell.X_WD0)
    X_WI_at = lambda t: cell.X_WD(t) @ X_DW0 @ X_WI_true  # noqa: E731
    stock = true_stock(plan, tool_radius)
    cell.force = MillingForce(stock, X_WI_at, CuttingForceModel(MATERIALS[material], tool_radius, force_scale), plan.dt)
    return stock


def variant_cell(plan: StreamPlan, truth: SimTruth, X_WI_true: np.ndarray, material: str,
                 tool_radius: float) -> tuple[SimCell, HeightMap]:
    """A fresh simulated cell cutting fresh bone, the arm at the plan's first setpoint."""
    cell = make_cell(truth, X_WI_true, plan.dt)
    stock = attach_true_force(cell, plan, X_WI_true, truth.force_scale, material, tool_radius)
    cell.reset(plan.q[0])
    return cell, stock
