"""The dry run's worker processes: spawned (no inherited threads or zenoh sessions), ending with the
process that started them, and started before that process's own heavy imports, so that theirs
(the planner, the simulated cell, the corrector) run at the same time instead of after."""

from __future__ import annotations

import importlib
import os
import threading
import time

PRELOAD = ("ronaf.compensation.dryrun.runner",)  # what every stage of a dry run imports
_PROGRESS = None  # in a worker: the run's shared progress array (one slot per running variant, 0..1)


def workers(realtime: bool, jobs: int | None) -> int:
    """The worker processes a dry run uses (1: none, everything in its own process): ``jobs``, else
    one per core; wall-clock (``realtime``) variants run one at a time in the process itself."""
    return 1 if realtime else max(1, jobs or os.cpu_count() or 1)


def progress_array():
    """In a worker: the run's shared progress array (None elsewhere)."""
    return _PROGRESS


def _worker_init(parent_pid: int, progress=None, preload: tuple[str, ...] = ()) -> None:
    """In each worker process: exit when the dry run that started it is gone (killed, or crashed),
    instead of milling on for minutes with nobody to read the result; keep the progress array;
    import ``preload``."""
    global _PROGRESS
    _PROGRESS = progress

    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="ronaf-parent-watch").start()
    for m in preload:
        importlib.import_module(m)


def make_pool(workers: int, progress=None, preload: tuple[str, ...] = ()):
    """``workers`` spawned worker processes that end with this one (a ProcessPoolExecutor)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                               initargs=(os.getpid(), progress, preload))


def _started() -> int:
    return os.getpid()


def start_pool(workers: int) -> tuple:
    """(the pool, its shared progress array of 2 x workers slots): every worker spawned now and
    importing what the stages need while this process goes on."""
    import multiprocessing as mp

    shared = mp.get_context("spawn").Array("d", 2 * workers, lock=False)
    pool = make_pool(workers, shared, PRELOAD)
    for _ in range(workers):  # a pool spawns a worker per task waiting: one each, now
        pool.submit(_started)
    return pool, shared
