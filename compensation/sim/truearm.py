"""The simulated arm's truth: its real geometry and its real compliance (simulated cell only).

- ``TrueArm``: the RX90's kinematics with the errors of an uncalibrated arm: every parameter of
  the modified DH table (alpha, a, d, theta0) and the burr's position on the flange off by a seeded
  draw (1-sigma from ``WorldParams``). The encoders read the joint angles exactly as before; the burr
  sits where the true geometry puts it, which nominal forward kinematics misses by a fraction of a
  millimetre to about a millimetre over the workspace.
- ``TrueCompliance``: the deflection of arm and tool under a force at the burr, of another structure
  than any model ronaf identifies: joint stiffnesses of their own (a log-normal spread about the
  nominal table), gear backlash on joints 1-3 (lost motion b tanh(tau / tau_b) on top of tau / k), and
  a tool/holder compliance that is a full 3x3 in the tool frame (x-z coupled, principal axes tilted).
  It is load dependent; the cell asks it for the secant compliance under the last period's force.
"""

from __future__ import annotations

import numpy as np

from ronaf.compensation.sim.simworld import WorldParams
from ronaf.models.chain import chain_fk_jacobian
from ronaf.models.robot import RX90_DH, Robot, dh_transform, rot_y
from ronaf.models.stiffness import DEFAULT_KQ, DEFAULT_TOOL_K, joint_compliance
from ronaf.models.units import MM

DEG = np.pi / 180.0


class TrueArm:
    """Forward kinematics of the arm as it really is: (X_WS, X_WT, J at T) from the joint angles."""

    def __init__(self, dh: tuple[tuple[float, float, float, float], ...], X_NS: np.ndarray, X_NT: np.ndarray) -> None:
        self.dh = tuple(tuple(float(v) for v in row) for row in dh)
        self.M = np.array([dh_transform(*row) for row in self.dh])
        self.X_NS, self.X_NT = np.array(X_NS, float), np.array(X_NT, float)

    @classmethod
    def from_world(cls, p: WorldParams, robot: Robot, rng: np.random.Generator) -> "TrueArm":
        """The nominal RX90 with each DH parameter and the burr's offset drawn about its nominal value."""
        n = len(RX90_DH)
        d_alpha = rng.normal(0.0, p.twist_deg * DEG, n)
        d_a = rng.normal(0.0, p.link_length_mm * MM, n)
        d_d = rng.normal(0.0, p.link_length_mm * MM, n)
        d_th = rng.normal(0.0, p.joint_offset_deg * DEG, n)
        dh = tuple((al + d_alpha[j], a + d_a[j], d + d_d[j], th + d_th[j]) for j, (al, a, d, th) in enumerate(RX90_DH))
        # sensor and burr in the last joint's frame (the flange is that frame for a DH-built arm)
        X_NS, X_NT = (robot.chain[1], robot.chain[2].copy()) if robot.chain is not None else (robot.tool.X_FS, robot.tool.X_FT)
        X_NT[:3, 3] += rng.normal(0.0, p.tool_offset_mm * MM, 3)
        return cls(dh, X_NS, X_NT)

    def fk_sensor_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(X_WS, X_WT, J): sensor and burr poses in W (4x4, m) and the world-aligned 6xn Jacobian at T."""
        return chain_fk_jacobian(np.asarray(q, float), self.M, self.X_NS, self.X_NT)

    def X_WT(self, q: np.ndarray) -> np.ndarray:
        """The burr's true pose in W (4x4, m)."""
        return self.fk_sensor_jacobian(q)[1]


class TrueCompliance:
    """C_W(q, F) (m/N): joints of stiffness kq (N m/rad) with backlash b (rad) taken up over tau_b
    (N m), in series with a full tool-frame compliance C_tool (3x3, m/N). Under the force F the joint
    torques are tau = Jv^T F and joint j turns tau_j / kq_j + b_j tanh(tau_j / tau_b); the secant
    compliance reproduces that deflection for that force."""

    name = "true"

    def __init__(self, kq: np.ndarray, C_tool: np.ndarray, backlash: np.ndarray, tau_b: float) -> None:
        self.inv_kq = 1.0 / np.asarray(kq, float)
        self.C_tool = np.asarray(C_tool, float)
        self.backlash = np.asarray(backlash, float)
        self.tau_b = float(tau_b)

    @classmethod
    def from_world(cls, p: WorldParams, rng: np.random.Generator) -> "TrueCompliance":
        kq = np.asarray(DEFAULT_KQ, float) / p.compliance_scale * np.exp(rng.normal(0.0, p.joint_spread, len(DEFAULT_KQ)))
        c = 1.0 / (np.asarray(DEFAULT_TOOL_K, float) / p.compliance_scale)
        C = np.diag(c)
        C[0, 2] = C[2, 0] = p.tool_coupling * np.sqrt(c[0] * c[2])
        R = rot_y(p.tool_tilt_deg * DEG)
        b = np.zeros(len(kq))
        b[:3] = p.backlash_urad * 1e-6
        return cls(kq, R @ C @ R.T, b, p.backlash_torque_nm)

    def joint_inv_k(self, J: np.ndarray, F_W: np.ndarray | None) -> np.ndarray:
        """The joints' secant compliances (rad/(N m)) under the force F_W (N) at T."""
        if F_W is None or not np.any(self.backlash):
            return self.inv_kq + self.backlash / self.tau_b
        x = (J[:3].T @ F_W) / self.tau_b
        g = np.ones_like(x)
        big = np.abs(x) > 1e-6
        g[big] = np.tanh(x[big]) / x[big]  # tanh(x) / x, 1 at x = 0
        return self.inv_kq + self.backlash * g / self.tau_b

    def compliance_under(self, X_WT: np.ndarray, J: np.ndarray, F_W: np.ndarray | None) -> np.ndarray:
        """The secant compliance C_W (3x3, m/N) at the burr pose X_WT with Jacobian J under F_W (N, W)."""
        return joint_compliance(X_WT, J, self.joint_inv_k(J, F_W), self.C_tool)

    def compliance_from_fk(self, X_WT: np.ndarray, J: np.ndarray) -> np.ndarray:
        """The compliance at zero load (backlash fully compliant)."""
        return self.compliance_under(X_WT, J, None)

    def deflection(self, X_WT: np.ndarray, J: np.ndarray, F_W: np.ndarray) -> np.ndarray:
        """The burr's displacement (m, W) under F_W (N, W)."""
        return self.compliance_under(X_WT, J, F_W) @ np.asarray(F_W, float)
