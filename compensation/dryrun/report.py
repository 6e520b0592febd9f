"""The dry run's self-contained HTML report: the table, the paper's Figs. 6 and 7, the error map, a section of the milled
surface."""

from __future__ import annotations

import base64
import io
import json

import numpy as np
from scipy.spatial import cKDTree

from ronaf.compensation.precomp.plandir import StreamPlan


def error_grid(p: np.ndarray, e: np.ndarray, lo: np.ndarray, hi: np.ndarray, cell: float = 0.1e-3) -> tuple[np.ndarray, list]:
    """The largest of the errors ``e`` (any unit) of the points ``p`` (N, 3, m, frame I) in each
    ``cell`` x ``cell`` square of the top view from ``lo`` to ``hi`` (x, y, m): (G (nx, ny), NaN where
    no point fell; extent [x0, x1, y0, y1] in mm for imshow). Points outside are left out."""
    n = np.maximum(np.ceil((np.asarray(hi) - lo) / cell).astype(int), 1)
    ij = np.floor((p[:, :2] - lo) / cell).astype(int)
    inside = np.all((ij >= 0) & (ij < n), axis=1)
    G = np.full(n, np.nan)
    np.fmax.at(G, (ij[inside, 0], ij[inside, 1]), np.asarray(e, float)[inside])  # fmax: NaN (no point yet) loses
    x1, y1 = lo + n * cell
    return G, [lo[0] * 1e3, x1 * 1e3, lo[1] * 1e3, y1 * 1e3]


def decimated(t: np.ndarray, y: np.ndarray, n: int = 3000) -> tuple[np.ndarray, np.ndarray]:
    """A long series (t, y) as at most 2 n points that keep its envelope: the smallest and the largest
    value of each of n equal spans of samples, in time order (a line drawn of them looks like the
    whole series at a report's resolution)."""
    m = len(t)
    if m <= 2 * n:
        return t, y
    b = -(-m // n)  # samples per span (the last one padded with its last value)
    Y = np.concatenate([y, np.full(n * b - m, y[-1])]).reshape(n, b)
    start = np.arange(n) * b
    i, j = start + np.argmin(Y, axis=1), start + np.argmax(Y, axis=1)
    idx = np.minimum(np.column_stack([np.minimum(i, j), np.maximum(i, j)]).ravel(), m - 1)
    return t[idx], y[idx]


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


_COLOURS = {"none": "tab:red", "paper": "tab:orange", "paper-tip": "tab:brown", "paper-tip-raw": "tab:pink",
            "precomp": "tab:purple", "full": "tab:green"}

_ABOUT = {"none": "the plan without compensation; force-limited feeds",
          "paper": "the paper's system: none's motion, the position estimate (map, detector) through the paper's stiffness; "
                   "its estimator below",
          "paper-tip": "the paper's next step: the tip corrected online from the measured force with its diagonal stiffness, "
                       "at a stable gain (gain x largest loop eigenvalue <= 0.5)",
          "paper-tip-raw": "paper-tip at the paper's gain 1 (above the loop's stability bound where its eigenvalue is > 1)",
          "precomp": "ronaf's pre-compensated plan alone",
          "full": "pre-compensation plus online correction from the F/T sensor and the tracker"}

_ROWS = (("anatomical_max_error_mm", "max anatomical error [mm] (the bed where it truly is)"),
         ("anatomical_rms_error_mm", "rms anatomical error [mm]"),
         ("anatomical_max_overcut_mm", "anatomical overcut toward the dura [mm]"),
         ("anatomical_floor_overcut_mm", "... of it on the floor [mm]"), ("anatomical_wall_overcut_mm", "... on the walls [mm]"),
         ("max_error_mm", "max compensation error [mm] (as registered)"), ("rms_error_mm", "rms compensation error [mm]"),
         ("p95_error_mm", "p95 compensation error [mm]"), ("max_overcut_mm", "overcut as registered [mm]"),
         ("floor_overcut_mm", "... of it on the floor [mm]"), ("wall_overcut_mm", "... on the walls [mm]"),
         ("max_tracking_error_mm", "max tracking error [mm]"), ("rms_tracking_error_mm", "rms tracking error [mm]"),
         ("max_force_n", "max force [N]"),
         ("milling_time_s", "milling time [s]"), ("deadline_misses", "deadline misses"),
         ("sim_unsettled_pct", "unsettled contact periods [%]"),
         ("map_rms_error_mm", "local map: rms error of its surface [mm]"),
         ("map_max_error_mm", "local map: max error of its surface [mm]"),
         ("breakthrough_mm", "breakthrough below the inner surface [mm]"),
         ("breached_area_mm2", "area milled below the inner surface [mm^2]"),
         ("breakthrough_detected", "breakthrough detected"), ("detection_latency_ms", "detection latency [ms]"),
         ("penetration_at_detection_mm", "penetration at detection [mm]"), ("detections", "detections"),
         ("false_alarms", "false alarms"))


def _fmt(v) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, float):
        return f"{v:.3f}"
    if isinstance(v, list):
        return "(" + ", ".join(f"{x:.2f}" if isinstance(x, float) else str(x) for x in v) + ")"
    return str(v)


