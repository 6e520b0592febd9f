"""The robot: a Pinocchio model of a serial arm plus the milling tool mounted on its flange.

Frames (ARCHITECTURE.md): W robot base, F flange, S force/torque sensor, T tool centre point
(centre of the spherical burr). The tool axis is +z of T and points from the burr to the spindle.

The reference arm is the Staeubli RX90 built from the modified DH table of FACTS.md. Any URDF
works the same way: give its path and the name of the flange frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property
from pathlib import Path

import numpy as np
import pinocchio as pin

from ronaf.models.chain import chain_fk_jacobian
from ronaf.models.errors import RonafValueError
from ronaf.models.poses import check_pose, invert_pose, make_pose, rot_x, rot_y, rot_z  # noqa: F401 (re-exported)

RX90_URDF = Path(__file__).with_name("rx90.urdf")

# Modified DH (Craig) of the RX90B: (alpha [rad], a [m], d [m], theta0 [rad]) per joint.
RX90_DH: tuple[tuple[float, float, float, float], ...] = tuple(
    (np.deg2rad(al), a, d, np.deg2rad(th))
    for al, a, d, th in (
        (0.0, 0.0, 0.420, 0.0),
        (-90.0, 0.0, 0.0, -90.0),
        (0.0, 0.450, 0.0, -90.0),
        (-90.0, 0.0, 0.450, 0.0),
        (90.0, 0.0, 0.0, 0.0),
        (-90.0, 0.0, 0.085, 180.0),
    )
)
RX90_Q_LIMITS_DEG = ((-160, 160), (-137.5, 137.5), (-142.5, 142.5), (-270, 270), (-105, 120), (-270, 270))
RX90_V_MAX_DEG = (356.0, 356.0, 296.0, 409.0, 480.0, 1125.0)  # unverified datasheet values
# Plausible link masses [kg] (about 110 kg in all) and torque limits [N m] for the dynamics.
RX90_MASS = (26.0, 30.0, 14.0, 6.0, 2.5, 0.8)
RX90_EFFORT = (350.0, 350.0, 180.0, 50.0, 50.0, 30.0)


def dh_transform(alpha: float, a: float, d: float, theta: float) -> np.ndarray:
    """Modified DH placement RotX(alpha) TransX(a) TransZ(d) RotZ(theta) as a 4x4 (m, rad)."""
    ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
    return np.array(
        [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -sa * d],
            [st * sa, ct * sa, ca, ca * d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def _rpy(R: np.ndarray) -> tuple[float, float, float]:
    """URDF roll-pitch-yaw (R = Rz(y) Ry(p) Rx(r)) of a rotation matrix."""
    p = float(np.arcsin(np.clip(-R[2, 0], -1.0, 1.0)))
    if abs(np.cos(p)) > 1e-9:
        r = float(np.arctan2(R[2, 1], R[2, 2]))
        y = float(np.arctan2(R[1, 0], R[0, 0]))
    else:  # gimbal lock: put everything in yaw
        r = 0.0
        y = float(np.arctan2(-R[0, 1], R[1, 1]))
    return r, p, y


def _box_inertia(m: float, lx: float, ly: float, lz: float) -> tuple[float, float, float]:
    return (m * (ly**2 + lz**2) / 12, m * (lx**2 + lz**2) / 12, m * (lx**2 + ly**2) / 12)


def dh_to_urdf(
    name: str,
    dh: tuple[tuple[float, float, float, float], ...],
    q_limits: tuple[tuple[float, float], ...],
    v_max: tuple[float, ...],
    mass: tuple[float, ...],
    effort: tuple[float, ...],
) -> str:
    """URDF text of a serial revolute arm from a modified DH table (angles in rad, lengths in m).

    Joint j's origin is the constant part RotX(alpha) TransX(a) TransZ(d) RotZ(theta0); it turns
    about its z axis. The flange is the frame of the last link. Link j's centre of mass sits half
    way to the next joint, with the inertia of a box of plausible size.
    """
    lines = ['<?xml version="1.0"?>', f'<robot name="{name}">', '  <link name="base_link"/>']
    n = len(dh)
    for j in range(n):
        al, a, d, th = dh[j]
        X = dh_transform(al, a, d, th)
        xyz = X[:3, 3]
        r, p, y = _rpy(X[:3, :3])
        nxt = dh_transform(*dh[j + 1]) if j + 1 < n else np.eye(4)
        com = 0.5 * nxt[:3, 3]
        length = max(float(np.linalg.norm(nxt[:3, 3])), 0.08)
        ixx, iyy, izz = _box_inertia(mass[j], 0.12, 0.12, length)
        lo, hi = q_limits[j]
        lines += [
            f'  <joint name="joint{j + 1}" type="revolute">',
            f'    <parent link="{"base_link" if j == 0 else f"link{j}"}"/>',
            f'    <child link="link{j + 1}"/>',
            f'    <origin xyz="{xyz[0]:.12g} {xyz[1]:.12g} {xyz[2]:.12g}" rpy="{r:.15g} {p:.15g} {y:.15g}"/>',
            '    <axis xyz="0 0 1"/>',
            f'    <limit lower="{lo:.12g}" upper="{hi:.12g}" velocity="{v_max[j]:.12g}" effort="{effort[j]:.12g}"/>',
            "  </joint>",
            f'  <link name="link{j + 1}">',
            "    <inertial>",
            f'      <origin xyz="{com[0]:.6g} {com[1]:.6g} {com[2]:.6g}" rpy="0 0 0"/>',
            f'      <mass value="{mass[j]:.6g}"/>',
            f'      <inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/>',
            "    </inertial>",
            "  </link>",
        ]
    lines.append("</robot>")
    return "\n".join(lines) + "\n"


def rx90_urdf_text() -> str:
    """The RX90 URDF as generated from FACTS.md (what models/rx90.urdf holds)."""
    return dh_to_urdf(
        "staubli_rx90",
        RX90_DH,
        tuple((np.deg2rad(lo), np.deg2rad(hi)) for lo, hi in RX90_Q_LIMITS_DEG),
        tuple(np.deg2rad(v) for v in RX90_V_MAX_DEG),
        RX90_MASS,
        RX90_EFFORT,
    )


@dataclass(frozen=True)
class ToolGeometry:
    """Where the F/T sensor and the burr sit relative to the flange (all lengths in m).

    The sensor frame S is the flange frame shifted by ``sensor_thickness`` along flange z. The
    spindle lies perpendicular to the flange axis: its axis is parallel to flange x at height
    ``spindle_offset`` above the sensor face, and the burr centre T sits ``lever`` along flange +x.
    The tool axis (+z of T) points from the burr back to the spindle, i.e. along flange -x; x of T
    is the flange z axis. The distance sensor -> burr centre is hypot(lever, spindle_offset)
    (about 130 mm by default, the paper's lever arm). ``burr_radius`` is the ball radius.
    """

    sensor_thickness: float = 0.035
    spindle_offset: float = 0.035
    lever: float = 0.125
    burr_radius: float = 0.00225

    def __post_init__(self) -> None:
        for k in ("sensor_thickness", "spindle_offset", "lever", "burr_radius"):
            v = getattr(self, k)
            if not np.isfinite(v) or v < 0:
                raise RonafValueError(f"ToolGeometry.{k} must be a finite length >= 0 m, got {v}")
        if self.burr_radius <= 0 or self.burr_radius > 0.02:
            raise RonafValueError(f"ToolGeometry.burr_radius must be in (0, 0.02] m, got {self.burr_radius}")

    @property
    def X_FS(self) -> np.ndarray:
        """Sensor frame in the flange frame."""
        return make_pose(np.eye(3), np.array([0.0, 0.0, self.sensor_thickness]))

    @property
    def R_FT(self) -> np.ndarray:
        """Tool orientation in the flange frame: x_T = z_F, y_T = y_F, z_T = -x_F."""
        return np.array([[0.0, 0.0, -1.0], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]])

    @property
    def X_ST(self) -> np.ndarray:
        """Burr centre T in the sensor frame."""
        return make_pose(self.R_FT, np.array([self.lever, 0.0, self.spindle_offset]))

    @property
    def X_FT(self) -> np.ndarray:
        """Burr centre T in the flange frame."""
        return self.X_FS @ self.X_ST

    @property
    def sensor_to_tip(self) -> float:
        """Lever arm from the sensor origin to the burr centre (m)."""
        return float(np.hypot(self.lever, self.spindle_offset))


# Nominal milling pose: burr 0.58 m in front of the base at 0.25 m height, tool axis vertical (up).
NOMINAL_P_WT = np.array([0.58, 0.0, 0.25])
NOMINAL_SEED_Q = np.deg2rad([0.0, 35.0, 105.0, 0.0, 40.0, 0.0])


@dataclass
class Robot:
    """A serial arm with the milling tool: FK, Jacobians and limits (SI units, frames in names).

    Pinocchio's model and data are kept inside; every method is a pure function of q.
    """

    urdf: Path = RX90_URDF
    flange_frame: str = "link6"
    tool: ToolGeometry = field(default_factory=ToolGeometry)
    compiled: bool = True  # use the compiled chain kernel where the arm is a revolute-z chain

    def __post_init__(self) -> None:
        path = Path(self.urdf)
        if not path.is_file():
            raise RonafValueError(f"URDF not found: {path}")
        self.model = pin.buildModelFromUrdf(str(path))
        if not self.model.existFrame(self.flange_frame):
            raise RonafValueError(f"frame {self.flange_frame!r} not in {path.name}")
        fid = self.model.getFrameId(self.flange_frame)
        parent = self.model.frames[fid].parentJoint
        base_placement = self.model.frames[fid].placement
        for name, X in (("sensor", self.tool.X_FS), ("tcp", self.tool.X_FT)):
            placement = base_placement * pin.SE3(X[:3, :3].copy(), X[:3, 3].copy())
            self.model.addFrame(pin.Frame(name, parent, fid, placement, pin.FrameType.OP_FRAME))
        self.data = self.model.createData()
        self._q_shape = (int(self.model.nq),)
        self.fid_flange = fid
        self.fid_sensor = self.model.getFrameId("sensor")
        self.fid_tcp = self.model.getFrameId("tcp")
        self.chain = self._chain_constants() if self.compiled else None

    def _chain_constants(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(M, X_NS, X_NT) for models.chain.chain_fk_jacobian when the arm is a serial chain of
        revolute joints about their z axes carrying the sensor and the burr on its last joint (the
        RX90 and any DH-built URDF); None otherwise (Pinocchio then does the kinematics)."""
        m = self.model
        n = m.njoints - 1
        if n < 1 or any(m.parents[j] != j - 1 for j in range(1, n + 1)) or \
                any(m.joints[j].shortname() != "JointModelRZ" for j in range(1, n + 1)):
            return None
        if m.frames[self.fid_sensor].parentJoint != n or m.frames[self.fid_tcp].parentJoint != n:
            return None
        M = np.array([m.jointPlacements[j].homogeneous for j in range(1, n + 1)])
        return M, m.frames[self.fid_sensor].placement.homogeneous.copy(), m.frames[self.fid_tcp].placement.homogeneous.copy()

    @property
    def nq(self) -> int:
        return int(self.model.nq)

    @property
    def joint_names(self) -> tuple[str, ...]:
        """The URDF's joint names, in the order of q."""
        return tuple(str(n) for n in self.model.names[1:])

    @property
    def q_min(self) -> np.ndarray:
        """Lower joint limits (rad)."""
        return np.array(self.model.lowerPositionLimit)

    @property
    def q_max(self) -> np.ndarray:
        """Upper joint limits (rad)."""
        return np.array(self.model.upperPositionLimit)

    @cached_property
    def v_max(self) -> np.ndarray:
        """Joint speed limits (rad/s)."""
        v = np.array(self.model.velocityLimit)
        v.setflags(write=False)
        return v

    @cached_property
    def q_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(q_min, q_max) as read-only arrays, for hot loops (rad)."""
        lo, hi = self.q_min, self.q_max
        lo.setflags(write=False)
        hi.setflags(write=False)
        return lo, hi

    def _q(self, q: np.ndarray) -> np.ndarray:
        if type(q) is not np.ndarray or q.dtype != np.float64:  # this runs several times per cycle
            q = np.asarray(q, dtype=float)
        if q.shape != self._q_shape:
            raise RonafValueError(f"q must have shape ({self.nq},), got {q.shape}")
        # q . q is finite exactly when every entry is (joint angles are far below overflow); one
        # scalar test instead of an array of flags
        if not math.isfinite(q.dot(q)):
            raise RonafValueError("q contains NaN or inf")
        return q

    def within_limits(self, q: np.ndarray, margin: float = 0.0) -> bool:
        """True when every joint is inside its limits shrunk by ``margin`` (rad)."""
        q = self._q(q)
        return bool(np.all(q >= self.q_min + margin) and np.all(q <= self.q_max - margin))

    def _update(self, q: np.ndarray) -> None:
        pin.framesForwardKinematics(self.model, self.data, q)

    def fk(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X_WF, X_WT): flange and burr-centre poses in the base frame W (4x4, m)."""
        self._update(self._q(q))
        return (self.data.oMf[self.fid_flange].homogeneous.copy(), self.data.oMf[self.fid_tcp].homogeneous.copy())

    def X_WT(self, q: np.ndarray) -> np.ndarray:
        """Burr-centre pose in W (4x4, m)."""
        return self.fk_sensor_jacobian(q)[1]

    def X_WS(self, q: np.ndarray) -> np.ndarray:
        """Force/torque sensor frame in W (4x4, m)."""
        return self.fk_sensor_jacobian(q)[0]

    def fk_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(X_WT, J) with J the 6x6 Jacobian of T, world-aligned: rows v_WT (m/s) then w_WT (rad/s)."""
        _, X_WT, J = self.fk_sensor_jacobian(q)
        return X_WT, J

    def fk_sensor_jacobian(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(X_WS, X_WT, J at T) from one kinematics pass (for the streaming loop)."""
        q = self._q(q)
        if self.chain is not None:
            return chain_fk_jacobian(q, *self.chain)
        return self.fk_sensor_jacobian_pinocchio(q)

    def fk_sensor_jacobian_pinocchio(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """fk_sensor_jacobian through Pinocchio (the reference the compiled kernel is tested against)."""
        q = self._q(q)
        pin.computeJointJacobians(self.model, self.data, q)
        pin.updateFramePlacements(self.model, self.data)
        J = pin.getFrameJacobian(self.model, self.data, self.fid_tcp, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED)
        return (self.data.oMf[self.fid_sensor].homogeneous.copy(), self.data.oMf[self.fid_tcp].homogeneous.copy(), np.array(J))

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """6x6 world-aligned Jacobian at T (linear rows first)."""
        return self.fk_jacobian(q)[1]

    def ik_pose(
        self,
        X_WT_target: np.ndarray,
        q_seed: np.ndarray,
        axis_only: bool = True,
        iters: int = 200,
        tol: float = 1e-10,
    ) -> np.ndarray:
        """Damped least-squares IK to a burr pose (offline helper, not the streaming QP).

        With ``axis_only`` the rotation about the tool axis is left free and a small pull toward
        ``q_seed`` resolves the redundancy. Raises RonafValueError when it does not converge.
        """
        X_t = check_pose(X_WT_target, "X_WT_target")
        q = self._q(q_seed).copy()
        q_ref = q.copy()
        for _ in range(iters):
            X, J = self.fk_jacobian(q)
            e_p = X_t[:3, 3] - X[:3, 3]
            if axis_only:  # 5-DOF task: position + tool axis; rotation about the axis is free
                x, y, z = X[:3, 0], X[:3, 1], X[:3, 2]
                e_r = np.cross(z, X_t[:3, 2])
                Jt = np.vstack([J[:3], x @ J[3:], y @ J[3:]])
                e = np.concatenate([e_p, [x @ e_r, y @ e_r]])
            else:
                Jt = J
                e = np.concatenate([e_p, pin.log3(X_t[:3, :3] @ X[:3, :3].T)])
            if np.linalg.norm(e) < tol:
                break
            dq = Jt.T @ np.linalg.solve(Jt @ Jt.T + 1e-9 * np.eye(len(e)), e)
            if axis_only:  # null-space pull toward the seed posture resolves the redundancy
                N = np.eye(self.nq) - np.linalg.pinv(Jt) @ Jt
                dq += 0.2 * N @ (q_ref - q)
            q = q + dq
        else:
            raise RonafValueError(f"ik_pose did not converge (residual {np.linalg.norm(e):.3g})")
        return q

    @cached_property
    def nominal_q(self) -> np.ndarray:
        """Nominal milling configuration: burr at NOMINAL_P_WT, tool axis +z_W (vertical, up)."""
        X = make_pose(rot_y(0.0), NOMINAL_P_WT)
        # Tool axis up; x_T (the flange axis) horizontal pointing away from the base.
        X[:3, :3] = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        return self.ik_pose(X, NOMINAL_SEED_Q, axis_only=False)

    def conditioning(self, q: np.ndarray, length: float = 0.1) -> dict[str, float]:
        """Condition numbers at q: of the translational Jacobian and of the 6x6 Jacobian with
        angular rows scaled by ``length`` (m) so both halves carry metres."""
        J = self.jacobian(q)
        Js = J.copy()
        Js[3:] *= length
        return {"cond_Jv": float(np.linalg.cond(J[:3])), "cond_J": float(np.linalg.cond(Js))}
