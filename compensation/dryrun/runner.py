"""A dry run over one seed or many, its stages spread over worker processes: each seed is prepared
(calibrated and planned), its variants streamed (each scored and its trace written where it ran),
and it is finished (the seed's metrics and report), each stage a function of ``dryrun.seed``. The
workers take the earliest seed's variants first, so the first results come soon; the first seed is
calibrated here while a worker plans and times the path (which needs no calibration), the variants
of the uncompensated plan stream while a worker pre-compensates the other, and each seed is
finished here while the workers go on with the next. With one job everything runs in this process. A
seed's results do not depend on how many processes ran it."""

from __future__ import annotations

import sys
import time
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass, field
from pathlib import Path

from ronaf.compensation.dryrun.pool import progress_array, start_pool, workers
from ronaf.compensation.dryrun.seed import (
    DryRunOptions,
    Prepared,
    early_figures,
    finish,
    log_to,
    place_beds,
    plan_full,
    plan_job,
    prepare_none,
    score_variant,
    stream,
    streamed,
    time_plan,
)

_INLINE_PROGRESS = None  # with one job: the progress slots of the variant running in this process
# the variants by their cycle's cost, the most first
COST_ORDER = ("full", "precomp", "paper-tip", "paper-tip-raw", "none", "paper")
_KERNELS = ("ronaf.compensation.dryrun.lockstep", "ronaf.compensation.dryrun.estimators", "ronaf.compensation.precomp.job",
            "ronaf.compensation.dryrun.navigation")  # what the stages compile


def ready() -> None:
    """A worker's first task: it exists, has imported what the stages need and loaded their
    compiled kernels."""
    import importlib

    from ronaf.models.jit import warm_up

    for m in _KERNELS:
        importlib.import_module(m)
    warm_up()


def _prepare_task(opts, cfg, world, out: Path, label: str, timed) -> tuple:
    """A seed's calibration and plan-none (``prepare_none``), and the path timed (``timed``: the one made
    already, or None)."""
    prep = prepare_none(opts, cfg, world, out, log_to(label), (lambda: timed) if timed is not None else None)
    return prep, timed if timed is not None else time_plan(plan_job(opts, cfg))


def _full_task(opts, cfg, prep: Prepared, out: Path, label: str, timed):
    """A seed's plan-full (``plan_full``) from its calibration and the path timed."""
    return plan_full(opts, cfg, prep, out, log_to(label), lambda: timed)


def _timing_task(opts, cfg) -> tuple:
    """The path planned and timed (``time_plan``), while this process calibrates."""
    return time_plan(plan_job(opts, cfg))


def _stream_task(slot: int, name: str, prep: Prepared, world, opts: DryRunOptions, out: Path, hook=None):
    """A variant; its progress (0..1) into the slot of the shared progress array (and ``hook()``
    called, where this process also shows it)."""
    def progress(frac: float) -> None:
        shared = progress_array() if _INLINE_PROGRESS is None else _INLINE_PROGRESS
        if shared is not None:
            shared[slot] = frac
        if hook is not None:
            hook()

    result = stream(name, prep, world, opts, out, progress)
    progress(1.0)
    return result


_PLACEHOLDER = Future()  # an inline variant's place among the tasks while it runs (so it is shown)


class InlineExecutor:
    """An executor that runs each task at once, in this process (``--jobs 1``)."""

    def submit(self, fn, *args) -> Future:
        f: Future = Future()
        try:
            f.set_result(fn(*args))
        except BaseException as e:  # noqa: BLE001 - handed to whoever waits for it, as a pool would
            f.set_exception(e)
        return f

    def shutdown(self, wait: bool = True) -> None:
        pass


@dataclass
class _Seed:
    world: object
    out: Path
    label: str
    prep: Prepared | None = None
    timed: tuple | None = None  # the path planned and timed (the plans' common part)
    full: str = ""  # plan-full: "" not asked for, "pending", "done"
    drawn: list | None = None  # the report's figures drawn while the last variants stream
    runs: dict = field(default_factory=dict)
    started: list = field(default_factory=list)  # the variants handed out
    metrics: dict | None = None


def run_seeds(opts: DryRunOptions, cfg: dict, worlds: list, stage: Path, bar, pool: tuple | None = None) -> list[dict]:
    """Every seed of ``worlds`` (one out directory each: ``stage`` itself for a single seed, else
    stage/seed-N), its stages as tasks over ``dryrun.pool.workers`` processes (``pool``: the workers and
    their progress array from ``dryrun.pool.start_pool``, started already; shut down here); the
    metrics of each seed in order. ``bar``: a dryrun.progress.Progress over the variants' simulated
    seconds."""
    global _INLINE_PROGRESS
    names = sorted(streamed(opts.variants), key=COST_ORDER.index)  # the longest first: the last ones fill the cores
    jobs = workers(opts.realtime, opts.jobs)
    one = len(worlds) == 1
    seeds = [_Seed(w, stage if one else stage / f"seed-{w.seed}", "" if one else f"seed {w.seed}: ") for w in worlds]
    slots = 2 * jobs
    if jobs == 1:
        executor, shared = InlineExecutor(), [0.0] * slots
        _INLINE_PROGRESS = shared
    else:
        executor, shared = pool if pool is not None else start_pool(jobs)
    try:
        if jobs > 1:
            from ronaf.models.jit import cached

            cached(_KERNELS, log_to(""))  # once here, not in every worker at the same time
        return _schedule(opts, cfg, seeds, names, executor, jobs, slots, shared, bar)
    finally:
        executor.shutdown(wait=False)
        _INLINE_PROGRESS = None