def _table(header: list[str], rows: list[list]) -> str:
    head = "".join(f"<th>{h}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{_fmt(c)}</td>" for c in row) + "</tr>" for row in rows)
    return f"<table><tr>{head}</tr>{body}</table>"


def _goals_table(goals: list[dict], seeds: bool = False) -> str:
    rows = [[("met" if g["passed"] else "<b>missed</b>"), g["goal"], f"{g['op']} {g['target']}", g["value"]]
            + ([g["over_seeds"], g["median"], g["worst"]] if seeds else []) for g in goals]
    return _table(["", "goal", "target", "value"] + (["judged on", "median", "worst"] if seeds else []), rows)


def _page(title: str, body: str) -> str:
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>ronaf dry run: {title}</title>
<style>body{{font-family:sans-serif;max-width:1100px;margin:auto;padding:0 1em}}table{{border-collapse:collapse;margin:0.5em 0}}
td,th{{border:1px solid #999;padding:3px 7px;text-align:right;font-size:90%}}td:first-child,th:first-child{{text-align:left}}
img{{max-width:100%}}</style></head><body><h1>ronaf dry run: {title}</h1>{body}</body></html>"""


def compared(names) -> tuple[str, str | None]:
    """(the variant the figures show, the one they compare it with, or None) of the variants ``names``."""
    ref = next(n for n in ("full", "precomp", "paper-tip", "paper-tip-raw", "none", "paper") if n in names)
    return ref, "none" if "none" in names and ref != "none" else None


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def path_figures(runs: dict, variants: dict, plan: StreamPlan, bed, r: float) -> list[tuple[str, str]]:
    """The figures of the variant shown and the one compared (``compared``; their runs and metrics in
    ``runs`` and ``variants``): position and force over time, the error map, the section through the
    milled surface, the local map. They can be drawn before the other variants have ended."""
    plt = _pyplot()
    X_PI = np.linalg.inv(bed.X_IP)  # the true implant frame into the plan's as registered
    to_P = lambda p: p @ X_PI[:3, :3].T + X_PI[:3, 3]  # noqa: E731
    ref, base = compared(runs)
    figs = []
    # Fig. 6: per axis planned (expected) position, force, corrected (actual) position over time
    fig, ax = plt.subplots(3, 2, figsize=(11, 7), sharex=True)
    for i, a in enumerate("xyz"):
        for n in filter(None, (base, ref)):
            ax[i, 0].plot(*decimated(runs[n].t, to_P(runs[n].actual_I)[:, i] * 1e3), lw=0.6, label=n, color=_COLOURS[n])
        ax[i, 0].plot(*decimated(runs[ref].t, runs[ref].planned_I[:, i] * 1e3), lw=0.6, ls="--", label="planned (expected)",
                      color="k")
        ax[i, 0].set_ylabel(f"{a} [mm]")
        ax[i, 1].plot(*decimated(runs[ref].t, runs[ref].F_true_I[:, i]), lw=0.6, color="tab:blue")
        ax[i, 1].set_ylabel(f"F{a} [N]")
    ax[0, 0].legend(fontsize=7, loc="upper right")  # "best" would search 400k points for a place
    ax[2, 0].set_xlabel("t [s]")
    ax[2, 1].set_xlabel("t [s]")
    fig.suptitle(f"Fig. 6: burr centre per axis (implant frame as registered) and the force on the tool ({ref})")
    fig.tight_layout()
    figs.append(("Position and force over time (paper's Fig. 6)", _png(fig)))
    # error map (top view coloured by the compensation error), the worst error and overcut marked
    tree = cKDTree(plan.p_I)
    shown = list(dict.fromkeys(filter(None, (base, ref))))
    fig, ax = plt.subplots(1, len(shown), figsize=(5.5 * len(shown) + 0.5, 4.5), squeeze=False)
    lo, hi = plan.p_I[:, :2].min(0) - r, plan.p_I[:, :2].max(0) + r
    vmax = max(0.05, max(variants[n]["p95_error_mm"] for n in shown))
    for a, name in zip(ax[0], shown):
        run = runs[name]
        p = to_P(run.actual_I[run.actual_I[:, 2] - r < 0])
        G, extent = error_grid(p, tree.query(p)[0] * 1e3 if len(p) else np.zeros(0), lo, hi)
        im = a.imshow(G.T, origin="lower", extent=extent, cmap="viridis", vmin=0, vmax=vmax, interpolation="nearest")
        m = variants[name]
        for key, mark, label in (("worst_error_at_mm", "rx", "worst error"), ("worst_overcut_at_mm", "w^", "worst overcut")):
            if m.get(key):
                a.plot(m[key][0], m[key][1], mark, ms=9, mew=2,
                       label=f"{label} {m[key.replace('worst_', 'max_').replace('_at_mm', '_mm')]:.3f} mm")
        a.legend(fontsize=7, loc="upper right")
        a.set_title(f"{name}: worst distance to the planned path [mm]", fontsize=9)
        a.set_xlabel("x [mm]")
        plt.colorbar(im, ax=a)
    fig.tight_layout()
    figs.append(("Error map on the bed (top view, the worst error and overcut marked)", _png(fig)))
    # milled surface against the planned bed: a section through the middle
    fig, ax = plt.subplots(figsize=(11, 3.5))
    x, y = bed.map.coords()
    j = int(np.argmin(np.abs(y - np.median(plan.p_I[:, 1]))))
    ax.plot(x * 1e3, bed.map.h[:, j] * 1e3, "k", lw=1, label="planned bed (as registered)")
    for n in shown:
        ax.plot(x * 1e3, runs[n].milled.h[:, j] * 1e3, color=_COLOURS[n], lw=0.8, label=f"milled, {n}")
    ax.set_xlabel("x [mm] (true implant frame)")
    ax.set_ylabel("bone surface z [mm]")
    ax.legend(fontsize=8)
    fig.suptitle(f"Milled surface against the planned bed (section at y = {y[j] * 1e3:.1f} mm)")
    fig.tight_layout()
    figs.append(("Milled surface against the planned bed", _png(fig)))
    if runs[ref].map is not None:
        figs.append(_map_figure(runs[ref], ref, variants[ref], bed, plt))
    return figs


def side_figure(runs: dict, plan: StreamPlan, bed, r: float) -> tuple[str, str]:
    """Fig. 7: the side view X/Z of every variant's path against the plan's."""
    plt = _pyplot()
    X_PI = np.linalg.inv(bed.X_IP)
    to_P = lambda p: p @ X_PI[:3, :3].T + X_PI[:3, 3]  # noqa: E731
    names = [n for n in _COLOURS if n in runs]
    fig, ax = plt.subplots(figsize=(11, 4))
    for name in names:
        p = to_P(runs[name].actual_I)
        sel = np.flatnonzero(runs[name].actual_I[:, 2] - r < 0.5e-3)
        sel = sel[::max(1, len(sel) // 30000)]  # points 20 um apart at most: the picture stays the same
        ax.plot(p[sel, 0] * 1e3, p[sel, 2] * 1e3, ".", ms=0.5, color=_COLOURS[name], label=name)
    sel = np.flatnonzero(plan.p_I[:, 2] - r < 0.5e-3)
    sel = sel[::max(1, len(sel) // 30000)]
    ax.plot(plan.p_I[sel, 0] * 1e3, plan.p_I[sel, 2] * 1e3, ".", ms=0.5, color="k", label="planned")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("z of the burr centre [mm]")
    ax.legend(markerscale=10, fontsize=8, loc="upper right")
    fig.suptitle("Fig. 7: side view, planned against effective path")
    fig.tight_layout()
    return "Side view X/Z (paper's Fig. 7)", _png(fig)


def budget_figure(metrics: dict) -> tuple[str, str]:
    """The error budget at the bed: per variant the anatomical rms error beside the registration's
    rms over the bed and the error in the registered frame; the registration's error at the bed in
    the tracker loop's frame and what each estimate adds to it (``dryrun.seed.registration_budget``)."""
    plt = _pyplot()
    B, reg = metrics["budget"], metrics.get("registration_budget", {})
    names = [n for n in _COLOURS if n in B]
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8), gridspec_kw={"width_ratios": [1.6, 1]})
    x = np.arange(len(names))
    for k, (key, label) in enumerate((("anatomical_rms_mm", "anatomical rms"), ("registration_rms_mm", "registration rms"),
                                      ("compensation_rms_mm", "rms as registered"))):
        ax[0].bar(x + (k - 1) * 0.27, [B[n][key] for n in names], 0.27, label=label)
    ax[0].set_xticks(x, names, fontsize=8)
    ax[0].set_ylabel("mm at the bed")
    ax[0].legend(fontsize=8)
    ax[0].set_title("each variant's anatomical error, the registration's, and the error as registered", fontsize=9)
    parts = [("at_bed_mm", "registration\nat the bed"), ("tool_calibration_mm", "tool\ncalibration"),
             ("patient_registration_mm", "patient\nregistration"), ("tracker_mm", "tracker")]
    parts = [(k, lbl) for k, lbl in parts if k in reg]
    ax[1].bar(range(len(parts)), [reg[k] for k, _ in parts], color=["k"] + ["tab:gray"] * (len(parts) - 1))
    ax[1].set_xticks(range(len(parts)), [lbl for _, lbl in parts], fontsize=8)
    ax[1].axhline(0, color="k", lw=0.5)
    ax[1].set_ylabel("mm at the bed")
    ax[1].set_title("the registration, and what each estimate adds", fontsize=9)
    fig.tight_layout()
    return "Error budget at the bed", _png(fig)


