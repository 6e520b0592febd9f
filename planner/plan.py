"""From an implant shape to a mill path and its files: parameters, report, plan directory, picture."""

from __future__ import annotations

import csv
import io
import itertools
import math
import re
import time
import warnings
from dataclasses import asdict, dataclass, field

import numpy as np
import trimesh

from ronaf.models.errors import GeometryError
from ronaf.planner.cavity import Cavity
from ronaf.planner.feeds import FeedParams
from ronaf.planner.layers import build_path, level_regions, plan_levels, scallop_stepover
from ronaf.planner.path import KINDS, Path
from ronaf.planner.timing import TimingParams
from ronaf.planner.trajectory import Trajectory, time_path


@dataclass(frozen=True)
class PathParams:
    """Path-planning parameters (SI). ``stepover`` None: from the scallop-height target."""

    tool_radius: float = 2.25e-3
    clearance: float = 0.1e-3
    stepover: float | None = None
    scallop: float = 0.05e-3
    layer_depth: float = 1.0e-3
    wall_step: float | None = None
    safe_height: float = 2.0e-3  # ball bottom above the bone surface for air moves
    # how a level is entered: "plunge" straight down, or "ramp" down along the level's first ring
    # at ramp_slope (depth per length; 0.3 is about 17 degrees) where it can (planner/layers.py)
    entry: str = "plunge"
    ramp_slope: float = 0.3

    def __post_init__(self) -> None:
        checks = [
            ("tool_radius", 0.1e-3, 10e-3),
            ("clearance", 0.0, 2e-3),
            ("scallop", 1e-6, 1e-3),
            ("layer_depth", 0.05e-3, 10e-3),
            ("safe_height", 0.0, 50e-3),
        ]
        for name, lo, hi in checks:
            v = getattr(self, name)
            if not (math.isfinite(v) and lo <= v <= hi):
                raise GeometryError(f"{name} must be within {lo * 1e3:g}..{hi * 1e3:g} mm, got {v * 1e3:g} mm")
        if self.entry not in ("plunge", "ramp"):
            raise GeometryError(f"entry must be plunge or ramp, got {self.entry!r}")
        if not (math.isfinite(self.ramp_slope) and 0.05 <= self.ramp_slope <= 1.0):
            raise GeometryError(f"ramp_slope must be within 0.05..1 (depth per length), got {self.ramp_slope:g}")
        if self.clearance >= self.tool_radius:
            raise GeometryError("clearance must be smaller than the tool radius")
        so = self.stepover
        if so is not None and not (math.isfinite(so) and 0.01e-3 <= so <= 2 * self.tool_radius):
            raise GeometryError(f"stepover must be within 0.01 mm .. the tool diameter, got {so * 1e3:g} mm")

    @property
    def effective_stepover(self) -> float:
        return self.stepover if self.stepover is not None else scallop_stepover(self.tool_radius, self.scallop)

    @property
    def effective_wall_step(self) -> float:
        """Height step (m) of wall-finishing contours: the flat-floor stepover tilted by 45 degrees,
        so walls steeper than 45 degrees keep cusps under the scallop target."""
        if self.wall_step is not None:
            return self.wall_step
        return min(self.layer_depth, self.effective_stepover * math.sin(math.pi / 4))


@dataclass(frozen=True)
class PathReport:
    levels: int
    layers: int
    points: int
    length_m: dict
    unreachable_area_mm2: float
    warnings: list
    compute_s: float
    stepover_m: float
    depth_m: float


def plan_path(shape: trimesh.Trimesh, params: PathParams = PathParams()) -> tuple[Path, PathReport]:
    """Plan the layered concentric path of T in I for an implant shape given in metres in I."""
    t0 = time.perf_counter()
    cavity = Cavity(shape, params.tool_radius, params.clearance)
    levels = plan_levels(cavity, params.layer_depth, params.effective_wall_step)
    regions = level_regions(cavity, levels)
    warn: list[str] = []
    if not regions:
        raise GeometryError(
            f"the burr (radius {params.tool_radius * 1e3:g} mm) fits nowhere in the cavity: every feature "
            f"is narrower than the burr"
        )
    zr = [(lr.level.z_c, lr.region) for lr in regions]
    r_eff = cavity.ball_radius
    unreachable = max(cavity.unreachable_area(lr.level.z_c - r_eff + 1e-7, zr) for lr in regions if lr.level.area)
    sec_area = max(float(cavity.section(min(z, -1e-7)).area()) for z, _ in zr) or 1.0
    if unreachable > max(0.02 * sec_area, 0.25e-6):
        msg = (f"features narrower than the burr: up to {unreachable * 1e6:.2f} mm^2 of a section cannot be reached "
               f"by a {2 * params.tool_radius * 1e3:g} mm burr")
        warn.append(msg)
        warnings.warn(msg, stacklevel=2)
    z_safe = params.safe_height + params.tool_radius
    path = build_path(regions, params.effective_stepover, z_safe,
                      ramp_slope=params.ramp_slope if params.entry == "ramp" else None)
    lengths = {k: path.length((i,)) for i, k in enumerate(KINDS)}
    rep = PathReport(
        levels=len(regions), layers=path.n_layers, points=len(path), length_m=lengths,
        unreachable_area_mm2=unreachable * 1e6, warnings=warn, compute_s=time.perf_counter() - t0,
        stepover_m=params.effective_stepover, depth_m=-cavity.z_min,
    )
    return path, rep


