"""The dry run's self-contained HTML report: the table, the paper's Figs. 6 and 7, the error map, a section of the milled surface."""

from __future__ import annotations

import base64
import io

import numpy as np
from scipy.spatial import cKDTree

from ronaf.compensation.dryrun.world import VARIANTS
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.models.milling import HeightMap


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


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def report_html(runs: dict, metrics: dict, plan: StreamPlan, planned: HeightMap, r: float, title: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = []
    full, none = runs["full"], runs["none"]
    # Fig. 6: per axis planned (expected) position, force, corrected (actual) position over time
    fig, ax = plt.subplots(3, 2, figsize=(12, 8), sharex=True)
    for i, a in enumerate("xyz"):
        ax[i, 0].plot(none.t, none.actual_I[:, i] * 1e3, lw=0.6, label="none (uncorrected)", color="tab:red")
        ax[i, 0].plot(full.t, full.actual_I[:, i] * 1e3, lw=0.6, label="full (corrected)", color="tab:green")
        ax[i, 0].plot(full.t, full.planned_I[:, i] * 1e3, lw=0.6, ls="--", label="planned (expected)", color="k")
        ax[i, 0].set_ylabel(f"{a} [mm]")
        ax[i, 1].plot(full.t, full.F_true_I[:, i], lw=0.6, color="tab:blue")
        ax[i, 1].set_ylabel(f"F{a} [N]")
    ax[0, 0].legend(fontsize=7, loc="upper right")  # "best" would search 400k points for a place
    ax[2, 0].set_xlabel("t [s]")
    ax[2, 1].set_xlabel("t [s]")
    fig.suptitle("Fig. 6: burr centre per axis (implant frame) and the force on the tool")
    fig.tight_layout()
    figs.append(("Position and force over time (paper's Fig. 6)", _png(fig)))
    # Fig. 7: side view X/Z, planned against effective
    fig, ax = plt.subplots(figsize=(12, 4))
    for name, c in (("none", "tab:red"), ("paper", "tab:orange"), ("precomp", "tab:purple"), ("full", "tab:green")):
        run = runs[name]
        sel = run.actual_I[:, 2] - r < 0.5e-3
        ax.plot(run.actual_I[sel, 0] * 1e3, run.actual_I[sel, 2] * 1e3, ".", ms=0.5, color=c, label=name)
    sel = plan.p_I[:, 2] - r < 0.5e-3
    ax.plot(plan.p_I[sel, 0] * 1e3, plan.p_I[sel, 2] * 1e3, ".", ms=0.5, color="k", label="planned")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("z of the burr centre [mm]")
    ax.legend(markerscale=10, fontsize=8, loc="upper right")
    fig.suptitle("Fig. 7: side view, planned against effective path")
    fig.tight_layout()
    figs.append(("Side view X/Z (paper's Fig. 7)", _png(fig)))
    # error map (top view coloured by error) for none and full: the worst distance in each 0.1 mm cell
    tree = cKDTree(plan.p_I)
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    lo, hi = plan.p_I[:, :2].min(0) - r, plan.p_I[:, :2].max(0) + r
    for a, name in zip(ax, ("none", "full")):
        run = runs[name]
        p = run.actual_I[run.actual_I[:, 2] - r < 0]
        G, extent = error_grid(p, tree.query(p)[0] * 1e3, lo, hi)
        im = a.imshow(G.T, origin="lower", extent=extent, cmap="viridis", vmin=0, interpolation="nearest",
                      vmax=max(0.05, metrics["variants"]["none"]["p95_error_mm"]))
        a.set_title(f"{name}: worst distance to the planned path [mm]")
        a.set_xlabel("x [mm]")
        plt.colorbar(im, ax=a)
    fig.tight_layout()
    figs.append(("Error map on the bed (top view)", _png(fig)))
    # milled surface against the planned bed: a section through the middle
    fig, ax = plt.subplots(figsize=(12, 3.5))
    milled, milled_none = full.milled, none.milled
    x, y = planned.coords()
    j = int(np.argmin(np.abs(y - np.median(plan.p_I[:, 1]))))
    ax.plot(x * 1e3, planned.h[:, j] * 1e3, "k", lw=1, label="planned bed")
    ax.plot(x * 1e3, milled_none.h[:, j] * 1e3, color="tab:red", lw=0.8, label="milled, none")
    ax.plot(x * 1e3, milled.h[:, j] * 1e3, color="tab:green", lw=0.8, label="milled, full")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("bone surface z [mm]")
    ax.legend(fontsize=8)
    fig.suptitle(f"Milled surface against the planned bed (section at y = {y[j] * 1e3:.1f} mm)")
    fig.tight_layout()
    figs.append(("Milled surface against the planned bed", _png(fig)))
    cols = ["max_error_mm", "rms_error_mm", "p95_error_mm", "max_tracking_error_mm", "max_overcut_mm", "max_force_n", "milling_time_s", "deadline_misses", "sim_unsettled_pct", "final_state"]
    rows = "".join("<tr><td>" + n + "</td>" + "".join(f"<td>{metrics['variants'][n][c]:.3f}</td>" if isinstance(metrics['variants'][n][c], float)
                                                     else f"<td>{metrics['variants'][n][c]}</td>" for c in cols) + "</tr>" for n in VARIANTS)
    head = "".join(f"<th>{c}</th>" for c in cols)
    imgs = "".join(f"<h2>{t}</h2><img src='data:image/png;base64,{b}' style='max-width:100%'>" for t, b in figs)
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>ronaf dry run</title>
<style>body{{font-family:sans-serif;max-width:1250px;margin:auto}}table{{border-collapse:collapse}}td,th{{border:1px solid #999;padding:4px 8px;text-align:right}}</style>
</head><body><h1>ronaf dry run: {title}</h1>
<p>Errors are distances of the actual burr centre from the planned path while the burr is in the bone (a lag along the
path only shifts timing); overcut is how much deeper than the planned bed the burr cut (toward the dura). Variants:
<b>none</b> no compensation; <b>paper</b> diagonal stiffness, correction from the measured force only; <b>precomp</b>
ronaf's pre-compensation alone; <b>full</b> pre-compensation plus online correction from F/T and tracker.</p>
<table><tr><th>variant</th>{head}</tr>{rows}</table>
<p>wall time {metrics['wall_time_s']:.1f} s for {metrics['sim_time_s']:.1f} s of simulated milling (all variants).</p>
{imgs}</body></html>"""