def _map_figure(run, name: str, m: dict, bed, plt) -> tuple[str, str]:
    """The local map (``online.localmap.draw_map``) beside a section through it and the true milled
    surface."""
    from ronaf.compensation.online.localmap import draw_map, extent_mm

    mp = run.map
    fig, ax = plt.subplots(1, 3, figsize=(15, 4.2))
    draw_map(fig, ax[:2], mp, name)
    x0, x1, y0, _ = extent_mm(mp)
    h = mp["surface"]
    j = h.shape[1] // 2
    y = y0 + float(mp["res"]) * 1e3 * j
    mx, my = run.milled.coords()
    jt = int(np.argmin(np.abs(my - y * 1e-3)))
    ax[2].plot(mx * 1e3, run.milled.h[:, jt] * 1e3, "k", lw=1, label="true milled surface")
    ax[2].plot(np.linspace(x0, x1, h.shape[0], endpoint=False), h[:, j] * 1e3, color="tab:orange", lw=0.8, label="the map")
    ax[2].set(xlabel="x [mm]", ylabel="z [mm]", title=f"section at y = {y:.1f} mm: map error rms "
              f"{m.get('map_rms_error_mm', float('nan')):.3f} mm, max {m.get('map_max_error_mm', float('nan')):.3f} mm")
    ax[2].title.set_fontsize(9)
    ax[2].legend(fontsize=8)
    fig.tight_layout()
    return "The local map (what the cell measured) beside the true milled surface", _png(fig)


