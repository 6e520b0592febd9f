"""The online force correction of one cycle, compiled (numba): see ``corrector.Corrector.step``."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ronaf.models.jit import njit, warms_up
from ronaf.models.poses import mv


class PlanRows(NamedTuple):
    """The plan as the force correction reads it: planned burr centres p_I (N, 3; m, I), commands
    p_cmd_W (N, 3; m, W), predicted forces F_W (N, 3; N, W), feed directions u_W (N - 1, 3; W, zero
    where the plan stands still), and the registration R_WI (3, 3), t_WI (3,; m)."""

    p_I: np.ndarray
    p_cmd_W: np.ndarray
    F_W: np.ndarray
    u_W: np.ndarray
    R_WI: np.ndarray
    t_WI: np.ndarray


class ForceGains(NamedTuple):
    """The force correction's constants: the force filter's gain a per cycle, the square of the
    least predicted force (N^2) the ratio is learnt at, the fast and slow learning gains per cycle,
    the mode (0 none, 1 scale, 2 measured), whether the lead along the feed takes the smaller ratio,
    the measured mode's largest step per cycle (m), its release factor and its gain (the fraction of
    the measured deflection it corrects), and "scale"'s lateral gain (the fraction of the deflection
    under the measured lateral force it corrects; 0: off)."""

    a: float
    min_sq: float
    b_fast: float
    b_slow: float
    mode: int
    along_min: bool
    max_step: float
    release_factor: float
    measured_gain: float = 1.0
    lateral_gain: float = 0.0


class LearntScale(NamedTuple):
    """The learnt measured-over-predicted force ratio: the fast average's numerator and denominator,
    the slow average's, and the two ratios (clipped to 0.5-2)."""

    num: float
    den: float
    slow_num: float
    slow_den: float
    fast: float
    slow: float


@njit(cache=True)
def nearest_index(t: np.ndarray, t0: float) -> int:
    """Index of the entry of t closest to t0 (entries at -inf never win against a finite one)."""
    best, k = np.inf, 0
    for i in range(t.shape[0]):
        d = abs(t[i] - t0)
        if d < best:
            best, k = d, i
    return k


@njit(cache=True)
def force_correction(rows: PlanRows, k: int, w: float, C: np.ndarray, F_meas: np.ndarray, F_pred_f: np.ndarray,
                     corr_force: np.ndarray, corr_tracker: np.ndarray, feed_factor: float, fresh_running: bool, gains: ForceGains,
                     learnt: LearntScale, corr_lateral: np.ndarray):
    """One cycle of the online force correction of ``Corrector.step`` (see there), compiled: the
    plan at (k, w) between rows k and k + 1, the predicted force through the measurement's filter,
    the learnt measured-over-predicted ratios (learnt only when ``fresh_running`` and the predicted
    force exceeds sqrt(gains.min_sq)), and the correction of ``gains.mode``: 0 none, 1 "scale" (the
    plan's force times the learnt ratio through the compliance C (m/N, W) at the measured joints;
    along the feed the smaller ratio when ``gains.along_min``), 2 "measured" (the deflection under
    the measured force F_meas (N, W) across the feed, rate-limited to gains.max_step per cycle,
    gains.release_factor times faster while shrinking; only when ``fresh_running``). ``feed_factor`` is
    the feed rate to the force exponent (the force's fraction at this feed). With "scale" and
    gains.lateral_gain > 0 also the lateral part: the plan predicts no force across the feed in the
    bone's plane (a ball's feed force opposes the feed, its axial part is along the tool axis), so the
    measured force there (the wall-normal push of a side cut) is corrected from the measurement:
    corr_lateral moves toward -lateral_gain C F_lat at gains.max_step per cycle (release_factor times
    faster while shrinking), frozen unless ``fresh_running``; it is a loop on a measured force, stable
    where lateral_gain times the model's over the arm's compliance stays below 1 (docs/SIMULATOR.md).
    Returns (F_pred_f, p_cmd, F_pred, corr_force, unload, corr, learnt, corr_lateral), vectors in W
    (m, N), learnt with a LearntScale's fields. ``rows``, ``gains`` and
    ``learnt`` may be the records or plain tuples of their fields (the corrector passes plain
    tuples, which numba's dispatcher types faster)."""
    p_I, p_cmd_rows, F_rows, u_rows, R_WI, t_WI = rows
    a, min_sq, b_fast, b_slow, mode, along_min, max_step, release_factor, kappa, lateral_gain = gains
    scale_num, scale_den, slow_num, slow_den, force_scale, force_scale_slow = learnt
    c0 = 1.0 - w
    p_plan = np.empty(3)
    p_cmd = np.empty(3)
    F_pred = np.empty(3)
    Ff = np.empty(3)
    for i in range(3):
        p_plan[i] = c0 * p_I[k, i] + w * p_I[k + 1, i]
        p_cmd[i] = c0 * p_cmd_rows[k, i] + w * p_cmd_rows[k + 1, i]
        F_pred[i] = c0 * F_rows[k, i] + w * F_rows[k + 1, i]
        Ff[i] = F_pred_f[i] + a * (F_pred[i] - F_pred_f[i])  # delayed like the measurement
    p_plan_W = mv(R_WI, p_plan)
    for i in range(3):
        p_plan_W[i] += t_WI[i]
    n2 = (Ff[0] * Ff[0] + Ff[1] * Ff[1] + Ff[2] * Ff[2]) * feed_factor * feed_factor
    if fresh_running and n2 > min_sq:
        m = (F_meas[0] * Ff[0] + F_meas[1] * Ff[1] + F_meas[2] * Ff[2]) * feed_factor
        scale_num += b_fast * (m - scale_num)
        scale_den += b_fast * (n2 - scale_den)
        force_scale = min(max(scale_num / scale_den, 0.5), 2.0)
        slow_num += b_slow * (m - slow_num)
        slow_den += b_slow * (n2 - slow_den)
        force_scale_slow = min(max(slow_num / slow_den, 0.5), 2.0)
    comp = p_plan_W - p_cmd  # what the plan already compensated (C F_pred, or nothing), at full feed
    cf = corr_force.copy()
    if mode == 1:
        CF = mv(C, F_pred)
        g = -(feed_factor * force_scale)
        lead = np.empty(3)
        for i in range(3):
            lead[i] = g * CF[i]
        along = min(force_scale, force_scale_slow) if along_min else force_scale
        if along < force_scale:
            lu = (1.0 - along / force_scale) * (lead[0] * u_rows[k, 0] + lead[1] * u_rows[k, 1] + lead[2] * u_rows[k, 2])
            for i in range(3):
                lead[i] -= lu * u_rows[k, i]
        for i in range(3):
            cf[i] = feed_factor * comp[i] + lead[i]
        if lateral_gain > 0.0:
            lat = _lateral(R_WI, u_rows[k], C, F_meas, corr_lateral, fresh_running, lateral_gain, max_step, release_factor)
            for i in range(3):
                cf[i] += lat[i]
            corr_lateral = lat
    elif mode == 2 and fresh_running:
        CF = mv(C, F_meas)
        desired = np.empty(3)
        for i in range(3):
            desired[i] = comp[i] - kappa * CF[i]
        du = desired[0] * u_rows[k, 0] + desired[1] * u_rows[k, 1] + desired[2] * u_rows[k, 2]
        for i in range(3):
            desired[i] -= du * u_rows[k, i]
        d = desired - corr_force
        n = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        step = max_step
        if desired[0] ** 2 + desired[1] ** 2 + desired[2] ** 2 < corr_force[0] ** 2 + corr_force[1] ** 2 + corr_force[2] ** 2:
            step *= release_factor
        for i in range(3):
            cf[i] = desired[i] if n <= step else corr_force[i] + d[i] * (step / n)
    unload = np.zeros(3)
    if mode != 2:  # the plan's own compensation at the current feed (a measured force falls with the feed by itself)
        for i in range(3):
            unload[i] = (1.0 - feed_factor) * comp[i]
    corr = cf + corr_tracker
    return (Ff, p_cmd, F_pred, cf, unload, corr, (scale_num, scale_den, slow_num, slow_den, force_scale, force_scale_slow),
            corr_lateral)