def plan_csv(rows: dict[str, np.ndarray], fmt: dict[str, str] | None = None) -> str:
    """CSV text from named columns (all the same length); kind columns are written as names. ``fmt``:
    a format spec per column (e.g. ".9g"; the others as str())."""
    names = list(rows)
    n = len(next(iter(rows.values())))
    fmt = fmt or {}
    cols, specs = [], []
    for k in names:
        col = rows[k]
        col = col.tolist() if isinstance(col, np.ndarray) else list(col)  # Python scalars format 3x faster
        if len(col) != n:
            raise ValueError(f"plan_csv: column {k} has {len(col)} rows, {n} expected")
        f = fmt.get(k)
        if f and not _PRINTF.fullmatch(f):
            col, f = [format(x, f) for x in col], None
        cols.append(col)
        specs.append("%" + f if f else "%s")
    head = io.StringIO()
    csv.writer(head, lineterminator="\n").writerow(names)
    plain = all(not isinstance(x, str) or not _QUOTED.search(x) for c, sp in zip(cols, specs) if sp == "%s" for x in c)
    if not plain:  # a text field the CSV dialect must quote
        buf = io.StringIO()
        text_cols = [[x if sp == "%s" else sp % x for x in c] for c, sp in zip(cols, specs)]
        csv.writer(buf, lineterminator="\n").writerows(zip(*text_cols))
        return head.getvalue() + buf.getvalue()
    # every row through one printf-style format: the formatting loop runs in C
    return head.getvalue() + ((",".join(specs) + "\n") * n) % tuple(itertools.chain.from_iterable(zip(*cols)))


_PRINTF = re.compile(r"\.\d+[efgEFG]")  # format specs that mean the same in printf style
_QUOTED = re.compile(r'[,"\r\n]')


def path_picture(path: Path, title: str = "") -> bytes:
    """PNG: top view of every layer and a side view (X/Z) per layer (the paper's Figs. 3 and 7)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nl = path.n_layers
    fig = plt.figure(figsize=(12, 3.2 + 1.6 * nl))
    gs = fig.add_gridspec(nl, 2, width_ratios=[1.2, 1.6])
    ax_top = fig.add_subplot(gs[:, 0])
    cmap = plt.get_cmap("viridis", max(nl, 2))
    p_mm = path.points * 1e3
    for L in range(nl):
        sel = (path.layer == L)
        idx = np.where(sel)[0]
        if len(idx) == 0:
            continue
        seg = p_mm[idx[0] - 1 if idx[0] > 0 else 0: idx[-1] + 1]
        ax_top.plot(seg[:, 0], seg[:, 1], lw=0.6, color=cmap(L), label=f"layer {L}")
        ax = fig.add_subplot(gs[L, 1])
        ax.plot(seg[:, 0], seg[:, 2], lw=0.5, color=cmap(L))
        ax.set_ylabel(f"L{L} z [mm]")
        ax.axhline(0, color="k", lw=0.5, ls=":")
        ax.set_ylim(p_mm[:, 2].min() - 0.5, min(p_mm[:, 2].max(), 1.0) + 0.5)
        if L == nl - 1:
            ax.set_xlabel("x [mm] (side view, burr centre)")
    ax_top.set_aspect("equal")
    ax_top.set_xlabel("x [mm]")
    ax_top.set_ylabel("y [mm]")
    ax_top.set_title("top view (burr centre, frame I)")
    ax_top.legend(fontsize=7, loc="upper right")
    fig.suptitle(title)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    return buf.getvalue()


def params_dict(params: PathParams) -> dict:
    d = asdict(params)
    d["effective_stepover"] = params.effective_stepover
    d["effective_wall_step"] = params.effective_wall_step
    return d


@dataclass(frozen=True)
class PlanParams:
    """Everything the planner takes (SI): the path's geometry, the force-limited feeds, the timing."""

    path: PathParams = field(default_factory=PathParams)
    feeds: FeedParams = field(default_factory=FeedParams)
    timing: TimingParams = field(default_factory=TimingParams)


@dataclass(frozen=True)
class Plan:
    """A planned and timed mill path: the path (vertices of T in I), its report, the trajectory at
    the controller period, and the parameters it was made with."""

    path: Path
    report: PathReport
    trajectory: Trajectory
    params: PlanParams


def make_plan(shape: trimesh.Trimesh, params: PlanParams = PlanParams()) -> Plan:
    """Plan the layered concentric path for an implant shape (a mesh in m in the implant frame I)
    and time it under the force-based feed limits and the Cartesian limits."""
    path, rep = plan_path(shape, params.path)
    traj = time_path(path, params.path.tool_radius, params.feeds, params.timing)
    return Plan(path, rep, traj, params)