def report_html(runs: dict, metrics: dict, plan: StreamPlan, bed, r: float, title: str,
                drawn: list[tuple[str, str]] | None = None) -> str:
    """One seed's report: the verdict on the goals, the variants and why each ended, the metrics
    (rows) by variant (columns), where the worst error and overcut are, the estimators, the
    calibration, the world, and the figures (``drawn``: ``path_figures`` drawn already)."""
    names = [n for n in _COLOURS if n in metrics["variants"]]
    V = metrics["variants"]
    parts = ["<h2>Verdict</h2>", _goals_table(metrics["goals"]),
             "<p>The <b>compensation error</b> is the burr centre's distance from the planned path in the implant frame as "
             "the system registered it (what ronaf controls); the <b>anatomical error</b> the same against the bed where "
             "it truly belongs in the bone (it adds the registration's error). Errors count while the burr is in the bone; "
             "the tracking error is against the same cycle's setpoint (the paper's Fig. 6 measure). The overcut is how far "
             "the milled surface reaches beyond the planned bed (toward the dura); on the floor where the bed's outward "
             "normal there lies within 30 degrees of straight down, else on the walls.</p>",
             "<h2>Variants</h2>", _table(["variant", "what it is", "outcome"],
                                         [[n, _ABOUT[n],
                                           V[n]["final_state"] + ("" if V[n]["finished"] else f" ({V[n]['stop_reason']}: "
                                                                                         f"{V[n].get('stop_said', '')})")]
                                          for n in names]),
             "<h2>Metrics</h2>", _table(["metric"] + names, [[label] + [V[n].get(k) for n in names] for k, label in _ROWS]),
             "<h2>Where the worst are</h2>",
             _table(["variant", "worst error at (x, y, z) mm", "worst overcut at (x, y, z) mm"],
                    [[n, V[n]["worst_error_at_mm"], V[n]["worst_overcut_at_mm"]] for n in names])]
    e = metrics.get("estimator")
    if e:
        parts += ["<h2>The deflection estimate (the paper's measure)</h2>",
                  "<p>The same measured force through the paper's diagonal tool-frame stiffness (identified at the milling "
                  "pose) and through ronaf's identified model, against the burr's true deflection while it cuts (paper row's "
                  "stream).</p>",
                  _table(["estimate", "rms [mm]", "p95 [mm]", "max [mm]"],
                         [[k, e[k]["rms_mm"], e[k]["p95_mm"], e[k]["max_mm"]] for k in ("paper", "ronaf", "uncorrected")])]
    cal = metrics.get("calibration", {})
    parts += ["<h2>Calibration</h2>", _table(["figure", "value"], [[k, v] for k, v in cal.items()]),
              "<h2>World, seed, version</h2>",
              f"<p>seed {metrics.get('seed')}, ronaf {metrics.get('version', '')}; wall time {metrics['wall_time_s']:.1f} s "
              f"for {metrics['sim_time_s']:.1f} s of simulated milling.</p>",
              _table(["[sim]", "value"], [[k, v] for k, v in metrics.get("world", {}).items()]),
              f"<p>config: <code>{json.dumps(metrics.get('config', {}))}</code></p>"]
    ref, base = compared(runs)
    figs = list(drawn or path_figures({n: runs[n] for n in filter(None, (ref, base))}, metrics["variants"], plan, bed, r))
    figs.insert(1, side_figure(runs, plan, bed, r))
    if "budget" in metrics:
        figs.insert(0, budget_figure(metrics))
    parts += [f"<h2>{t}</h2><img src='data:image/png;base64,{b}'>" for t, b in figs]
    return _page(title, "".join(parts))


