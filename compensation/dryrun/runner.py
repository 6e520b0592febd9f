"""A dry run over one seed or many, its stages spread over worker processes: each seed is prepared
(calibrated and planned), its variants streamed (each scored and its trace written where it ran),
and it is finished (the seed's metrics and report), each stage a function of ``dryrun.seed``. The
workers take the earliest seed's variants first, so the first results come soon; the first seed is
prepared here while the workers start, and each seed is finished here while the workers go on with
the next. With one job everything runs in this process. A seed's results do not depend on how many
processes ran it."""

from __future__ import annotations

import os
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, wait
from dataclasses import dataclass, field
from pathlib import Path

from ronaf.compensation.dryrun.seed import DryRunOptions, Prepared, finish, log_to, prepare, stream, streamed

COST_ORDER = ("full", "precomp", "none", "paper", "paper-tip")  # the variants by their cycle's cost, the most first
_PROGRESS = None  # in a worker: the run's shared progress array (one slot per running variant, 0..1)


def _worker_init(parent_pid: int, progress=None) -> None:
    """In each worker process: exit when the dry run that started it is gone (killed, or crashed),
    instead of milling on for minutes with nobody to read the result; keep the progress array."""
    global _PROGRESS
    _PROGRESS = progress

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="ronaf-parent-watch").start()


def make_pool(workers: int, progress=None):
    """Spawned worker processes (no inherited threads or zenoh sessions) that end with this one."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                               initargs=(os.getpid(), progress))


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


def _prepare_task(opts, cfg, world, out: Path, label: str) -> Prepared:
    return prepare(opts, cfg, world, out, log_to(label))


def _stream_task(slot: int, name: str, prep: Prepared, world, opts: DryRunOptions, out: Path, hook=None):
    """A variant; its progress (0..1) into the slot of the shared progress array (and ``hook()``
    called, where this process also shows it)."""
    def progress(frac: float) -> None:
        if _PROGRESS is not None:
            _PROGRESS[slot] = frac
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
    runs: dict = field(default_factory=dict)
    started: int = 0  # variants handed out
    metrics: dict | None = None


def run_seeds(opts: DryRunOptions, cfg: dict, worlds: list, stage: Path, bar) -> list[dict]:
    """Every seed of ``worlds`` (one out directory each: ``stage`` itself for a single seed, else
    stage/seed-N), its stages as tasks over ``opts.jobs`` workers; the metrics of each seed in
    order. ``bar``: a dryrun.progress.Progress over the variants' simulated seconds."""
    import multiprocessing as mp

    names = sorted(streamed(opts.variants), key=COST_ORDER.index)  # the longest first: the last ones fill the cores
    jobs = 1 if opts.realtime else max(1, opts.jobs or os.cpu_count() or 1)  # wall-clock variants: one at a time, here
    one = len(worlds) == 1
    seeds = [_Seed(w, stage if one else stage / f"seed-{w.seed}", "" if one else f"seed {w.seed}: ") for w in worlds]
    slots = 2 * jobs
    shared = mp.get_context("spawn").Array("d", slots, lock=False) if jobs > 1 else None
    executor = InlineExecutor() if jobs == 1 else make_pool(jobs, shared)
    global _PROGRESS
    if jobs == 1:
        _PROGRESS = [0.0] * slots
    try:
        if jobs > 1:
            from ronaf.models.jit import cached

            cached(_KERNELS, log_to(""))  # once here, not in every worker at the same time
            for _ in range(jobs):  # every worker at once, not on demand: spawning costs about a second each
                executor.submit(ready)
        return _schedule(opts, cfg, seeds, names, executor, jobs, slots, shared if jobs > 1 else _PROGRESS, bar)
    finally:
        executor.shutdown(wait=False)
        if jobs == 1:
            _PROGRESS = None


def _schedule(opts, cfg, seeds: list[_Seed], names: list[str], executor, jobs: int, slots: int, progress, bar) -> list[dict]:
    """Hand out the seeds' tasks, the earliest seed's first, at most 2 jobs at a time (so a worker
    that ends one finds the next waiting); finish each seed as its variants come in."""
    pending: dict[Future, tuple] = {}
    free = list(range(slots))
    total = len(seeds) * len(names)
    bar.start(total)
    done_variants = 0
    next_prep = 0
    t_first = {}

    def show() -> None:
        running = [(n, progress[sl]) for _, (k, _, n, sl) in pending.items() if k == "stream"]
        bar.show(done_variants + sum(p for _, p in running), " ".join(f"{n} {100 * p:.0f}%" for n, p in running))

    inline = isinstance(executor, InlineExecutor)
    if not inline and seeds:  # the first seed is prepared here while the workers start
        t_first[0] = time.perf_counter()
        seeds[0].prep = prepare(opts, cfg, seeds[0].world, seeds[0].out, log_to(seeds[0].label))
        _said_streaming(seeds[0], names, opts, jobs)
        next_prep = 1

    def submit_next() -> bool:
        nonlocal next_prep
        for i, s in enumerate(seeds):  # a prepared seed's next variant, the earliest seed first
            if s.prep is not None and s.started < len(names) and free:
                slot, name = free.pop(0), names[s.started]
                s.started += 1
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
            pending[executor.submit(_prepare_task, opts, cfg, s.world, s.out, s.label)] = ("prepare", next_prep, None, None)
            next_prep += 1
            return True
        return False

    while True:
        while len(pending) < 2 * jobs and submit_next():
            pass
        if not pending:
            break
        done, _ = wait(list(pending), timeout=0.5, return_when=FIRST_COMPLETED)
        for f in done:
            kind, i, name, slot = pending.pop(f)
            s = seeds[i]
            result = f.result()  # an error ends the dry run (the caller removes what it wrote)
            if kind == "prepare":
                s.prep = result
                _said_streaming(s, names, opts, jobs)
            elif kind == "stream":
                s.runs[name] = result
                free.append(slot)
                done_variants += 1
                if len(s.runs) == len(names):  # finished here: the runs are here already (the workers go on meanwhile)
                    s.metrics = finish(opts, cfg, s.world, s.out, s.prep, s.runs, time.perf_counter() - t_first[i])
                    s.runs, s.prep = {}, None  # written: let them go
                    print(f"{s.label or 'dry run: '}done in {s.metrics['wall_time_s']:.0f} s", file=sys.stderr, flush=True)
        show()
    bar.close()
    return [s.metrics for s in seeds]


def _said_streaming(s: _Seed, names: list[str], opts: DryRunOptions, jobs: int) -> None:
    how = (f"over zenoh at wall-clock pace on {opts.listen}, cell {opts.cell!r}, wire {getattr(opts.wire, 'name', 'ronaf')}"
           if opts.realtime else f"in lockstep over {jobs} worker{'s' if jobs > 1 else ''}")
    print(f"{s.label}streaming {len(names)} variant{'s' if len(names) > 1 else ''} {how} ...", file=sys.stderr, flush=True)


def check_variants(text: str) -> tuple[str, ...]:
    """The --variants list, checked (``dryrun.seed.check_variants``)."""
    from ronaf.compensation.dryrun.seed import check_variants as check

    return check(text)


__all__ = ["DryRunOptions", "run_seeds", "check_variants", "make_pool", "ready"]
