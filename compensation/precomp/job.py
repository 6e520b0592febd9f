"""A plan from an implant shape to a plan directory, as a library call: ``PlanJob`` holds every
option (``ronaf plan``'s flags, in their units, which the names end with: ``clearance_mm`` is
``--clearance`` in mm),
``make_plan_dir`` plans, times, pre-compensates and writes the directory (``plandir``).

The command line (``ronaf plan``), the plan queryable of the streamer and the dry run all build a
``PlanJob`` from their options (``PlanJob.from_options``) and call ``make_plan_dir``.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ronaf.compensation.calibration.files import COMPENSATIONS, compliance_model, read_placement, read_stiffness
from ronaf.compensation.precomp.plandir import write_plan
from ronaf.compensation.precomp.precompensate import lead_force, nominal_X_WI, precompensate
from ronaf.models.errors import RonafValueError, checked_value, is_scalar
from ronaf.models.robot import Robot
from ronaf.models.units import MM
from ronaf.planner import Plan, PlanParams, make_plan
from ronaf.planner.cavity import load_shape, soundbridge_dummy
from ronaf.planner.feeds import FeedParams
from ronaf.planner.plan import PathParams, plan_path
from ronaf.planner.timing import TimingParams

_UNITS = {"_mm": "mm", "_mm_s": "mm/s", "_ms": "ms"}  # the suffixes of PlanJob's options not in SI


@dataclass(frozen=True)
class PlanJob:
    """Every option of a plan, in the units of ``ronaf plan``'s flags, named with their unit where it is
    not SI (``_mm``, ``_mm_s``, ``_ms``; the flags themselves drop the suffix).
    ``shape``: a mesh file in the implant frame I, or "dummy"; ``units``: the mesh file's ("mm",
    "m", None: mm, refusing implausible sizes). ``compensation``: the deflection model of the
    commands (``COMPENSATIONS``), ``stiffness``: an identified stiffness file, ``placement``: X_WI
    (a file; None: the nominal milling pose)."""

    shape: str | Path = "dummy"
    units: str | None = None
    clearance_mm: float = 0.1
    tool_radius_mm: float = 2.25
    stepover_mm: float | None = None
    scallop_mm: float = 0.05
    layer_depth_mm: float = 1.0
    entry: str = "plunge"
    ramp_slope: float = 0.3
    force_limit: float = 30.0
    plunge_force_limit: float = 15.0
    v_max_mm_s: float = 5.0
    material: str = "bone"
    turn_rate: float = 4.0
    force_smoothing_ms: float = 20.0
    dt: float = 0.004
    lead_fade: float = 0.75
    compensation: str = "joint"
    stiffness: Path | None = None
    placement: Path | None = None
    extra_meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.compensation not in COMPENSATIONS:
            raise RonafValueError(f"compensation must be one of {COMPENSATIONS}, got {self.compensation!r}")
        if not 0.0 <= self.lead_fade <= 10.0:
            raise RonafValueError(f"lead_fade must be 0 (off) to 10 (times the expected deflection), got {self.lead_fade!r}")

    @classmethod
    def from_options(cls, options: dict, where: str = "plan options") -> "PlanJob":
        """A job from a mapping of option names (``_`` or ``-``) to values; an unknown name is
        refused, naming ``where`` it came from."""
        types = {f.name: f.type for f in fields(cls)}
        names = set(types) - {"extra_meta"}
        kw = {}
        for k, v in dict(options).items():
            name = str(k).replace("-", "_")
            if name not in names:
                hint = next((f"; the option is {name + suffix!r}, in {unit}" for suffix, unit in _UNITS.items()
                             if name + suffix in names), "")  # the flag's name given for the option's
                raise RonafValueError(f"{where}: unknown option {k!r}{hint} (known: {', '.join(sorted(names))})")
            if is_scalar(types[name]):
                v = checked_value(where.strip("[]"), k, v, types[name])
            elif name in ("stiffness", "placement", "shape") and v is not None and not isinstance(v, (str, Path)):
                raise RonafValueError(f"{where} {k} = {v!r}: a file name expected")
            kw[name] = Path(v) if name in ("stiffness", "placement") and v is not None else v
        return cls(**kw)

    def with_(self, **changes) -> "PlanJob":
        return replace(self, **changes)

    def mesh(self):
        """(mesh in m in I, a description of where it came from)."""
        if str(self.shape) == "dummy":
            return soundbridge_dummy(), "built-in Soundbridge-like dummy"
        return load_shape(self.shape, self.units), str(self.shape)

    def params(self) -> PlanParams:
        """The planner's parameters, SI."""
        path = PathParams(tool_radius=self.tool_radius_mm * MM, clearance=self.clearance_mm * MM,
                          stepover=None if self.stepover_mm is None else self.stepover_mm * MM, scallop=self.scallop_mm * MM,
                          layer_depth=self.layer_depth_mm * MM, entry=self.entry, ramp_slope=self.ramp_slope)
        feeds = FeedParams(force_limit=self.force_limit, plunge_force_limit=self.plunge_force_limit, v_max=self.v_max_mm_s * MM,
                           material=self.material)
        timing = TimingParams(dt=self.dt, turn_rate=self.turn_rate, force_smoothing=self.force_smoothing_ms / 1e3)
        return PlanParams(path, feeds, timing)


