"""The simulated world's parameters: what the simulated cell's truth is made of, as presets.

Only the simulated cell reads these (``sim.truearm``, ``sim.cell``, ``sim.contact``,
``sim.ftsensor``, ``sim.tracker``); the planner and the compensation never do. Three presets:

- ``ideal``: the world earlier dry runs used: exact kinematics, the true compliance a scalar times
  the joint model ronaf identifies, the planner's cutting law times a scalar, sensors without
  absolute error, landmarks touched exactly. Kept for comparison: a result that holds only here
  holds only because truth and model share a structure.
- ``realistic`` (the default of ``ronaf dry-run``): an uncalibrated arm, a compliance and a cutting
  force of other structures than ronaf's models, sensors with the errors their datasheets give.
- ``harsh``: the same, at the upper end of each range.

Every field can be overridden in the ``[sim]`` table of a dry-run config. Units in the names
(``_mm``, ``_deg``, ``_n`` ...) are the config's; the models convert to SI once. Each value's
source is in docs/SIMULATOR.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

from ronaf.models.errors import RonafValueError, checked_value, is_scalar

# Each preset as its changes to the realistic defaults of WorldParams below.
_IDEAL = dict(joint_offset_deg=0.0, link_length_mm=0.0, twist_deg=0.0, tool_offset_mm=0.0, compliance_scale=1.1,
              joint_spread=0.0, tool_coupling=0.0, tool_tilt_deg=0.0, backlash_urad=0.0, force_scale=1.2, axial_ratio=1.4,
              speed_exponent=0.6, radial_ratio=0.0, cortical_mm=1.5, cancellous_density=1.0, density_variation=0.0,
              ft_noise_n=0.03, ft_vibration_n=0.0, ft_bias_walk=0.01, tracker_noise_mm=0.05, tracker_abs_mm=0.0,
              tracker_dropout=0.0, occlusions_per_min=0.0, fle_mm=0.0)
_HARSH = dict(joint_offset_deg=0.03, link_length_mm=0.3, twist_deg=0.02, tool_offset_mm=0.4, compliance_scale=1.25,
              joint_spread=0.3, tool_coupling=0.5, tool_tilt_deg=10.0, backlash_urad=80.0, force_scale=1.35,
              axial_ratio=2.0, speed_exponent=0.8, radial_ratio=0.5, cortical_mm=1.0, cancellous_density=0.4,
              density_variation=0.2, ft_vibration_n=2.0, ft_bias_walk=0.05, tracker_noise_mm=0.1, tracker_abs_mm=0.35,
              tracker_dropout=0.05, occlusions_per_min=6.0, occlusion_s=1.0, fle_mm=0.7, marker_mount="spindle",
              servo_bandwidth_hz=8.0, servo_damping=0.5, controller_delay_cycles=4, mode_hz=15.0, mode_damping=0.03,
              mode_share=0.5, repeatability_mm=0.03, shank_compliance_um_per_n=17.0, tool_rot_compliance_urad_per_n=10.0,
              runout_mm=0.03, burr_radius_error_mm=0.02, climb_ratio=1.5, ploughing_n=1.5, ft_filter_hz=0.0,
              ft_thermal_drift_n=1.0, ft_thermal_tau_s=300.0, arm_thermal_um=150.0, arm_thermal_tau_s=900.0,
              tracker_latency_ms=30.0, tracker_jitter_ms=3.0, tracker_orientation_mm=0.1, head_compliance_um_per_n=5.0)
PRESETS: dict[str, dict] = {"ideal": _IDEAL, "realistic": {}, "harsh": _HARSH}
# A real cell's dynamics at their realistic values (docs/SIMULATOR.md; examples/world_dynamics.toml
# sets the same): not yet in the realistic preset, whose figures ronaf's estimators are judged by,
# until they carry these effects; the harsh preset has them at the upper end.
REALISTIC_DYNAMICS = dict(servo_bandwidth_hz=15.0, servo_damping=0.7, controller_delay_cycles=3, mode_hz=25.0, mode_damping=0.05,
                          mode_share=0.3, repeatability_mm=0.02, arm_thermal_um=50.0, arm_thermal_tau_s=1800.0,
                          marker_mount="spindle", shank_compliance_um_per_n=9.0, tool_rot_compliance_urad_per_n=4.0,
                          runout_mm=0.01, burr_radius_error_mm=0.01, climb_ratio=1.2, ploughing_n=0.5, ft_filter_hz=125.0,
                          ft_thermal_drift_n=0.3, ft_thermal_tau_s=600.0, tracker_latency_ms=15.0, tracker_jitter_ms=1.0,
                          tracker_orientation_mm=0.05, head_compliance_um_per_n=2.0)


@dataclass(frozen=True)
class WorldParams:
    """The simulated world's truth ([sim] table). See docs/SIMULATOR.md for each value's source."""

    world: str = "realistic"
    seed: int = 0
    # --- kinematics: the arm's true geometry differs from the nominal DH table (1-sigma per parameter)
    joint_offset_deg: float = 0.01  # joint zero offsets
    link_length_mm: float = 0.15  # DH a and d
    twist_deg: float = 0.01  # DH alpha
    tool_offset_mm: float = 0.2  # burr centre in the flange frame (tool length and mounting)
    # --- compliance: joints with their own stiffnesses, a coupled tilted tool, gear backlash
    compliance_scale: float = 1.1  # the true arm's overall compliance over the nominal joint table
    joint_spread: float = 0.15  # per-joint log-normal spread of the true joint stiffnesses
    tool_coupling: float = 0.3  # x-z correlation of the tool/holder compliance (0: uncoupled)
    tool_tilt_deg: float = 5.0  # principal axes of the tool compliance turned about tool y
    backlash_urad: float = 30.0  # joints 1-3: lost motion either side of zero torque
    backlash_torque_nm: float = 2.0  # torque over which the backlash is taken up
    # --- cutting force: another law than the planner's
    force_scale: float = 1.15  # specific cutting force, true over the planner's bone
    axial_ratio: float = 1.7  # axial over feed-opposing force (the planner assumes 1.4)
    speed_exponent: float = 0.7  # the feed's exponent (the planner assumes 0.6)
    radial_ratio: float = 0.3  # wall-normal force on side engagement, over the feed-opposing force
    cortical_mm: float = 1.5  # outer cortical table of the skull
    cancellous_density: float = 0.55  # diploe's cutting force over the cortex's
    density_variation: float = 0.1  # RMS of the bone's local density variation (relative)
    density_wavelength_mm: float = 6.0  # its length scale
    # --- the skull's inside: an inner cortical table over soft tissue (dura), unknown to the planner
    skull_depth_mm: float = 6.0  # the inner surface below the bone surface z = 0 of I
    inner_cortex_mm: float = 1.0  # the inner cortical table's thickness above it
    soft_tissue_density: float = 0.02  # the soft tissue's cutting force over the cortex's
    # where the inner surface rises: (x_mm, y_mm, radius_mm, depth_mm) in I, a smooth transition of
    # about a millimetre at the radius
    thin_spots: tuple = ()
    # --- sensors
    ft_noise_n: float = 0.03  # white noise per axis
    ft_vibration_n: float = 1.0  # spindle vibration at the sensor, RMS of |F| over the axes
    ft_vibration_hz: float = 483.0  # its frequency (a 30 000 rpm spindle slowed under load)
    ft_bias_walk: float = 0.02  # bias random walk, N / sqrt(s)
    tracker_noise_mm: float = 0.05  # 3-D RMS jitter of a body
    tracker_abs_mm: float = 0.25  # 3-D RMS volumetric (absolute) error
    tracker_dropout: float = 0.01  # probability a body is missing from a frame
    occlusions_per_min: float = 2.0  # line-of-sight interruptions of the tool marker
    occlusion_s: float = 0.5  # each one's length
    fle_mm: float = 0.5  # fiducial localisation error of a touched landmark (3-D RMS)
    # --- the patient
    drift_mm: float = 0.1  # the patient drifts this far along x ...
    drift_time_s: float = 60.0  # ... over this time
    head_compliance_um_per_n: float = 0.0  # the skull's motion in its clamp under the force on it (seen by the DRB)
    # --- the arm's dynamics
    servo_bandwidth_hz: float = 0.0  # each joint's position loop, second order (0: dead-beat)
    servo_damping: float = 0.7  # its damping ratio
    controller_delay_cycles: int = 1  # cycles from a setpoint's arrival to the joint loop acting on it
    mode_hz: float = 0.0  # one structural mode of arm and holder (0: none) ...
    mode_damping: float = 0.05  # ... its damping ratio ...
    mode_share: float = 0.0  # ... and its share of the arm's static compliance
    repeatability_mm: float = 0.0  # the arm's random positioning error, +-3 sigma per axis (ISO 9283 RP)
    arm_thermal_um: float = 0.0  # the arm's thermal growth at the tool as it warms, saturating ...
    arm_thermal_tau_s: float = 1800.0  # ... with this time constant
    # --- the tool and the cutter
    marker_mount: str = "burr"  # where the tracked tool marker sits: "burr" (rigid with it) or "spindle"
    shank_compliance_um_per_n: float = 0.0  # the shank's bending between spindle and ball, across its axis
    tool_rot_compliance_urad_per_n: float = 0.0  # the holder's rotation under the force (tilts the shank)
    runout_mm: float = 0.0  # the ball's runout: it sweeps a radius this much larger
    burr_radius_error_mm: float = 0.0  # the ball's true radius minus the nominal (may be < 0: a worn burr)
    climb_ratio: float = 1.0  # wall-normal force in climb over conventional milling
    ploughing_n: float = 0.0  # the edge's ploughing force at full engagement, at any feed while engaged
    # --- the sensors' dynamics
    ft_filter_hz: float = 0.0  # the F/T's internal low-pass before sampling (0: none)
    ft_thermal_drift_n: float = 0.0  # the F/T tare's drift as the spindle warms up, saturating ...
    ft_thermal_tau_s: float = 600.0  # ... with this time constant
    tracker_latency_ms: float = 15.0  # the tracker's latency ...
    tracker_jitter_ms: float = 0.0  # ... its jitter (delivery and the stamps it gives)
    tracker_orientation_mm: float = 0.0  # the tracker's error that follows a marker's angle to the cameras (at 45 deg)

    def __post_init__(self) -> None:
        if self.world not in PRESETS:
            raise RonafValueError(f"[sim] world = {self.world!r}: known worlds are {', '.join(PRESETS)}")
        object.__setattr__(self, "thin_spots", _thin_spots(self.thin_spots))
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("world", "seed", "thin_spots", "marker_mount", "burr_radius_error_mm", "controller_delay_cycles"):
                continue
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v) or v < 0:
                raise RonafValueError(f"[sim] {f.name} must be a finite number >= 0, got {v!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise RonafValueError(f"[sim] seed must be an integer >= 0, got {self.seed!r}")
        if self.marker_mount not in ("burr", "spindle"):
            raise RonafValueError(f"[sim] marker_mount must be \"burr\" or \"spindle\", got {self.marker_mount!r}")
        if not (isinstance(self.controller_delay_cycles, int) and 0 <= self.controller_delay_cycles <= 16):
            raise RonafValueError("[sim] controller_delay_cycles must be a whole number 0..16, "
                                  f"got {self.controller_delay_cycles!r}")
        e = self.burr_radius_error_mm
        if not (isinstance(e, (int, float)) and math.isfinite(e) and -1.0 < e < 1.0):
            raise RonafValueError(f"[sim] burr_radius_error_mm must be a number between -1 and 1, got {e!r}")
        if self.mode_share >= 1 or (self.mode_share > 0) != (self.mode_hz > 0):
            raise RonafValueError("[sim] mode_share must be below 1, and a mode needs both mode_hz > 0 and mode_share > 0 "
                                  "(mode_hz = 0 or mode_share = 0 together: no mode)")
        if self.ft_filter_hz >= 450.0:
            raise RonafValueError(f"[sim] ft_filter_hz must be below 450 Hz (the F/T samples at 1 kHz), got {self.ft_filter_hz}")
        for k in ("compliance_scale", "force_scale", "speed_exponent", "cancellous_density", "drift_time_s",
                  "density_wavelength_mm", "ft_vibration_hz", "backlash_torque_nm", "skull_depth_mm", "servo_damping",
                  "mode_damping", "arm_thermal_tau_s", "ft_thermal_tau_s", "climb_ratio"):
            if not getattr(self, k) > 0:
                raise RonafValueError(f"[sim] {k} must be > 0, got {getattr(self, k)!r}")
        if self.speed_exponent > 1 or self.tool_coupling >= 1 or self.tracker_dropout >= 1 or self.density_variation >= 0.5:
            raise RonafValueError("[sim] speed_exponent must be <= 1, tool_coupling < 1, tracker_dropout < 1 and "
                                  "density_variation < 0.5")

    @property
    def shares_ronaf_models(self) -> bool:
        """True for a world whose compliance and cutting law have the structure of ronaf's models."""
        return (self.tool_coupling == 0 and self.tool_tilt_deg == 0 and self.backlash_urad == 0 and self.joint_spread == 0
                and self.radial_ratio == 0 and self.density_variation == 0 and self.cancellous_density == 1
                and self.axial_ratio == 1.4 and self.speed_exponent == 0.6)