def _schedule(opts, cfg, seeds: list[_Seed], names: list[str], executor, jobs: int, slots: int, progress, bar) -> list[dict]:
    """Hand out the seeds' tasks, the earliest seed's first, at most 2 jobs at a time (so a worker
    that ends one finds the next waiting): a prepared seed's plan-full first, its variants as their
    plan is there (those of plan-none stream while plan-full is made); finish each seed as its
    variants come in."""
    pending: dict[Future, tuple] = {}
    free = list(range(slots))
    total = len(seeds) * len(names)
    bar.start(total)
    done_variants = 0
    next_prep = 0
    t_first = {}
    timed = None  # the path planned and timed: the same for every seed

    def show() -> None:
        running = [(n, progress[sl]) for _, (k, _, n, sl) in pending.items() if k == "stream"]
        bar.show(done_variants + sum(p for _, p in running), " ".join(f"{n} {100 * p:.0f}%" for n, p in running))

    inline = isinstance(executor, InlineExecutor)
    beds_due = False
    if not inline and seeds:  # the first seed is calibrated here while the first worker plans and times the path
        t_first[0] = time.perf_counter()
        timing = executor.submit(_timing_task, opts, cfg)
        for _ in range(jobs - 1):  # every worker at once, not on demand: spawning costs about a second each
            executor.submit(ready)
        s = seeds[0]
        s.prep = prepare_none(opts, cfg, s.world, s.out, log_to(s.label), lambda: timing.result(), beds=False)
        timed = s.timed = timing.result()
        _said_streaming(s, names, opts, jobs)
        next_prep = 1
        beds_due = True  # placed here once its first streams are handed out

    def submit_next() -> bool:
        nonlocal next_prep
        for i, s in enumerate(seeds):  # a prepared seed's plan-full, then its next variant, the earliest seed first
            if s.prep is None:
                continue
            if not s.full:
                s.full = "pending"
                pending[executor.submit(_full_task, opts, cfg, s.prep, s.out, s.label, s.timed)] = ("full", i, None, None)
                return True
            ready = [n for n in names if n not in s.started and s.prep.configs[n][0] in s.prep.plans]
            if ready and free:
                name, slot = ready[0], free.pop(0)
                s.started.append(name)
                progress[slot] = 0.0
                key = ("stream", i, name, slot)
                if inline:  # it runs as it is submitted: shown from within
                    pending[_PLACEHOLDER] = key
                    f = executor.submit(_stream_task, slot, name, s.prep, s.world, opts, s.out, show)
                    del pending[_PLACEHOLDER]
                else:
                    f = executor.submit(_stream_task, slot, name, s.prep, s.world, opts, s.out)
                pending[f] = key
                return True
        if next_prep < len(seeds):
            s = seeds[next_prep]
            t_first[next_prep] = time.perf_counter()
            task = executor.submit(_prepare_task, opts, cfg, s.world, s.out, s.label, timed)
            pending[task] = ("prepare", next_prep, None, None)
            next_prep += 1
            return True
        return False

    while True:
        while len(pending) < 2 * jobs and submit_next():
            pass
        if beds_due:  # while the workers stream: what scoring the first run and drawing the report need
            place_beds(seeds[0].prep, seeds[0].world)
            _import_pyplot()
            beds_due = False
        if not pending:
            break
        done, _ = wait(list(pending), timeout=0.5, return_when=FIRST_COMPLETED)
        for f in done:
            kind, i, name, slot = pending.pop(f)
            s = seeds[i]
            result = f.result()  # an error ends the dry run (the caller removes what it wrote)
            if kind == "prepare":
                s.prep, s.timed = result
                timed = timed or s.timed
                _said_streaming(s, names, opts, jobs)
            elif kind == "full":
                s.prep.plans["full"], s.full = result, "done"
            elif kind == "stream":
                free.append(slot)
                done_variants += 1
                show()
                s.runs[name] = (result, score_variant(result, s.prep, s.world))  # scored here, while the workers go on
                if s.drawn is None and s.full == "done":
                    s.drawn = early_figures(s.prep, s.runs, opts.variants)
            if s.prep is not None and len(s.runs) == len(names) and s.full == "done":
                # finished here: the runs are here already (the workers go on meanwhile)
                s.metrics = finish(opts, cfg, s.world, s.out, s.prep, s.runs, time.perf_counter() - t_first[i], s.drawn)
                s.runs, s.prep, s.timed, s.drawn = {}, None, None, None  # written: let them go
                print(f"{s.label or 'dry run: '}done in {s.metrics['wall_time_s']:.0f} s", file=sys.stderr, flush=True)
        show()
    bar.close()
    return [s.metrics for s in seeds]
def _import_pyplot() -> None:
    """matplotlib's pyplot on its file backend, imported (a second) before the report needs it."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401


def _said_streaming(s: _Seed, names: list[str], opts: DryRunOptions, jobs: int) -> None:
    how = (f"over zenoh at wall-clock pace on {opts.listen}, cell {opts.cell!r}, wire {getattr(opts.wire, 'name', 'ronaf')}"
           if opts.realtime else f"in lockstep over {jobs} worker{'s' if jobs > 1 else ''}")
    print(f"{s.label}streaming {len(names)} variant{'s' if len(names) > 1 else ''} {how} ...", file=sys.stderr, flush=True)


def check_variants(text: str) -> tuple[str, ...]:
    """The --variants list, checked (``dryrun.seed.check_variants``)."""
    from ronaf.compensation.dryrun.seed import check_variants as check

    return check(text)


__all__ = ["DryRunOptions", "run_seeds", "check_variants", "ready"]