def path_points(job: PlanJob) -> np.ndarray:
    """The burr centres (N, 3; m, frame I) of the path ``make_plan_dir`` would plan: its geometry
    alone, without timing, pre-compensation or files (it does not depend on where the implant is)."""
    mesh, _ = job.mesh()
    path, _ = plan_path(mesh, job.params().path)
    return path.points


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def make_plan_dir(job: PlanJob, out: str | Path, picture: bool = True, log: Callable[[str], None] = _stderr,
                  progress: Callable[[int, int], None] | None = None) -> Path:
    """Plan, time and pre-compensate ``job`` and write its plan directory to ``out`` (every file
    atomically); ``log`` gets one line per stage, ``progress(k, n)`` the pre-compensation's rows."""
    return make_plan_dirs([(job, out, picture)], log, progress)[0]


# what may differ between the plans of one make_plan_dirs call: how the path is compensated and
# where the implant is, not the path itself
_PER_PLAN = ("compensation", "stiffness", "placement", "lead_fade", "extra_meta")


def make_plan_dirs(jobs: list[tuple[PlanJob, str | Path, bool]], log: Callable[[str], None] = _stderr,
                   progress: Callable[[int, int], None] | None = None, csv_files: bool = True,
                   log_path: bool = True) -> list[Path]:
    """``make_plan_dir`` for several (job, out, picture) that plan the same path (they differ only in
    their compensation, stiffness file and placement): the path is planned and timed once, each
    job pre-compensated and written on its own. ``csv_files`` False: plan.npz and plan.json only
    (what the streamer loads); ``log_path`` False: the path's and the
    timing's lines are not said (again)."""
    first = jobs[0][0]
    for job, _, _ in jobs[1:]:
        if first.with_(**{k: getattr(job, k) for k in _PER_PLAN}) != job:
            raise RonafValueError("make_plan_dirs: the jobs must plan the same path (they differ beyond "
                                  f"{', '.join(_PER_PLAN)})")
    t0 = time.perf_counter()
    robot = Robot()
    plan, source = timed_plan(first)
    if log_path:
        _log_plan(plan, log)
    tp = plan.params.timing
    written = []
    for job, out, picture in jobs:
        model = compliance_model(job.compensation, robot, read_stiffness(job.stiffness) if job.stiffness else None)
        X_WI = read_placement(job.placement) if job.placement else nominal_X_WI(robot)
        placed = plan
        if model is not None and job.lead_fade > 0:  # the lead fades out ahead of where the predicted force falls
            C_I = X_WI[:3, :3].T @ model.compliance_W(robot, robot.nominal_q) @ X_WI[:3, :3]
            F_lead = lead_force(plan.trajectory.s, plan.trajectory.force, job.lead_fade * C_I, tp.force_smoothing / tp.dt)
            placed = replace(plan, trajectory=replace(plan.trajectory, force=F_lead))
        comp = precompensate(robot, X_WI, placed.trajectory.position, placed.trajectory.force, model, dt=tp.dt,
                             progress=progress)
        dmag = np.linalg.norm(comp.deflection_W, axis=1)
        log(f"compensate {job.compensation}: max expected deflection {dmag.max() * 1e3:.3f} mm, "
            f"joint speed peak {np.abs(np.diff(comp.q, axis=0)).max() / tp.dt:.3f} rad/s")
        d = write_plan(out, placed, comp, X_WI, robot, model,
                       meta={"shape": source, "compensation_model": job.compensation, "lead_fade": job.lead_fade,
                             "stiffness_file": str(job.stiffness) if job.stiffness else None} | job.extra_meta,
                       picture=picture, log=log, csv_files=csv_files)
        files = (["plan.csv", "joints.csv"] if csv_files else []) + ["plan.npz", "plan.json"] + (["path.png"] if picture else [])
        log(f"wrote     {d}/{', '.join(files)} ({time.perf_counter() - t0:.1f} s)")
        written.append(d)
    return written


