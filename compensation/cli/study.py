"""``ronaf study``: the dry run over many seeds and a grid of settings on dask.distributed; a table of every run, its summary
with bounded overcut rates, and the distributions' picture."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ronaf.models.errors import RonafValueError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.description = (
        "An accuracy study: the dry run (calibrate, plan, stream, score; docs/SIMULATOR.md) over many seeds and a grid "
        "of settings, each run a task on dask.distributed: a LocalCluster of this machine by default, or an existing "
        "cluster (--scheduler). STUDY.toml: [study] shape (a mesh, relative to the file, or \"dummy\"), units, variants, "
        "seeds, first_seed, overcut_thresholds_mm; [study.grid] lists of values for keys of [sim], [corrector], [plan], "
        "[safety] or [breakthrough] (named table.key where a key is in two); the other tables as for ronaf dry-run. "
        "Writes DIR/runs.csv (one row per run and variant: the grid's values, seed, variant, every metric, error; "
        "appended as runs end, so a study started again skips what it has), DIR/summary.json (per grid point and variant "
        "each metric's median, p95 and worst, and the rate of runs whose anatomical overcut is beyond each threshold "
        "with its one-sided 95 %% Clopper-Pearson upper bound) and DIR/summary.png. A failed run is a row with its error.")
    p.add_argument("study", type=Path, help="the study's TOML file")
    p.add_argument("--out", type=Path, required=True, metavar="DIR", help="where the table and the summary go")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="an existing dask scheduler (e.g. tcp://HOST:8786, started with `dask scheduler`, its workers "
                        "with `dask worker tcp://HOST:8786 --nthreads 1` on hosts where ronaf of the same version is "
                        "installed); default: a LocalCluster of this machine")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="the LocalCluster's worker processes (default: one per core)")


def _client(args):
    """A dask client: on the given scheduler, or on a LocalCluster of this machine (single-threaded
    worker processes: a run is CPU-bound and holds the GIL)."""
    import os

    from dask.distributed import Client, LocalCluster

    if args.scheduler:
        try:
            return Client(args.scheduler, timeout="20s"), None
        except OSError as e:
            raise RonafValueError(f"--scheduler {args.scheduler}: no dask scheduler there ({e})") from None
    n = args.workers or os.cpu_count() or 1
    if n < 1:
        raise RonafValueError(f"--workers must be >= 1, got {n}")
    cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, dashboard_address=None)
    return Client(cluster), cluster


def _check_workers(client, wait_s: float = 120.0) -> int:
    """The workers run ronaf of this version and sources (waiting up to ``wait_s`` for a first one to
    join); how many there are."""
    from ronaf.compensation.dryrun.study import worker_version

    mine = worker_version()
    try:
        client.wait_for_workers(1, timeout=wait_s)
    except TimeoutError:
        raise RonafValueError(f"no dask worker joined the cluster within {wait_s:.0f} s "
                              "(start some: dask worker ADDRESS --nthreads 1)") from None
    theirs = client.run(worker_version)
    bad = {w: v for w, v in theirs.items() if tuple(v) != mine}
    if bad:
        w, v = next(iter(bad.items()))
        raise RonafValueError(f"worker {w} runs ronaf {v[0]} (sources {v[1]}), this client {mine[0]} (sources {mine[1]}): "
                              "install the same ronaf on every worker")
    return len(theirs)


def run(args: argparse.Namespace) -> int:
    from dask.distributed import as_completed

    from ronaf.compensation.cli.configfile import read_config
    from ronaf.compensation.dryrun.study import (
        RowWriter,
        columns,
        done_runs,
        finish,
        overcut_sentences,
        read_rows,
        read_study,
        run_one,
    )

    if Path(args.study).is_file():
        read_config(args.study)  # every table whole (unknown tables and keys, types, ranges) before any run
    study = read_study(args.study)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise RonafValueError(f"--out {out}: exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    have = done_runs(read_rows(out / "runs.csv"), study)
    todo = [r for r in study.runs() if (r[0], r[2]) not in have]
    n_all = len(study.runs())
    print(f"study {args.study}: {len(study.points())} grid points x {len(study.seeds)} seeds = {n_all} runs "
          f"({n_all - len(todo)} in {out / 'runs.csv'} already), variants {', '.join(study.variants)}", file=sys.stderr)
    if todo:
        if args.scheduler is None:
            from ronaf.models.jit import cached

            cached(("ronaf.compensation.dryrun.lockstep", "ronaf.compensation.dryrun.estimators",
                    "ronaf.compensation.precomp.job",
                    "ronaf.compensation.dryrun.navigation"), lambda s: print(s, file=sys.stderr, flush=True))
        client, cluster = _client(args)
        writer = RowWriter(out / "runs.csv", columns(study), have)
        try:
            if args.scheduler:
                print(f"waiting for the workers of {args.scheduler} ...", file=sys.stderr, flush=True)
            n = _check_workers(client)
            print(f"on {n} workers ({'scheduler ' + args.scheduler if args.scheduler else 'a LocalCluster of this machine'})",
                  file=sys.stderr, flush=True)
            futures = [client.submit(run_one, study, i, point, seed, pure=False, key=f"ronaf-run-{i}-{seed}")
                       for i, point, seed in todo]
            _collect(as_completed(futures), len(futures), writer)
        finally:
            writer.close()
            client.close()
            if cluster is not None:
                cluster.close()
    summary = finish(study, out)
    for line in overcut_sentences(summary):
        print(line)
    errors = sum(s["errors"] for s in summary["summary"]) // max(len(study.variants), 1)
    print(f"wrote {out / 'runs.csv'}, {out / 'summary.json'}, {out / 'summary.png'}" + (f" ({errors} runs failed: see their "
                                                                                         "error column)" if errors else ""))
    return 0


def _collect(done, n: int, writer) -> None:
    """Each run's rows into the table as it ends; a live bar on a terminal, a line every tenth else."""
    from tqdm import tqdm

    tty = sys.stderr.isatty()
    bar = tqdm(total=n, unit="run", desc="study", file=sys.stderr) if tty else None
    k, failed = 0, 0
    for f in done:
        try:
            rows = f.result()
        except Exception as e:  # noqa: BLE001 - a worker lost (killed, out of memory): the run is a row with the error
            name = str(f.key)
            _, _, i, seed = name.split("-")
            rows = [{"point": int(i), "seed": int(seed), "variant": "", "error": f"{type(e).__name__}: {e}"}]
        failed += any(r.get("error") for r in rows)
        writer.add(rows)
        k += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix_str(f"{failed} failed" if failed else "")
        elif k == n or k % max(1, n // 10) == 0:
            print(f"study: {k}/{n} runs" + (f", {failed} failed" if failed else ""), file=sys.stderr, flush=True)
    if bar is not None:
        bar.close()