def _thin_spots(spots) -> tuple:
    """[sim] thin_spots as a tuple of (x_mm, y_mm, radius_mm, depth_mm), checked."""
    if not isinstance(spots, (list, tuple)):
        raise RonafValueError(f"[sim] thin_spots must be a list of [x_mm, y_mm, radius_mm, depth_mm], got {spots!r}")
    out = []
    for i, sp in enumerate(spots):
        ok = isinstance(sp, (list, tuple)) and len(sp) == 4 and all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in sp)
        if not ok or not (sp[2] > 0 and sp[3] > 0):
            raise RonafValueError(f"[sim] thin_spots[{i}] = {sp!r}: need [x_mm, y_mm, radius_mm > 0, depth_mm > 0] "
                                  "(the inner surface's depth below the bone surface there)")
        out.append(tuple(float(v) for v in sp))
    return tuple(out)


def world_params(sim: dict | None = None, default_world: str = "realistic") -> WorldParams:
    """The world a ``[sim]`` table describes: its ``world`` preset (default ``default_world``) with
    the table's other keys overriding the preset's values. An unknown key or a bad value:
    RonafValueError naming it. ``seeds`` (a list) is the dry run's, not the world's, and is ignored."""
    sim = dict(sim or {})
    sim.pop("seeds", None)
    known = {f.name for f in fields(WorldParams)}
    unknown = set(sim) - known
    if unknown:
        raise RonafValueError(f"[sim]: unknown keys {sorted(unknown)} (known: {sorted(known)})")
    types = {f.name: f.type for f in fields(WorldParams)}
    sim = {k: checked_value("sim", k, v, types[k]) if is_scalar(types[k]) else v for k, v in sim.items()}
    name = sim.pop("world", default_world)
    try:
        return replace(WorldParams(), world=name, **(PRESETS.get(name, {}) | sim))
    except TypeError as e:
        raise RonafValueError(f"[sim]: {e}") from None


def as_table(p: WorldParams) -> dict:
    """The parameters as a plain dict (for metrics.json and the report)."""
    return {f.name: [list(s) for s in p.thin_spots] if f.name == "thin_spots" else getattr(p, f.name) for f in fields(p)}