_TIMED: dict = {}  # the last few paths planned and timed in this process (a study plans the same path for every seed)


def _timed_key(job: PlanJob) -> tuple:
    shape = str(job.shape)
    stamp = None if shape == "dummy" else (Path(shape).stat().st_mtime_ns, Path(shape).stat().st_size) \
        if Path(shape).is_file() else None
    return (shape, stamp, job.units, job.params())


def remember_timed(job: PlanJob, plan: Plan, source: str) -> None:
    """Keep ``plan`` as the path of ``job`` planned and timed (made by ``timed_plan`` in another process)."""
    key = _timed_key(job)
    if key not in _TIMED and len(_TIMED) >= 4:
        _TIMED.pop(next(iter(_TIMED)))
    _TIMED[key] = (plan, source)


def timed_plan(job: PlanJob) -> tuple[Plan, str]:
    """(the path of ``job`` planned and timed, where its shape came from): a path is planned once
    per process for a shape (a mesh file as it is now) and a set of path, feed and timing options."""
    key = _timed_key(job)
    if key not in _TIMED:
        mesh, source = job.mesh()
        remember_timed(job, make_plan(mesh, job.params()), source)
    return _TIMED[key]


def _log_plan(plan: Plan, log: Callable[[str], None]) -> None:
    rep, path, traj = plan.report, plan.path, plan.trajectory
    log(f"path      {rep.layers} layers, {rep.levels} levels, {len(path)} vertices, "
        f"{path.length() * 1e3:.0f} mm ({rep.compute_s:.2f} s)")
    fmag = np.linalg.norm(traj.force, axis=1)
    log(f"timing    {len(traj.t)} setpoints at {plan.params.timing.dt * 1e3:g} ms, milling time {traj.duration:.1f} s, "
        f"max predicted |F| {fmag.max():.1f} N ({traj.compute_s:.2f} s)")


def progress_lines(label: str):
    """A progress callback for long loops: a line on stderr every 10 % (a live counter on a tty)."""
    tty = sys.stderr.isatty()
    state = {"last": -1}

    def report(k: int, n: int) -> None:
        pct = int(100 * (k + 1) / max(n, 1))
        if tty and pct != state["last"]:
            print(f"\r{label} {pct:3d} %", end="" if pct < 100 else "\n", file=sys.stderr, flush=True)
        elif not tty and pct // 10 != state["last"] // 10:
            print(f"{label} {pct:3d} %", file=sys.stderr, flush=True)
        state["last"] = pct

    return report