def summary_html(summary: dict, per_seed: list[dict], variants, title: str) -> str:
    """The report over seeds: the goals on the spread, each metric's median, p95 and worst, links to each seed's report."""
    s = summary["spread"]
    names = [n for n in _COLOURS if n in variants]
    rows = [[label] + [f"{s[n][k]['median']:.3f} / {s[n][k]['p95']:.3f} / {s[n][k]['worst']:.3f}" if k in s[n] else "-"
                       for n in names] for k, label in _ROWS]
    rows.append(["outcomes"] + [", ".join(sorted(set(s[n]["final_states"]))) for n in names])
    parts = [f"<p>seeds {summary['seeds']}, {summary['world']['world']} world, ronaf {summary['version']}; "
             f"wall time {summary['wall_time_s']:.0f} s in all.</p>", "<h2>Verdict over the seeds</h2>",
             _goals_table(summary["goals"], seeds=True), "<h2>Metrics: median / p95 / worst over the seeds</h2>",
             _table(["metric"] + names, rows)]
    if "estimator" in s:
        parts += ["<h2>The deflection estimate</h2>",
                  _table(["estimate", "median rms [mm]", "worst rms [mm]"],
                         [[k, v["median_rms_mm"], v["worst_rms_mm"]] for k, v in s["estimator"].items()])]
    parts += ["<h2>Each seed</h2><ul>" + "".join(f"<li><a href='seed-{m['seed']}/report.html'>seed {m['seed']}</a>: "
                                                 + ", ".join(f"{n} {m['variants'][n]['max_error_mm']:.3f} mm" for n in names)
                                                 + "</li>" for m in per_seed) + "</ul>",
              _table(["[sim]", "value"], [[k, v] for k, v in summary["world"].items()])]
    return _page(f"{title} over {len(per_seed)} seeds", "".join(parts))
