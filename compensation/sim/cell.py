"""The simulated milling cell: a compliant RX90 under a force, with servo, tracker and F/T sensor.

Stepped with explicit time: ``step(q_set)`` advances one controller period dt. Nothing sleeps,
nothing spawns threads; the same seed gives the same run.

World model (frames of ARCHITECTURE.md):
- the arm follows the joint setpoints through the servo; the burr centre actually sits at
  p_WT = FK_true(q_act) + C_true(q_act, F) F_true, with F_true from a pluggable force source and
  FK_true the arm's true kinematics (``arm``; the nominal robot's when none is given);
- the tool marker M is rigid with the burr (it sees the deflected tool), the optical tracker O is
  placed at X_WO, the patient DRB D at X_WD(t) (a slow drift can be scripted), a base DRB B at X_WB;
- the F/T sensor S reports the wrench of F_true at T, 1 kHz, several samples per period.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from ronaf.models.errors import RonafValueError
from ronaf.compensation.sim.contact import ContactMaterial, milling_period_W
from ronaf.models.milling import CuttingForceModel, HeightMap
from ronaf.models.robot import Robot, invert_pose, make_pose, rot_z
from ronaf.compensation.sim.sensors import FTConfig, FTSample, ServoController, SimFTSensor, SimTracker, TrackerConfig, TrackerFrame, wrench_at_sensor
from ronaf.models.stiffness import ComplianceModel, JointStiffness


_NO_C = np.zeros((3, 3))  # the compiled period's stand-in when there is no compliance (rigid)
_ZERO3 = np.zeros(3)


class ForceSource(Protocol):
    """Force on the burr in W (N) at time t (s). ``p_WT`` (m) is where the burr centre is this period
    (the undeflected pose plus the deflection under the last force); ``X_WT`` is the undeflected
    pose, whose motion is the machine's feed; ``C_W`` (m/N, 3x3) the arm's true compliance there.
    A source may also define ``moved(t, p_WT)``: the cell calls it with where the burr really was."""

    def force_W(self, t: float, p_WT: np.ndarray, X_WT: np.ndarray, C_W: np.ndarray | None = None) -> np.ndarray: ...


@dataclass(frozen=True)
class ConstantForce:
    """The same force F_W (N) at every instant."""

    F_W: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def force_W(self, t: float, p_WT: np.ndarray, X_WT: np.ndarray, C_W: np.ndarray | None = None) -> np.ndarray:
        return np.asarray(self.F_W, dtype=float)


@dataclass(frozen=True)
class ForceProfile:
    """A scripted force: samples F_W[k] (N) at times t[k] (s), linearly interpolated, held outside."""

    t: np.ndarray
    F_W: np.ndarray

    def __post_init__(self) -> None:
        t, F = np.asarray(self.t, float), np.asarray(self.F_W, float)
        if t.ndim != 1 or F.shape != (len(t), 3) or len(t) < 1 or np.any(np.diff(t) < 0):
            raise RonafValueError("ForceProfile: t (N,) increasing and F_W (N,3) expected")
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "F_W", F)

    def force_W(self, t: float, p_WT: np.ndarray, X_WT: np.ndarray, C_W: np.ndarray | None = None) -> np.ndarray:
        return np.array([np.interp(t, self.t, self.F_W[:, i]) for i in range(3)])


@dataclass(frozen=True)
class CellStep:
    """What one period of the cell produced. ``q_meas`` are the encoders (rad); ``X_WT_actual``,
    ``F_W`` and ``deflection_W`` (the burr's displacement under the force, m) are the simulator's
    truth (for scoring only); ``ft`` and ``tracker`` are what the sensors delivered during the period."""

    t: float
    q_meas: np.ndarray
    X_WT_actual: np.ndarray
    F_W: np.ndarray
    ft: list[FTSample]
    tracker: list[TrackerFrame]
    deflection_W: np.ndarray | None = None


def default_X_WO() -> np.ndarray:
    """Tracker 1.6 m from the base, looking back at the work area from above (the pose only
    matters for the absolute-error field and the frames' conventions)."""
    return make_pose(rot_z(np.pi), np.array([1.6, 0.3, 1.2]))


@dataclass
class SimCell:
    """The simulated cell. ``robot`` is the nominal arm the controller and the encoders know;
    ``arm`` its true kinematics (``sim.truearm.TrueArm``; None: the nominal ones), ``compliance``
    its true compliance (a model with ``compliance_under(X_WT, J, F_W)`` is asked for the secant
    compliance under the last period's force); ``force`` the true force source."""

    robot: Robot = field(default_factory=Robot)
    arm: object | None = None
    compliance: ComplianceModel = field(default_factory=JointStiffness)
    force: ForceSource = field(default_factory=ConstantForce)
    dt: float = 0.004
    seed: int = 0
    tracker_config: TrackerConfig = field(default_factory=TrackerConfig)
    ft_config: FTConfig = field(default_factory=FTConfig)
    X_WO: np.ndarray = field(default_factory=default_X_WO)
    X_TM: np.ndarray = field(default_factory=lambda: make_pose(np.eye(3), np.array([0.0, 0.04, 0.06])))
    X_WD0: np.ndarray = field(default_factory=lambda: make_pose(np.eye(3), np.array([0.58, 0.08, 0.24])))
    X_WB: np.ndarray = field(default_factory=lambda: make_pose(np.eye(3), np.array([0.15, -0.25, 0.05])))
    drift: Callable[[float], np.ndarray] | None = None
    servo_delay_cycles: int = 1
    servo_gain: float = 1.0
    # produce only the newest F/T sample of each period (the others are skipped, their counters
    # still advance): for consumers that read nothing else (the dry run's lockstep); the sample's
    # distribution is the same (the bias walks over the whole period, the noise is per sample)
    ft_newest_only: bool = False

    def __post_init__(self) -> None:
        ss = np.random.SeedSequence(self.seed)
        r_tr, r_ft = (np.random.default_rng(s) for s in ss.spawn(2))
        self.servo = ServoController(self.dt, self.robot.v_max, self.servo_delay_cycles, self.servo_gain)
        self.tracker = SimTracker(self.tracker_config, r_tr)
        self.ft = SimFTSensor(self.ft_config, r_ft)
        self.t = 0.0
        self.F_W = np.zeros(3)
        self._X_WT_actual: np.ndarray | None = None
        self._kin = self.arm if self.arm is not None else self.robot
        self._under = getattr(self.compliance, "compliance_under", None)

    def reset(self, q0: np.ndarray) -> None:
        """Put the arm at q0 (rad) at rest; the clock and the sensors run on."""
        self.servo.reset(q0)
        self.F_W = np.zeros(3)
        self._X_WT_actual = self._kin.fk_sensor_jacobian(self.servo.q)[1]

    def guide_burr_to(self, p_W: np.ndarray, R_WT: np.ndarray, q_seed: np.ndarray, iterations: int = 4,
                      axis_only: bool = True) -> np.ndarray:
        """Joint angles (rad) that put the unloaded burr's true centre on p_W (m) with the tool
        orientation R_WT (with ``axis_only`` its axis only), as an operator hand-guiding the arm onto
        a point sees it, or as a divot holds the burr (the arm's true kinematics, not the nominal ones
        the controller knows)."""
        target = np.asarray(p_W, float).copy()
        q = np.asarray(q_seed, float)
        for _ in range(iterations):
            q = self.robot.ik_pose(make_pose(R_WT, target), q, axis_only=axis_only)
            target -= self._kin.fk_sensor_jacobian(q)[1][:3, 3] - p_W
        return q

    def X_WD(self, t: float) -> np.ndarray:
        """True patient DRB pose at time t (with the scripted drift, a 4x4 applied in W)."""
        if self.drift is None:
            return self.X_WD0
        memo = self.__dict__.get("_X_WD_memo")
        if memo is None or memo[0] != t or memo[1] is not self.X_WD0:  # asked several times per period
            memo = self.__dict__["_X_WD_memo"] = (t, self.X_WD0, self.drift(t) @ self.X_WD0)
        return memo[2]

    def _X_OW(self) -> np.ndarray:
        """The base in the tracker frame (the inverse of X_WO, kept while X_WO is the same object)."""
        memo = self.__dict__.get("_X_OW_memo")
        if memo is None or memo[0] is not self.X_WO:
            memo = self.__dict__["_X_OW_memo"] = (self.X_WO, invert_pose(self.X_WO))
        return memo[1]

    def _kinematics(self, q_act: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(X_WS, X_WT undeflected, C_W true) at the actual joints, from one kinematics pass."""
        X_WS, X_WT, J = self._kin.fk_sensor_jacobian(q_act)
        if self._under is not None:
            return X_WS, X_WT, self._under(X_WT, J, self.F_W)
        return X_WS, X_WT, self.compliance.compliance_from_fk(X_WT, J)

    def step(self, q_set: np.ndarray) -> CellStep:
        """Advance one period dt with joint setpoint q_set (rad)."""
        if self._X_WT_actual is None:
            self.reset(q_set)
        q_act = self.servo.step(q_set)
        t1 = self.t + self.dt
        # Semi-implicit coupling: the burr sits at the undeflected pose plus the deflection under the
        # last force; the force of this period follows from there.
        X_WS, X_nominal, C_W = self._kinematics(q_act)
        p_guess = X_nominal[:3, 3] + C_W @ self.F_W
        F = np.asarray(self.force.force_W(t1, p_guess, X_nominal, C_W), dtype=float)
        X_act = X_nominal.copy()
        X_act[:3, 3] += C_W @ F
        moved = getattr(self.force, "moved", None)
        if moved is not None:
            moved(t1, X_act[:3, 3])
        X_WS[:3, 3] += X_act[:3, 3] - X_nominal[:3, 3]
        n_ft = max(1, int(round(self.dt * self.ft.config.rate_hz)))
        if self.ft_newest_only:
            ft = [self.ft.sample_force(t1, F, X_WS, X_act[:3, 3], skipped=n_ft - 1)]
        else:
            w_true = wrench_at_sensor(F, X_WS, X_act[:3, 3])
            ft = [self.ft.sample(self.t + (k + 1) * self.dt / n_ft, w_true) for k in range(n_ft)]
        poses = {}
        if self.tracker.due(t1):  # the true poses only when a frame is captured (60 Hz of 250 Hz)
            X_OW = self._X_OW()
            poses = {"tool": X_OW @ X_act @ self.X_TM, "patient": X_OW @ self.X_WD(t1), "base": X_OW @ self.X_WB}
        frames = self.tracker.step(t1, poses)
        self.t, self.F_W, self._X_WT_actual = t1, F, X_act
        return CellStep(t1, self.servo.encoders(), X_act, F, ft, frames, X_act[:3, 3] - X_nominal[:3, 3])



class PathForce:
    """A true force that follows the plan: at the burr's planned row (the planned centre nearest to
    where the burr is, frame I, searched only a few rows ahead of the last one: the burr advances at
    most about one row per period, and neighbouring passes are closer than its deflection) the
    planned force F_I times ``scale``, scaled with the feed (undeflected burr speed over planned
    speed, to the power ``exponent``, capped at 1.5x) so a feed hold unloads the tool.
    Deterministic and smooth; it stands in for the true process where a test needs a known force."""

    def __init__(self, X_WI: np.ndarray, p_I: np.ndarray, F_I: np.ndarray, dt: float, scale: float = 1.0,
                 exponent: float = 0.6, window: int = 8, smoothing: float = 0.02) -> None:
        self.X_WI = np.asarray(X_WI, float)
        self.X_IW = invert_pose(self.X_WI)
        self.p_I = np.asarray(p_I, float)
        self.F_I = np.asarray(F_I, float)
        v = np.linalg.norm(np.diff(self.p_I, axis=0), axis=1) / dt
        self.v = np.maximum(np.concatenate([v[:1], v]), 1e-5)
        self.dt, self.scale, self.exponent, self.window, self.smoothing = dt, scale, exponent, window, smoothing
        self._last: np.ndarray | None = None
        self._speed = 0.0
        self.row = 0

    def force_W(self, t: float, p_WT: np.ndarray, X_WT: np.ndarray, C_W: np.ndarray | None = None) -> np.ndarray:
        n_I = self.X_IW[:3, :3] @ X_WT[:3, 3] + self.X_IW[:3, 3]
        p_I = self.X_IW[:3, :3] @ p_WT + self.X_IW[:3, 3]
        last, self._last = self._last, n_I
        if last is None:
            return np.zeros(3)
        lo, hi = max(0, self.row - 2), min(len(self.p_I), self.row + self.window)
        self.row = lo + int(np.argmin(np.linalg.norm(self.p_I[lo:hi] - p_I, axis=1)))
        j = self.row
        a = self.dt / (self.smoothing + self.dt)  # the feed seen by the chips: averaged over many teeth
        self._speed += a * (float(np.linalg.norm(n_I - last)) / self.dt - self._speed)
        ratio = min(self._speed / self.v[j], 1.5)
        return self.X_WI[:3, :3] @ (self.scale * ratio**self.exponent * self.F_I[j])


class MillingForce:
    """The true cutting force from the stock the burr actually meets (frame I moves with the patient).

    Force law: the cutting model of ``models.milling`` (feed-opposing part f along -u plus the axial
    part k_axial f along +z of I, u the feed direction), with the constants of the simulated world's
    bone, the cross-section A the burr really engages (weighted by the bone's density where a
    ``density`` grid, a cancellous layer below ``t_cort`` or the skull's ``inner`` surface with its
    inner table ``t_inner`` thick over soft tissue of relative density ``rho_soft`` is given) and the chip thickness its real
    speed, plus a wall-normal part ``k_radial`` f on side engagement (``sim.contact._radial``). A quasi-static compliant arm couples all three to
    the force, and each period is solved so that none of them feeds back within the period:

    - f (along u) follows  df/dt = (v_arm - v(f, A)) / c : the burr's real speed along u is v(f, A),
      the cutting model inverted, and the arm's drive v_arm beyond it winds up the deflection
      (c = compliance along u per unit of f). Integrated explicitly and clipped at the equilibrium
      f(A, v_arm): no overshoot, and a rigid arm (c -> 0) gives the equilibrium at once. At a
      standstill the rubbing (edge) force creeps away at ``v_creep``.
    - u is the direction the burr really moves in, relative to the bone: it solves
      p_k - p_(k-1) = lambda u, lambda >= 0, with p_k = the arm's position plus C F(f, u) (a 3x3
      secular equation; kept from the last period while the burr does not advance, and while it is
      loaded above ``f_turn`` it cannot turn by more than 60 degrees: a loaded burr sits against the
      stock, and an arm backing off along the feed unloads the spring (df = drive / c) instead of
      moving the burr back). The axial part fades out as the feed turns vertical (a plunge pushes
      straight back along the tool axis).
    - A is the extra stock a short probe step along u from where the burr is would remove: a burr
      pushed out of the bed cuts less.
    - u and f are one fixed point per period (``iterations`` passes at most): u is solved with the
      feed force and the axial force the period ends at, so the burr's whole step lies along the
      direction its force opposes, also while the axial force lifts it; where it does not settle,
      the first pass (from the forces of the period before) stands and ``unsettled`` counts the
      period (with ``iterations=1``, that first pass every period).
      Compiled: ``sim.contact.milling_period``.

    The cut is committed where the cell says the burr was (``moved``), so ``stock`` ends as the milled
    surface. ``model.scale`` is the true over nominal force."""

    def __init__(self, stock: HeightMap, X_WI: np.ndarray | Callable[[float], np.ndarray], model: CuttingForceModel,
                 dt: float, probe: float = 0.1e-3, v_creep: float = 0.05e-3, f_turn: float = 1.0,
                 iterations: int = 8, k_radial: float = 0.0, density: np.ndarray | None = None, t_cort: float = 1.5e-3,
                 rho_canc: float = 1.0, inner: np.ndarray | None = None, t_inner: float = 1.0e-3,
                 rho_soft: float = 0.02) -> None:
        if not (dt > 0 and probe > 0 and v_creep > 0 and iterations >= 1):
            raise RonafValueError("MillingForce: dt, probe and v_creep must be > 0, iterations >= 1")
        if density is not None and np.shape(density) != stock.h.shape:
            raise RonafValueError(f"MillingForce: density grid {np.shape(density)} is not the stock's {stock.h.shape}")
        if inner is not None and np.shape(inner) != stock.h.shape:
            raise RonafValueError(f"MillingForce: inner-surface grid {np.shape(inner)} is not the stock's {stock.h.shape}")
        self.stock, self.model, self.dt, self.probe, self.v_creep, self.f_turn = stock, model, dt, probe, v_creep, f_turn
        self.iterations = int(iterations)
        layered = density is not None or rho_canc != 1.0 or inner is not None
        self.density = np.ascontiguousarray(density, float) if density is not None else np.ones_like(stock.h)
        # the skull's inner surface (z of I, m) under each cell; a metre down where there is none
        self.inner = np.ascontiguousarray(inner, float) if inner is not None else np.full_like(stock.h, -1.0)
        m = model.material  # the cutting parameters as the compiled period takes them
        self._mat = ContactMaterial(m.k_c, m.v_ref, m.exponent, m.k_axial, m.k_edge, model.scale, model.tool_radius, v_creep,
                                    float(k_radial), 1.0 if layered else 0.0, float(t_cort), float(rho_canc), float(t_inner),
                                    float(rho_soft))
        self.unsettled = 0  # periods whose (u, f) did not settle within the iterations
        self.periods = 0  # periods solved (all but the first)
        self._X_WI = X_WI if callable(X_WI) else (lambda t, X=np.asarray(X_WI, float): X)
        self._X_WI_memo: tuple[float, np.ndarray] | None = None
        self._last: np.ndarray | None = None  # undeflected burr centre (I) last period
        self._p_act: np.ndarray | None = None  # actual burr centre (I) last period
        self.u = np.array([0.0, 0.0, -1.0])  # feed direction (I)
        self.f = 0.0  # feed-opposing force magnitude, N
        self.A = 0.0  # engagement, m^2

    def _X_WI_at(self, t: float) -> np.ndarray:
        """X_WI at time t, kept for the period (force_W and moved ask for the same t)."""
        memo = self._X_WI_memo
        if memo is None or memo[0] != t:
            memo = self._X_WI_memo = (t, self._X_WI(t))
        return memo[1]

    def _to_I(self, t: float, p_W: np.ndarray) -> np.ndarray:
        X = self._X_WI_at(t)
        return X[:3, :3].T @ (p_W - X[:3, 3])

    def force_W(self, t: float, p_WT: np.ndarray, X_WT: np.ndarray, C_W: np.ndarray | None = None) -> np.ndarray:
        if self._last is None:
            self._last = self._to_I(t, X_WT[:3, 3])
            return np.zeros(3)
        X_WI = self._X_WI_at(t)
        # u and f together (compiled: sim.contact.milling_period, in W: milling_period_W): the
        # direction is solved with the feed and the axial force the period ends at, so that the
        # burr's step (the arm's drive plus the change of its deflection under both) lies along u.
        # With the force of the period before for both, a force that winds up along one axis moved
        # a cross-coupled arm sideways through the bone with no resistance, and an arm that moved to
        # cancel that (a compensation) appeared to cut sideways; with the axial force of the period
        # before, a burr its growing axial force lifted was cut as if it moved level. Where the
        # fixed point does not settle within ``iterations`` passes, the first pass stands.
        has_p, has_C, st = self._p_act is not None, C_W is not None, self.stock
        F, self._last, u, f, A, settled = milling_period_W(
            st.h, self.density, self.inner, st.x0, st.y0, st.res, X_WI, X_WT[:3, 3], p_WT, self._p_act if has_p else _ZERO3, has_p,
            C_W if has_C else _NO_C, has_C, self.u, self.f, self._last, self._mat, self.dt, self.probe, self.f_turn,
            self.iterations)
        self.periods += 1
        if not settled:
            self.unsettled += 1
        self.u, self.f, self.A = u, f, A
        return F

    def moved(self, t: float, p_WT: np.ndarray) -> None:
        """Cut the stock where the burr centre really was (W, m)."""
        self._p_act = self._to_I(t, p_WT)
        self.stock.cut_ball(self._p_act, self.model.tool_radius)
