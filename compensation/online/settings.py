"""What the corrector is set up with: the safety limits, the calibration that switches the tracker loop on, the gains of the
force correction, the feed override and the filters (docs/CONFIG.md, [corrector])."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ronaf.compensation.online.breakthrough import BreakthroughConfig
from ronaf.compensation.online.safety import SafetyLimits
from ronaf.models.errors import RonafValueError
from ronaf.models.stiffness import ComplianceModel


@dataclass(frozen=True)
class CorrectorConfig:
    """What the corrector needs beyond the plan: the limits, the calibration (X_MT tool marker ->
    burr centre, X_DI patient DRB -> implant; None switches the tracker loop off), gains and the
    model used for the online force correction (None: the plan's; use_force False switches it off)."""

    limits: SafetyLimits = field(default_factory=SafetyLimits)
    X_MT: np.ndarray | None = None
    X_DI: np.ndarray | None = None
    use_force: bool = True
    force_filter_s: float = 0.01
    tare_s: float = 0.25  # the F/T zero: the mean of the samples of this long, in the air before the start
    tracker_gain: float = 1.0  # 1/s, integral gain of the tracker loop
    # um/N across the tool axis between the tracked tool marker and the burr's ball: a marker on the
    # spindle body does not see the shank's bending nor the holder's rotation, and the tracker loop
    # adds this compliance times the measured force to where it sees the burr (0: a marker on the burr)
    unseen_tool_um_per_n: float = 0.0
    feed_accel: float = 4.0  # 1/s^2 on the plan-time rate (stop from full feed in ~0.35 s)
    feed_jerk: float = 40.0
    model: ComplianceModel | None = None  # for the online correction; None: the plan's (or the RX90 default)
    drb_filter_s: float = 0.25  # averaging of the DRB pose before the moved-check
    release_factor: float = 10.0  # a shrinking force correction may unwind this much faster
    measured_gain: float = 1.0  # "measured": the fraction of the measured deflection corrected (the paper: 1)
    lateral_gain: float = 0.4  # "scale": the fraction of the deflection under the measured lateral force corrected
    drb_reference_frames: int = 30  # frames averaged into the reference at the start
    feed_override: bool = True  # slow the plan where the measured force exceeds force_target
    force_target: float | None = None  # N; None: the force limit the plan was made with
    override_filter_s: float = 0.05
    override_lookahead_s: float = 0.5  # the plan's force this far ahead (at full feed) also slows the feed
    override_lookahead_margin: float = 0.85  # ... aiming this far below force_target
    override_min: float = 0.2
    force_correction: str = "scale"  # "scale" or "measured" (see the module docstring)
    scale_filter_s: float = 0.3  # averaging of the measured-over-predicted force ratio
    # ... and a slow average of it: the look-ahead uses the larger of the two, because the fast one
    # dips while the force winds up (the true force lags the prediction by ~0.1 s on the RX90)
    scale_slow_filter_s: float = 5.0
    scale_min_force: float = 3.0  # N: the ratio is learnt only where the prediction is at least this
    # "scale", along the planned feed: "min" scales the lead by the smaller of the fast and the slow
    # ratio, "fast" by the fast one like the rest (see the module docstring)
    along_feed_scale: str = "min"
    breakthrough: BreakthroughConfig = field(default_factory=BreakthroughConfig)  # [breakthrough]

    def __post_init__(self) -> None:
        if self.force_correction not in ("measured", "scale"):
            raise RonafValueError(f"force_correction must be measured or scale, got {self.force_correction!r}")
        if self.along_feed_scale not in ("min", "fast"):
            raise RonafValueError(f"along_feed_scale must be min or fast, got {self.along_feed_scale!r}")
        if not (np.isfinite(self.unseen_tool_um_per_n) and 0 <= self.unseen_tool_um_per_n <= 1000):
            raise RonafValueError(f"unseen_tool_um_per_n must be in [0, 1000] um/N, got {self.unseen_tool_um_per_n}")
        if not 0 <= self.lateral_gain <= 1:
            raise RonafValueError(f"lateral_gain must be in [0, 1], got {self.lateral_gain}")
        if not 0 < self.measured_gain <= 2:
            raise RonafValueError(f"measured_gain must be in (0, 2], got {self.measured_gain}")
        if not self.tare_s >= 0:
            raise RonafValueError(f"tare_s must be >= 0 s, got {self.tare_s}")
        if not (self.force_filter_s >= 0 and self.scale_filter_s > 0 and self.scale_slow_filter_s > 0
                and self.scale_min_force > 0):
            raise RonafValueError("force_filter_s >= 0, scale_filter_s > 0, scale_slow_filter_s > 0 and "
                                  "scale_min_force > 0 expected")
        target_ok = self.force_target is None or self.force_target > 0
        if not (0 < self.override_min <= 1 and self.override_filter_s >= 0 and target_ok):
            raise RonafValueError("override_min in (0, 1], override_filter_s >= 0 and force_target > 0 expected")
