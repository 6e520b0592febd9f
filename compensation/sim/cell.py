"""The simulated milling cell: a compliant RX90 under a force, with servo, tracker and F/T sensor.

Stepped with explicit time: ``step(q_set)`` advances one controller period dt (compiled:
``sim.step``). Nothing sleeps, nothing spawns threads; the same seed gives the same run.

World model (frames of ARCHITECTURE.md):
- the arm follows the joint setpoints through the servo; the burr centre actually sits at
  p_WT = FK_true(q_act) + C_true(q_act, F) F_true, with F_true from a force source and FK_true the
  arm's true kinematics (``arm``; the nominal robot's when none is given);
- the tool marker M is rigid with the burr (it sees the deflected tool), the optical tracker O is
  placed at X_WO, the patient DRB D at X_WD(t) (a slow drift can be scripted), a base DRB B at X_WB;
- the F/T sensor S reports the wrench of F_true at T, 1 kHz, several samples per period.

The force source is the stock the burr cuts (``MillingForce``, compiled with the rest of the period)
or a force given from Python (``ConstantForce``, ``ForceProfile``, ``PathForce``) between the two
compiled halves of the period.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol

import numpy as np

from ronaf.compensation.sim.arm import arm_kinematics, arm_record
from ronaf.compensation.sim.contact import MILL_DTYPE, milling_force, milling_moved
from ronaf.compensation.sim.ftsensor import FTConfig, FTSample, SimFTSensor
from ronaf.compensation.sim.servo import ServoController
from ronaf.compensation.sim.step import (
    BODIES,
    CELL_DTYPE,
    CellRecords,
    Stock,
    cell_post,
    cell_pre,
    cell_reset,
    cell_step,
    out_dtype,
)
from ronaf.compensation.sim.tracker import DRAWS, MAX_BODIES, SimTracker, TrackerConfig, TrackerFrame, frames_per_cycle
from ronaf.models.errors import RonafValueError
from ronaf.models.footprint import tile_max
from ronaf.models.jit import warms_up
from ronaf.models.milling import CuttingForceModel, HeightMap
from ronaf.models.robot import Robot, invert_pose, make_pose, rot_z
from ronaf.models.stiffness import ComplianceModel, JointStiffness

BLOCK = 256  # periods of random draws taken at once


class ForceSource(Protocol):
    """Force on the burr in W (N) at time t (s). ``p_WT`` (m) is where the burr centre is this period
    (the undeflected pose plus the deflection under the last force); ``X_WT`` is the undeflected
    pose, whose motion is the machine's feed; ``C_W`` (m/N, 3x3) the arm's true compliance there."""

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


class Draws:
    """The random numbers a cell's periods draw, taken a block of periods at a time from the
    sensors' own generators, one call per generator (the same sequence however the blocks are cut):
    per period the F/T's normals (samples x 9), its vibration's (samples x 3) and the tracker's
    (frames x bodies x DRAWS)."""

    def __init__(self, ft: SimFTSensor, tracker: SimTracker, n_ft: int, frames: int, block: int = BLOCK) -> None:
        self.ft, self.tracker, self.n_ft, self.frames, self.block = ft, tracker, n_ft, frames, block
        self.k = block

    def refill(self, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The next n periods' numbers (z_ft (n, samples, 9), z_vib (n, samples, 3), d_tr (n, frames,
        MAX_BODIES, DRAWS))."""
        z_ft = self.ft.rng.standard_normal((n, self.n_ft, 9))
        z_vib = self.ft.vib_rng.standard_normal((n, self.n_ft, 3)) if self.ft.vib_rng is not None else np.zeros((n, self.n_ft, 3))
        return z_ft, z_vib, self.tracker.rng.standard_normal((n, self.frames, MAX_BODIES, DRAWS))

    def next(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One period's numbers."""
        if self.k >= self.block:
            self._blk, self.k = self.refill(self.block), 0
        k, self.k = self.k, self.k + 1
        return self._blk[0][k], self._blk[1][k], self._blk[2][k]


@dataclass(frozen=True)
class ArmEffects:
    """What the simulated arm does beyond a quasi-static compliance behind a dead-beat servo (SI;
    all off by default). ``servo_bandwidth_hz``, ``servo_damping``: each joint's position loop
    (0: dead-beat). ``mode_hz``, ``mode_damping``, ``mode_share``: one structural mode taking that
    share of the arm's compliance. ``repeatability`` (m): the arm's random positioning error, three
    standard deviations per axis (ISO 9283's +-RP), wandering with ``repeatability_tau`` (s).
    ``marker_on_spindle``: the tool marker sits on the spindle body, not rigid with the burr;
    ``shank_compliance`` (m/N) the shank's bending across its axis between spindle and ball,
    ``holder_rot_compliance`` (rad/N) the holder's rotation under the force, about a pivot
    ``shank_length`` (m) above the ball centre. ``thermal_growth`` (m): the arm's growth at the tool
    as it warms, saturating with ``thermal_tau`` (s). ``head_compliance`` (m/N): the skull's motion
    in its clamp under the force on it."""

    servo_bandwidth_hz: float = 0.0
    servo_damping: float = 0.7
    mode_hz: float = 0.0
    mode_damping: float = 0.05
    mode_share: float = 0.0
    repeatability: float = 0.0
    repeatability_tau: float = 0.5
    marker_on_spindle: bool = False
    shank_compliance: float = 0.0
    holder_rot_compliance: float = 0.0
    shank_length: float = 0.04
    thermal_growth: float = 0.0
    thermal_tau: float = 1800.0
    head_compliance: float = 0.0

    def __post_init__(self) -> None:
        for k in ("servo_bandwidth_hz", "mode_hz", "mode_share", "repeatability", "shank_compliance", "holder_rot_compliance",
                  "thermal_growth", "head_compliance"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise RonafValueError(f"ArmEffects.{k} must be a finite number >= 0, got {v!r}")
        for k in ("servo_damping", "mode_damping", "repeatability_tau", "shank_length", "thermal_tau"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v > 0):
                raise RonafValueError(f"ArmEffects.{k} must be > 0, got {v!r}")
        if self.mode_share >= 1 or (self.mode_share > 0) != (self.mode_hz > 0):
            raise RonafValueError("ArmEffects: mode_share must be below 1, and a mode needs both mode_hz > 0 and mode_share > 0")

    @property
    def tool_lateral_compliance(self) -> float:
        """The compliance (m/N) between the spindle and the ball across the tool axis: the shank's
        bending plus the holder's rotation times its lever (what a tool bench measures)."""
        return self.shank_compliance + self.holder_rot_compliance * self.shank_length


@dataclass
class SimCell:
    """The simulated cell. ``robot`` is the nominal arm the controller and the encoders know;
    ``arm`` its true kinematics (``sim.truearm.TrueArm``; None: the nominal ones), ``compliance``
    its true compliance (``sim.truearm.TrueCompliance``, or one of ronaf's own models for a world of
    ronaf's structure); ``force`` the true force source."""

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
    effects: ArmEffects = field(default_factory=ArmEffects)

    def __post_init__(self) -> None:
        ss = np.random.SeedSequence(self.seed)
        r_tr, r_ft, r_fx = (np.random.default_rng(s) for s in ss.spawn(3))
        e = self.effects
        self.servo = ServoController(self.dt, self.robot.v_max, self.servo_delay_cycles, self.servo_gain,
                                     bandwidth_hz=e.servo_bandwidth_hz, damping=e.servo_damping)
        self.tracker = SimTracker(self.tracker_config, r_tr, bodies=BODIES)
        self.ft = SimFTSensor(self.ft_config, r_ft)
        self.n_ft = max(1, int(round(self.dt * self.ft_config.rate_hz)))
        self.draws = Draws(self.ft, self.tracker, self.n_ft, frames_per_cycle(self.tracker_config, self.dt))
        self._cell = np.zeros(1, CELL_DTYPE)
        self._effects_into(self._cell[0], r_fx)
        self._out = np.zeros(1, out_dtype(self.robot.nq, self.n_ft))
        self._arm_for = None

    def _effects_into(self, c, rng: np.random.Generator) -> None:
        """The arm's effects into the cell's record; the thermal growth's direction (mostly
        vertical) and the effects' generator drawn from ``rng``."""
        e = self.effects
        c["mode_w"], c["mode_zeta"], c["mode_share"] = 2 * np.pi * e.mode_hz, e.mode_damping, e.mode_share
        c["rep_sd"], c["rep_tau"] = e.repeatability / 3.0, e.repeatability_tau
        c["marker_spindle"], c["lat_c"], c["rot_c"] = e.marker_on_spindle, e.tool_lateral_compliance, e.holder_rot_compliance
        d = rng.normal(size=3) * np.array([0.5, 0.5, 1.0])
        c["th_amp"], c["th_tau"], c["th_dir"] = e.thermal_growth, e.thermal_tau, d / np.linalg.norm(d)
        c["head_c"] = e.head_compliance
        c["rng"] = np.uint64(rng.integers(2**63))
        if e.repeatability > 0:  # the arm starts somewhere within its repeatability
            c["rep_x"] = rng.normal(size=3) * (e.repeatability / 3.0)

    # the cell's records: what the compiled period reads (the placements are the fields' current values)
    def records(self) -> CellRecords:
        """The cell's parts as records for the compiled period (sim.step.CellRecords), the cell's
        settings taken from its fields as they are now."""
        c = self._cell[0]
        c["dt"], c["X_WO"], c["X_OW"], c["X_TM"], c["X_WB"], c["X_WD0"] = (
            self.dt, self.X_WO, invert_pose(self.X_WO), self.X_TM, self.X_WB, self.X_WD0)
        c["n_ft"] = self.n_ft
        d = self.drift
        linear = d is not None and hasattr(d, "d") and hasattr(d, "T")
        c["drift_on"] = linear
        if linear:
            c["drift_d"], c["drift_T"] = d.d, d.T
        key = (id(self.arm), id(self.compliance))
        if self._arm_for != key:
            self._arm = arm_record(self.robot, self.arm, self.compliance)
            self._arm_for = key
        mill = self.force.record if isinstance(self.force, MillingForce) else np.zeros(1, MILL_DTYPE)
        return CellRecords(self._cell, self.servo.record, self._arm, self.ft.record, self.tracker.record, mill)

    @property
    def t(self) -> float:
        return float(self._cell[0]["t"])

    @property
    def F_W(self) -> np.ndarray:
        return self._cell[0]["F_W"].copy()

    def reset(self, q0: np.ndarray) -> None:
        """Put the arm at q0 (rad) at rest; the clock and the sensors run on."""
        r = self.records()
        cell_reset(r.cell[0], r.servo[0], r.arm[0], np.asarray(q0, float))

    def true_fk(self, q: np.ndarray) -> np.ndarray:
        """The burr's true pose X_WT (4x4, m) at the joints q (the arm's true kinematics)."""
        return arm_kinematics(self.records().arm[0], np.asarray(q, float))[1]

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
            target -= self.true_fk(q)[:3, 3] - p_W
        return q

    def X_WD(self, t: float) -> np.ndarray:
        """True patient DRB pose at time t (with the scripted drift, a 4x4 applied in W)."""
        return self.X_WD0 if self.drift is None else self.drift(t) @ self.X_WD0

    def step(self, q_set: np.ndarray) -> CellStep:
        """Advance one period dt with joint setpoint q_set (rad)."""
        q_set = np.asarray(q_set, float)
        if not np.isfinite(q_set).all():
            raise RonafValueError("the simulated cell's setpoint contains NaN or inf")
        r = self.records()
        c, out = r.cell[0], self._out[0]
        z_ft, z_vib, d_tr = self.draws.next()
        t1 = float(c["t"]) + self.dt
        X_WD = np.asarray(self.X_WD(t1), float)
        if isinstance(self.force, MillingForce):
            cell_step(r, self.force.stock_arrays(), q_set, X_WD, z_ft, z_vib, d_tr, out)
        else:
            cell_pre(c, r.servo[0], r.arm[0], q_set)
            F = np.asarray(self.force.force_W(t1, c["p_guess"].copy(), c["X_nom"].copy(), c["C_W"].copy()), float)
            cell_post(r, _NO_STOCK, False, F, X_WD, z_ft, z_vib, d_tr, out)
        return self._cell_step(out)

    def _cell_step(self, o) -> CellStep:
        ft = [FTSample(int(o["ft_counter"][k]), float(o["ft_t"][k]), o["ft_w"][k].copy(), bool(o["ft_over"][k]))
              for k in range(self.n_ft)]
        lat = self.tracker_config.latency
        frames = [TrackerFrame(int(o["tr_frame"][i]), float(o["tr_t"][i]), float(o["tr_t"][i]) + lat,
                               BODIES[int(o["tr_body"][i])],
                               o["tr_X"][i].copy() if o["tr_visible"][i] else None) for i in range(int(o["n_tr"]))]
        return CellStep(float(o["t"]), o["q_meas"].copy(), o["X_act"].copy(), o["F_W"].copy(), ft, frames,
                        o["deflection"].copy())


_NO_STOCK = Stock(np.zeros((1, 1)), np.full((1, 1), -np.inf), np.ones((1, 1)), np.full((1, 1), -1.0), np.array([0.0, 0.0, 1e-4]))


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
    inner table ``t_inner`` thick over soft tissue of relative density ``rho_soft`` is given) and the
    chip thickness its real speed, plus a wall-normal part ``k_radial`` f on side engagement
    (``sim.contact._probes``; ``climb_ratio`` times larger on the climb side) and the edge's
    ``ploughing`` force (N at full engagement, at any feed). A quasi-static compliant arm couples all three to the force, and each
    period is solved so that none of them feeds back within the period (sim.contact.milling_period,
    docs/MILLING.md): f follows df/dt = (v_arm - v(f, A)) / c along the direction u the burr really
    moves in relative to the bone, A is the extra stock a short probe step along u would remove, and
    u and f are one fixed point per period (``iterations`` passes at most; where it does not settle
    the first pass stands and ``unsettled`` counts the period).

    ``X_DI``: the implant frame in the patient reference's (its pose X_WI(t) = X_WD(t) X_DI follows
    the reference the cell moves; for a cell without one, X_WI itself). The cut is committed where
    the cell says the burr was (``moved``), so ``stock`` ends as the milled surface.
    ``model.scale`` is the true over nominal force."""

    def __init__(self, stock: HeightMap, X_DI: np.ndarray, model: CuttingForceModel, dt: float, probe: float = 0.1e-3,
                 v_creep: float = 0.05e-3, f_turn: float = 1.0, iterations: int = 8, k_radial: float = 0.0,
                 density: np.ndarray | None = None, t_cort: float = 1.5e-3, rho_canc: float = 1.0,
                 inner: np.ndarray | None = None, t_inner: float = 1.0e-3, rho_soft: float = 0.02, climb_ratio: float = 1.0,
                 ploughing: float = 0.0) -> None:
        if not (dt > 0 and probe > 0 and v_creep > 0 and iterations >= 1):
            raise RonafValueError("MillingForce: dt, probe and v_creep must be > 0, iterations >= 1")
        if density is not None and np.shape(density) != stock.h.shape:
            raise RonafValueError(f"MillingForce: density grid {np.shape(density)} is not the stock's {stock.h.shape}")
        if inner is not None and np.shape(inner) != stock.h.shape:
            raise RonafValueError(f"MillingForce: inner-surface grid {np.shape(inner)} is not the stock's {stock.h.shape}")
        self.stock, self.model = stock, model
        layered = density is not None or rho_canc != 1.0 or inner is not None
        self.density = np.ascontiguousarray(density, float) if density is not None else np.ones_like(stock.h)
        # the skull's inner surface (z of I, m) under each cell; a metre down where there is none
        self.inner = np.ascontiguousarray(inner, float) if inner is not None else np.full_like(stock.h, -1.0)
        self.record = np.zeros(1, MILL_DTYPE)
        r, m = self.record[0], model.material
        for k, v in (("k_c", m.k_c), ("v_ref", m.v_ref), ("exponent", m.exponent), ("k_axial", m.k_axial),
                     ("k_edge", m.k_edge), ("scale", model.scale), ("tool_radius", model.tool_radius), ("v_creep", v_creep),
                     ("k_radial", k_radial), ("layered", 1.0 if layered else 0.0), ("t_cort", t_cort), ("rho_canc", rho_canc),
                     ("t_in", t_inner), ("rho_soft", rho_soft), ("climb", climb_ratio), ("plough", ploughing),
                     ("dt", dt), ("probe", probe), ("f_turn", f_turn),
                     ("iterations", iterations)):
            r[k] = v
        r["X_DI"] = np.asarray(X_DI, float)
        r["u"] = (0.0, 0.0, -1.0)
        self._tiles: tuple[np.ndarray, np.ndarray] | None = None

    def stock_arrays(self) -> Stock:
        s = self.stock
        if self._tiles is None or self._tiles[0] is not s.h:  # a new height map (the cut only lowers one)
            self._tiles = (s.h, tile_max(s.h))
            self.record[0]["cut_at_p"] = False  # not cut where the burr last was
        return Stock(s.h, self._tiles[1], self.density, self.inner, np.array([s.x0, s.y0, s.res]))

    @property
    def unsettled(self) -> int:
        """Periods whose (u, f) did not settle within the iterations."""
        return int(self.record[0]["unsettled"])

    @property
    def periods(self) -> int:
        """Periods solved (all but the first)."""
        return int(self.record[0]["periods"])

    @property
    def u(self) -> np.ndarray:
        """The feed direction (I)."""
        return self.record[0]["u"].copy()

    @property
    def f(self) -> float:
        """The feed-opposing force magnitude (N)."""
        return float(self.record[0]["f"])

    @property
    def A(self) -> float:
        """The engagement (m^2)."""
        return float(self.record[0]["A"])

    def force_W(self, t: float, p_WT: np.ndarray, X_WT: np.ndarray, C_W: np.ndarray | None = None,
                X_WD: np.ndarray | None = None) -> np.ndarray:
        """The period's force (N, W) for a burr undeflected at X_WT, expected at p_WT (m, W), on an arm
        of compliance C_W; ``X_WD`` the patient reference's pose (None: it stays at the identity)."""
        s = self.stock_arrays()
        X_WI = (np.eye(4) if X_WD is None else np.asarray(X_WD, float)) @ self.record[0]["X_DI"]
        has_C = C_W is not None
        return milling_force(self.record[0], s.h, s.tm, s.rho, s.zin, s.grid[0], s.grid[1], s.grid[2], X_WI,
                             np.asarray(X_WT, float)[:3, 3].copy(), np.asarray(p_WT, float), np.asarray(C_W, float)
                             if has_C else np.zeros((3, 3)), has_C)

    def moved(self, t: float, p_WT: np.ndarray, X_WD: np.ndarray | None = None) -> None:
        """Cut the stock where the burr centre really was (W, m)."""
        s = self.stock_arrays()
        X_WI = (np.eye(4) if X_WD is None else np.asarray(X_WD, float)) @ self.record[0]["X_DI"]
        milling_moved(self.record[0], s.h, s.tm, s.grid[0], s.grid[1], s.grid[2], X_WI, np.asarray(p_WT, float))


@warms_up
def _warm_up() -> None:
    """The cell's period with a force from Python and with the stock, compiled or loaded."""
    from ronaf.models.milling import BONE

    cell = SimCell(tracker_config=TrackerConfig(absolute_error=1e-4), ft_config=FTConfig(vibration_rms=1.0))
    q = cell.robot.nominal_q
    cell.step(q)
    stock = HeightMap.flat(np.array([-1e-3, -1e-3]), np.array([1e-3, 1e-3]))
    cell.force = MillingForce(stock, np.eye(4), CuttingForceModel(BONE), cell.dt, density=np.ones_like(stock.h))
    cell.step(q)
    cell.step(q)
