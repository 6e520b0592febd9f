"""The corrector's local navigation (a part of ``online.corrector.Corrector``): the local map filled
every cycle, the breakthrough detector, and what a breakthrough does to the stream and the plan."""

from __future__ import annotations

import math

import numpy as np

from ronaf.compensation.online.breakthrough import ramped, region_lift
from ronaf.compensation.online.messages import State
from ronaf.compensation.online.safety import Reason


class LocalNavigation:
    """Mixed into Corrector: uses its state, plan, map, detector, lift_rows, watch_rows and _event."""

    def _phase_map(self, k: int, w: float, p_est_I: np.ndarray, feed_factor: float, events: list) -> None:
        """The local map and the breakthrough detector (``online.breakthrough``): the burr where the
        encoders, the deflection under the measured force and the tracker's frame correction put it
        enters the map with the force met and the material index; the detector fires -> retract."""
        s = self.state
        if s.mode == State.IDLE:
            return
        p_I = p_est_I - self.R_WI.T @ s.corr_tracker if self._tracking else p_est_I
        f_meas = math.sqrt(float(s.F_W @ s.F_W))
        f_pred = math.sqrt(float(s.F_pred_W @ s.F_pred_W)) * feed_factor
        cutting = (s.mode == State.RUNNING and s.ft_state == "fresh" and s.target_rate > 0.0 and s.retract == 0.0
                   and self.watch_rows[k] and self.cfg.breakthrough.enabled)  # a held (stale) force says nothing of the bone
        fired = self.detector.step(f_meas, f_pred, cutting)
        self.map.enter(p_I, self.r, f_meas, self.detector.index)
        if fired:
            self._breakthrough(events, k, p_I, f_meas, f_pred)

    def _breakthrough(self, events: list, k: int, p_I: np.ndarray, f_meas: float, f_pred: float) -> None:
        """The burr left bone at p_I (I): mark the region, lift the rest of the plan over it, stop
        within ~30 ms and retract along the tool axis; paused at the end of the retract."""
        s, bc = self.state, self.cfg.breakthrough
        bottom = float(p_I[2]) - self.r
        self.map.mark(p_I, bottom, bc.exclude_radius)
        lift = region_lift(self.plan.p_I[k:], p_I, bottom, self.r, bc)
        self.lift_rows[k:] = ramped(np.maximum(self.lift_rows[k:], lift), bc.lift_speed * self.plan.dt)
        flat = self.lift_rows <= 0.0  # a lifted row's predicted force is not what the burr meets
        self.watch_rows &= flat & np.append(flat[1:], True)
        s.breakthroughs += 1
        s.target_rate, s.after_feed_hold, s.retract_then = 0.0, State.RETRACT, State.PAUSED
        x, y, z = (float(v) * 1e3 for v in p_I)
        self._event(events, State.RETRACT, Reason.BREAKTHROUGH,
                    f"breakthrough at ({x:.2f}, {y:.2f}, {z - self.r * 1e3:.2f}) mm in I: material index "
                    f"{f_meas / f_pred:.2f} against {self.detector.baseline:.2f} (|F| {f_meas:.1f} N, predicted "
                    f"{f_pred:.1f} N): retracting along the tool axis")

    def lift_at(self) -> float:
        """The plan's lift over excluded regions (m) at plan time tau (rows k, k + 1)."""
        if not self.state.breakthroughs:
            return 0.0
        k, w = self._interp(self.state.tau)
        return float((1.0 - w) * self.lift_rows[k] + w * self.lift_rows[k + 1])

    def _phase_retract(self, events: list) -> None:
        """A retract lifts the burr along the tool axis at retract_speed, then stops (paused, out of
        a breakthrough); resumed after one, the burr comes down at the same speed before the plan
        goes on."""
        s, lim = self.state, self.lim
        if s.mode == State.RETRACT:
            s.retract = min(s.retract + lim.retract_speed * lim.dt, lim.retract_distance)
            if s.retract >= lim.retract_distance:
                if s.retract_then == State.PAUSED:
                    x, y, z, _ = self.map.breaches[-1]
                    self._event(events, State.PAUSED, Reason.BREAKTHROUGH,
                                f"retracted {lim.retract_distance * 1e3:g} mm after the breakthrough at ({x * 1e3:.2f}, "
                                f"{y * 1e3:.2f}, {z * 1e3:.2f}) mm in I: paused; resume goes on with the region lifted over")
                else:
                    self._event(events, State.STOPPED, Reason.RETRACTED, f"retracted {lim.retract_distance * 1e3:g} mm: stopped")
        elif s.mode in (State.RUNNING, State.HOLD) and s.retract > 0.0:
            s.retract = max(s.retract - lim.retract_speed * lim.dt, 0.0)
            if s.retract == 0.0:
                s.retract_then, s.target_rate = State.STOPPED, 1.0
