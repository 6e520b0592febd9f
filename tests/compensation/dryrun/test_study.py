"""ronaf study: a grid of settings over seeds on dask.distributed, on a LocalCluster and on a cluster
started apart (the same table), a study that picks up where it was cut, the bounds on overcut rates."""

import csv
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from ronaf.compensation.cli.main import main
from ronaf.compensation.dryrun.study import clopper_pearson_upper, done_runs, read_rows, read_study, run_one
from ronaf.models.errors import RonafValueError


def test_the_upper_bound_on_a_rate_is_clopper_pearson():
    """None of 1000 runs over a threshold bounds the rate below 3e-3 at 95 % (the rule of three: 3/n);
    the bound of k of n is the exact binomial one: P(at most k of n | the bound) = 5 %."""
    from scipy.stats import binom

    assert clopper_pearson_upper(0, 1000) == pytest.approx(1 - 0.05 ** (1 / 1000), rel=1e-9)
    assert 2.9e-3 < clopper_pearson_upper(0, 1000) < 3.0e-3
    for k, n in ((1, 20), (3, 100), (10, 50)):
        p = clopper_pearson_upper(k, n)
        assert binom.cdf(k, n, p) == pytest.approx(0.05, abs=1e-6)
    assert clopper_pearson_upper(5, 5) == 1.0


def _study(tmp_path, body: str = "", seeds: int = 2) -> Path:
    import manifold3d as m3

    from ronaf.planner.cavity import manifold_to_mesh

    mesh = manifold_to_mesh(m3.Manifold.cylinder(0.6e-3, 2.5e-3, 2.5e-3, 64).translate((0, 0, -0.6e-3)))
    mesh.apply_scale(1e3)
    mesh.export(tmp_path / "tiny.stl")
    f = tmp_path / "study.toml"
    f.write_text(f'[study]\nshape = "tiny.stl"\nvariants = ["none", "full"]\nseeds = {seeds}\nfirst_seed = 100\n'
                 'overcut_thresholds_mm = [0.05, 0.1]\n' + body)
    return f


def test_a_study_file_names_what_is_wrong(tmp_path):
    f = _study(tmp_path, "[study.grid]\nforce_scale = [1.0, 1.2]\ncorrector.lateral_gain = [0.2, 0.4]\n")
    s = read_study(f)
    assert s.grid == {"sim.force_scale": [1.0, 1.2], "corrector.lateral_gain": [0.2, 0.4]} and len(s.runs()) == 8
    assert s.shape == str((tmp_path / "tiny.stl").resolve()) and s.seeds == (100, 101)
    assert read_study(_study(tmp_path, "[study.grid]\ntouch_points = [0, 8]\n")).grid == {"registration.touch_points": [0, 8]}
    for body, what in (("[study.grid]\nforce_scal = [1.0]\n", "force_scal: not a key"),
                       ("[study.grid]\nforce_limit = [30.0]\n", "name it"),  # in [plan] and in [safety]
                       ("[study.grid]\nforce_scale = 1.2\n", "non-empty list"),
                       ("[study.grid]\ncorrector.lateral_gain = [2.0]\n", "lateral_gain must be"),  # checked before any run
                       ("[study.grid]\ntouch_points = [0, 2]\n", "touch_points = 2: 0 .landmarks only. or 3 to 32"),
                       ("[saftey]\nforce_limit = 30.0\n", "unknown tables")):
        with pytest.raises(RonafValueError, match=what):
            read_study(_study(tmp_path, body))


