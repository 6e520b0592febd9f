"""The dry run's goals, judged on one seed's metrics and on the spread over seeds (median and worst)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np


@dataclass(frozen=True)
class Goal:
    """A goal on a figure of the metrics: ``value(metrics)`` (None where the run lacks it) compared
    with ``target`` by ``op`` ('<=', '>', '>='); over seeds judged on the median or on every seed."""

    name: str
    value: Callable[[dict], float | None]
    op: str
    target: float
    over_seeds: str  # "median" or "every"


def _v(variant: str, key: str):
    return lambda m: m["variants"].get(variant, {}).get(key)


def _ratio(m: dict, other: str) -> float | None:
    v = m["variants"]
    if "full" not in v or other not in v or not v["full"]["rms_error_mm"] > 0:
        return None
    return v[other]["rms_error_mm"] / v["full"]["rms_error_mm"]


def _estimator_ratio(m: dict) -> float | None:
    e = m.get("estimator")
    if not e or not e["ronaf"]["rms_mm"] > 0:
        return None
    return e["paper"]["rms_mm"] / e["ronaf"]["rms_mm"]


def _with_thin_spot(key: str):
    """full's ``key`` where the simulated skull has a thin spot (else the goal does not apply)."""
    return lambda m: m["variants"].get("full", {}).get(key) if m.get("world", {}).get("thin_spots") else None


GOALS = (
    # the patient's: against the bed where it truly is (the registration's error included); 0.35 mm is
    # the worst lateral error otological robots reach at the target
    Goal("full: max anatomical error [mm]", _v("full", "anatomical_max_error_mm"), "<=", 0.35, "median"),
    Goal("full: anatomical overcut toward the dura [mm]", _v("full", "anatomical_max_overcut_mm"), "<=", 0.05, "every"),
    # the compensation's share: in the implant frame as the system registered it
    Goal("full: max compensation error [mm]", _v("full", "max_error_mm"), "<=", 0.1, "median"),
    Goal("full: rms compensation error [mm]", _v("full", "rms_error_mm"), "<=", 0.03, "median"),
    Goal("full: overcut as registered [mm]", _v("full", "max_overcut_mm"), "<=", 0.05, "every"),
    Goal("none: max tracking error [mm]", _v("none", "max_tracking_error_mm"), ">", 0.3, "median"),
    Goal("estimator: paper rms / ronaf rms", _estimator_ratio, ">=", 3.0, "median"),
    Goal("rms error: paper / full", lambda m: _ratio(m, "paper"), ">", 1.0, "every"),
    Goal("rms error: paper-tip / full", lambda m: _ratio(m, "paper-tip"), ">", 1.0, "every"),
    Goal("full: local map rms error [mm]", _v("full", "map_rms_error_mm"), "<=", 0.05, "every"),
    Goal("full: false alarms of the breakthrough detector", _v("full", "false_alarms"), "<=", 0, "every"),
    Goal("full: breakthrough below the inner surface [mm]", _with_thin_spot("breakthrough_mm"), "<=", 0.2, "every"),
    Goal("full: detection latency [ms]", _with_thin_spot("detection_latency_ms"), "<=", 20.0, "every"),
)

_OPS = {"<=": lambda a, b: a <= b, ">": lambda a, b: a > b, ">=": lambda a, b: a >= b}


def judge(metrics: dict) -> list[dict]:
    """Each goal on one seed's metrics: {goal, value, target, op, passed} (goals the run cannot
    judge, e.g. without the variants they need, are left out)."""
    out = []
    for g in GOALS:
        v = g.value(metrics)
        if v is not None:
            out.append({"goal": g.name, "value": float(v), "op": g.op, "target": g.target, "passed": _passes(g, v)})
    return out


def _passes(g: Goal, v: float) -> bool:
    """The goal judged on the value as the report prints it (three decimals): 0.0304 is "0.030", and
    meets "<= 0.03"."""
    return bool(_OPS[g.op](round(float(v), 3), g.target))


def _worst(values: list[float], op: str) -> float:
    return float(max(values) if op == "<=" else min(values))


def judge_seeds(per_seed: list[dict]) -> list[dict]:
    """Each goal over seeds: on the median, or on the worst seed, as the goal says."""
    out = []
    for g in GOALS:
        vals = [g.value(m) for m in per_seed]
        vals = [float(v) for v in vals if v is not None]
        if not vals:
            continue
        v = float(np.median(vals)) if g.over_seeds == "median" else _worst(vals, g.op)
        out.append({"goal": g.name, "value": v, "op": g.op, "target": g.target, "passed": _passes(g, v),
                    "over_seeds": g.over_seeds, "median": float(np.median(vals)), "worst": _worst(vals, g.op)})
    return out


# which way is worse, per metric: larger for errors, forces, times and misses; "finished" is worst False
LOWER_IS_WORSE = ("finished", "breakthrough_detected")  # true is better: the worst seed is the smallest


def spread(per_seed: list[dict]) -> dict:
    """Per variant and numeric metric: {"median", "p95", "worst", "values"} over the seeds (p95: the
    95th percentile, toward the worse side); per variant also the stop states seen."""
    out: dict = {}
    names = per_seed[0]["variants"].keys()
    for name in names:
        rows = [m["variants"][name] for m in per_seed]
        d = {}
        for key in dict.fromkeys(k for r in rows for k in r):  # a figure some seeds have none of (None) counts where it is
            vals = [float(r[key]) for r in rows if isinstance(r.get(key), (int, float))]
            if not vals:
                continue
            low = key in LOWER_IS_WORSE
            d[key] = {"median": float(np.median(vals)), "p95": float(np.percentile(vals, 5 if low else 95)),
                      "worst": float(min(vals) if low else max(vals)), "values": vals}
        d["final_states"] = [r["final_state"] for r in rows]
        d["finished_all"] = all(r["finished"] for r in rows)
        out[name] = d
    if all("estimator" in m for m in per_seed):
        est = {}
        for k in per_seed[0]["estimator"]:
            vals = [m["estimator"][k]["rms_mm"] for m in per_seed]
            est[k] = {"median_rms_mm": float(np.median(vals)), "worst_rms_mm": float(max(vals))}
        out["estimator"] = est
    return out


def registration_spread(per_seed: list[dict]) -> dict | None:
    """The registration's error budget at the bed over the seeds: per part its median and the value
    farthest from zero; None where a seed has none."""
    if not all("registration_budget" in m for m in per_seed):
        return None
    out = {}
    for k in per_seed[0]["registration_budget"]:
        v = np.array([m["registration_budget"][k] for m in per_seed])
        out[k] = {"median": float(np.median(v)), "worst": float(v[np.argmax(np.abs(v))])}
    return out
