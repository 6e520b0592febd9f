"""The simulated world of a dry run: its parameters ([sim], ``sim.simworld``), where the implant really is, the patient's
drift, the simulated cell with its true arm and the cutting force on the true bone."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.sim.bone import density_grid, inner_surface_grid, true_material
from ronaf.compensation.sim.cell import ArmEffects, MillingForce, SimCell
from ronaf.compensation.sim.ftsensor import FTConfig
from ronaf.compensation.sim.simworld import WorldParams, world_params
from ronaf.compensation.sim.tracker import TrackerConfig
from ronaf.compensation.sim.truearm import TrueArm, TrueCompliance
from ronaf.models.milling import CuttingForceModel, HeightMap
from ronaf.models.poses import invert_pose, make_pose
from ronaf.models.robot import Robot
from ronaf.models.units import MM

__all__ = ["MM", "WorldParams", "world_params", "true_X_WI", "make_cell", "true_stock", "variant_cell"]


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


def _streams(world: WorldParams) -> list[np.random.Generator]:
    """The world's fixed properties drawn from its seed: the arm's geometry, its compliance, the bone."""
    return [np.random.default_rng(s) for s in np.random.SeedSequence([world.seed, 21]).spawn(3)]


def make_cell(world: WorldParams, X_WI: np.ndarray, dt: float = 0.004, robot: Robot | None = None) -> SimCell:
    """The simulated cell of a world: the nominal robot the controller knows, the arm as it truly is,
    the sensors with the world's errors, the patient's DRB on the skull near the implant."""
    robot = robot or Robot()
    r_arm, r_comp, _ = _streams(world)
    drift = LinearDrift(world.drift_mm * MM, world.drift_time_s) if world.drift_mm else None
    exact = world.joint_offset_deg == world.link_length_mm == world.twist_deg == world.tool_offset_mm == 0
    tracker = TrackerConfig(noise_rms=world.tracker_noise_mm * MM, absolute_error=world.tracker_abs_mm * MM,
                            dropout=world.tracker_dropout, occlusion_rate=world.occlusions_per_min / 60.0,
                            occlusion_s=world.occlusion_s, latency=world.tracker_latency_ms * 1e-3,
                            jitter=world.tracker_jitter_ms * 1e-3, orientation_error=world.tracker_orientation_mm * MM)
    ft = FTConfig(force_noise=world.ft_noise_n, bias_walk=world.ft_bias_walk, vibration_rms=world.ft_vibration_n,
                  vibration_hz=world.ft_vibration_hz, filter_hz=world.ft_filter_hz, thermal_drift=world.ft_thermal_drift_n,
                  thermal_tau=world.ft_thermal_tau_s)
    cell = SimCell(robot=robot, arm=None if exact else TrueArm.from_world(world, robot, r_arm),
                   compliance=TrueCompliance.from_world(world, r_comp), dt=dt, seed=world.seed, drift=drift,
                   tracker_config=tracker, ft_config=ft, servo_delay_cycles=world.controller_delay_cycles,
                   effects=arm_effects(world))
    cell.X_WD0 = drb_pose(X_WI)
    return cell


def arm_effects(world: WorldParams) -> ArmEffects:
    """The arm's dynamics, tool and thermal effects of a world, in SI."""
    return ArmEffects(servo_bandwidth_hz=world.servo_bandwidth_hz, servo_damping=world.servo_damping, mode_hz=world.mode_hz,
                      mode_damping=world.mode_damping, mode_share=world.mode_share, repeatability=world.repeatability_mm * MM,
                      marker_on_spindle=world.marker_mount == "spindle", shank_compliance=world.shank_compliance_um_per_n * 1e-6,
                      holder_rot_compliance=world.tool_rot_compliance_urad_per_n * 1e-6,
                      thermal_growth=world.arm_thermal_um * 1e-6, thermal_tau=world.arm_thermal_tau_s,
                      head_compliance=world.head_compliance_um_per_n * 1e-6)


def true_radius(world: WorldParams, tool_radius: float) -> float:
    """The radius (m) the burr really sweeps: the nominal, its error and its runout."""
    return tool_radius + (world.burr_radius_error_mm + world.runout_mm) * MM


def drb_pose(X_WI_true: np.ndarray) -> np.ndarray:
    """Where the patient's DRB truly sits at the start (W): on the skull, 3 cm and 2 cm from the implant."""
    return X_WI_true @ make_pose(np.eye(3), np.array([0.03, 0.02, 0.0]))


def still(world: WorldParams) -> WorldParams:
    """The same world with the patient holding still (while it is registered)."""
    return replace(world, drift_mm=0.0)


def true_stock(plan: StreamPlan, r: float, res: float = 0.1e-3) -> HeightMap:
    """Fresh bone (flat at z = 0 in I) over the bed plus a margin."""
    return HeightMap.over(plan.p_I, r, res)


def attach_true_force(cell: SimCell, plan: StreamPlan, X_WI_true: np.ndarray, world: WorldParams, material: str,
                      tool_radius: float) -> HeightMap:
    """Make the cell's force the world's cutting law on the bone the burr really meets, in the
    implant frame that moves with the patient's DRB; return the stock."""
    r = true_radius(world, tool_radius)
    stock = true_stock(plan, tool_radius)  # the scoring's grid; the ball it is cut with is the true one
    model = CuttingForceModel(true_material(world, material), r, world.force_scale)
    cell.force = MillingForce(stock, invert_pose(cell.X_WD0) @ X_WI_true, model, plan.dt, k_radial=world.radial_ratio,
                              climb_ratio=world.climb_ratio, ploughing=world.ploughing_n,
                              density=density_grid(stock, world, _streams(world)[2]), t_cort=world.cortical_mm * MM,
                              rho_canc=world.cancellous_density, inner=inner_surface_grid(stock, world),
                              t_inner=world.inner_cortex_mm * MM, rho_soft=world.soft_tissue_density)
    return stock


def variant_cell(plan: StreamPlan, world: WorldParams, X_WI_true: np.ndarray, material: str,
                 tool_radius: float) -> tuple[SimCell, HeightMap]:
    """A fresh simulated cell cutting fresh bone, the arm at the plan's first setpoint."""
    cell = make_cell(world, X_WI_true, plan.dt)
    stock = attach_true_force(cell, plan, X_WI_true, world, material, tool_radius)
    cell.reset(plan.q[0])
    return cell, stock