@pytest.mark.slow
def test_a_run_needs_no_shared_files_and_one_that_fails_is_a_row_with_its_error(tmp_path):
    """The mesh travels with the study: a run on a worker that cannot see the study's files mills it
    all the same. A mesh that is not one fails its run, which is one row with the error."""
    import dataclasses

    s = read_study(_study(tmp_path, seeds=1))
    (tmp_path / "tiny.stl").unlink()  # not on this "worker"
    rows = run_one(s, 0, {}, 100)
    assert [r["variant"] for r in rows] == ["none", "full"] and not any(r["error"] for r in rows)
    assert all(r["finished"] and float(r["anatomical_max_error_mm"]) > 0 for r in rows)
    rows = run_one(dataclasses.replace(s, mesh=b"solid broken\nendsolid\n"), 0, {}, 100)
    assert len(rows) == 1 and rows[0]["seed"] == 100 and rows[0]["variant"] == "" and rows[0]["error"]


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _rows(path: Path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_a_study_on_a_local_cluster_and_on_a_cluster_started_apart_gives_the_same_table(tmp_path):
    """2 grid points x 2 seeds x 2 variants: on a LocalCluster, and with --scheduler on a dask
    scheduler and two dask workers started as their own processes; the same runs.csv. The summary:
    each metric's median, p95 and worst per point and variant, the overcut rates with their bounds."""
    f = _study(tmp_path, "[study.grid]\nforce_scale = [1.0, 1.3]\n")
    assert main(["study", str(f), "--out", str(tmp_path / "local"), "--workers", "2"]) == 0
    local = _rows(tmp_path / "local" / "runs.csv")
    assert len(local) == 8 and not any(r["error"] for r in local), [r["error"] for r in local]
    assert {(r["point"], r["seed"], r["variant"]) for r in local} == {(p, s, v) for p in "01" for s in ("100", "101")
                                                                      for v in ("none", "full")}
    assert all(float(r["anatomical_max_error_mm"]) > 0 and r["sim.force_scale"] in ("1.0", "1.3") for r in local)
    import json

    summary = json.loads((tmp_path / "local" / "summary.json").read_text())
    full = next(s for s in summary["summary"] if s["variant"] == "full" and s["point"] == 1)
    vals = [float(r["anatomical_max_error_mm"]) for r in local if r["variant"] == "full" and r["point"] == "1"]
    m = full["metrics"]["anatomical_max_error_mm"]
    assert m["median"] == pytest.approx(np.median(vals)) and m["worst"] == max(vals) and min(vals) <= m["p95"] <= max(vals)
    over = full["overcut_beyond_mm"]["0.1"]
    assert over["runs"] == 2 and over["upper_95"] == pytest.approx(clopper_pearson_upper(over["runs_over"], 2))
    assert (tmp_path / "local" / "summary.png").stat().st_size > 10_000
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    root = Path(__file__).resolve().parents[3]
    procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--port", str(port), "--no-dashboard"],
                              cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end:  # the scheduler listens
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                time.sleep(0.2)
        procs += [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                                    "--no-dashboard"], cwd=root, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                  for _ in range(2)]
        assert main(["study", str(f), "--out", str(tmp_path / "apart"), "--scheduler", address]) == 0
    finally:
        for p in procs[::-1]:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
    assert (tmp_path / "apart" / "runs.csv").read_text() == (tmp_path / "local" / "runs.csv").read_text()


@pytest.mark.slow
def test_a_study_started_again_skips_the_runs_it_has(tmp_path, capsys):
    """A study cut short (its last row half written, a run's second variant missing) and started
    again with the same output: only the runs it does not have whole are run; the table ends whole."""
    f = _study(tmp_path, seeds=3)
    out = tmp_path / "out"
    assert main(["study", str(f), "--out", str(out), "--workers", "1"]) == 0
    whole = (out / "runs.csv").read_text()
    lines = whole.splitlines(keepends=True)
    assert len(lines) == 1 + 6
    (out / "runs.csv").write_text("".join(lines[:4]) + lines[4][:20])  # seed 102 lost, seed 101's full cut mid-line
    s = read_study(f)
    assert done_runs(read_rows(out / "runs.csv"), s) == {(0, 100)}
    capsys.readouterr()
    assert main(["study", str(f), "--out", str(out), "--workers", "1"]) == 0
    assert "(1 in" in capsys.readouterr().err  # one run kept, two run again
    assert (out / "runs.csv").read_text() == whole