@njit(cache=True)
def _lateral(R_WI: np.ndarray, u: np.ndarray, C: np.ndarray, F_meas: np.ndarray, last: np.ndarray, fresh_running: bool,
             gain: float, max_step: float, release_factor: float) -> np.ndarray:
    """The lateral correction of one cycle (m, W): toward -gain C F_lat, F_lat the measured force
    across the feed u in the plane normal to the tool axis (z of I), rate-limited; ``last`` held where
    the stream is not running fresh or the plan stands still."""
    z = R_WI[:, 2]
    wv = np.array([z[1] * u[2] - z[2] * u[1], z[2] * u[0] - z[0] * u[2], z[0] * u[1] - z[1] * u[0]])
    nw = math.sqrt(wv[0] * wv[0] + wv[1] * wv[1] + wv[2] * wv[2])
    if not fresh_running or nw < 0.1:
        return last.copy()
    f = (F_meas[0] * wv[0] + F_meas[1] * wv[1] + F_meas[2] * wv[2]) / (nw * nw)
    CF = mv(C, wv)
    d = np.empty(3)
    for i in range(3):
        d[i] = -gain * f * CF[i] - last[i]
    n = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
    step = max_step
    desired_sq = gain * gain * f * f * (CF[0] * CF[0] + CF[1] * CF[1] + CF[2] * CF[2])
    if desired_sq < last[0] * last[0] + last[1] * last[1] + last[2] * last[2]:
        step *= release_factor
    out = last.copy()
    for i in range(3):
        out[i] = last[i] + d[i] if n <= step else last[i] + d[i] * (step / n)
    return out



@warms_up
def _warm_up() -> None:
    e3 = np.array([0.0, 0.0, 1.0])
    nearest_index(np.zeros(4), 0.0)
    R3 = np.zeros((2, 3))
    rows = PlanRows(R3, R3, R3, R3[:1], np.eye(3), e3)
    for mode in (0, 1, 2):
        force_correction(tuple(rows), 0, 0.5, np.eye(3), e3, e3, e3, e3, 1.0, True,
                         tuple(ForceGains(0.1, 1.0, 0.1, 0.01, mode, True, 1e-5, 1.0, 1.0, 0.5)), (0.0, 0.0, 0.0, 0.0, 1.0, 1.0),
                         np.zeros(3))


def tare_update(tare: np.ndarray | None, n: int, t0: float, f_S: np.ndarray, t: float, in_air: bool,
                tare_s: float) -> tuple[np.ndarray, int, float]:
    """The F/T sensor's zero (N, sensor frame) after the sample f_S taken at t (s): the mean of the
    samples of the first ``tare_s`` seconds while the burr is in the air (one sample alone carries
    the spindle's vibration, ~1 N), then frozen (n = 0), also as soon as it is no longer in the air.
    Returns (tare, samples in it or 0 once frozen, time of the first)."""
    if tare is None:
        return f_S.copy(), 1, t
    if n > 0 and in_air and t - t0 < tare_s:
        return tare + (f_S - tare) / (n + 1), n + 1, t0
    return tare, 0, t0
