"""An accuracy study: the dry run over many seeds and a grid of settings, on dask.distributed.

``STUDY.toml`` has a ``[study]`` table (the shape, its units, the variants, how many seeds from which,
the overcut thresholds whose rates to bound) and a ``[study.grid]`` of lists of values for keys of
``[sim]``, ``[corrector]``, ``[plan]``, ``[safety]`` or ``[breakthrough]`` (a key is looked up in
those tables, or named ``table.key``); the other tables are a dry run's config. Every grid point and
seed is one run (``run_one``: prepare, stream each variant, score; one task), on a LocalCluster of
this machine or on an existing cluster. Each run's rows (one per variant: the grid's values, the
seed, the variant, every metric under its metrics.json name, an error) are appended to runs.csv as
they come; a study started again with the same output skips the runs it has. At the end the table
is written sorted, and summary.json, summary.png give per grid point and variant each metric's
median, 95th percentile and worst, and for each overcut threshold the rate of runs beyond it with
its one-sided 95 % Clopper-Pearson upper bound.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import os
import tempfile
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ronaf.models.errors import FileFormatError, RonafValueError

GRID_TABLES = ("sim", "corrector", "plan", "safety", "breakthrough", "registration")
OVERCUT = "anatomical_max_overcut_mm"  # the metric the thresholds judge: how far past the planned bed, where it truly is
KEY = ("point", "seed", "variant")  # a row's identity


@dataclass(frozen=True)
class Study:
    """A study's plan: the shape (a mesh path, or 'dummy') and its units, the variants, the seeds,
    the overcut thresholds (mm), the grid (``table.key`` -> values) and the base config (the other
    tables)."""

    shape: str
    units: str | None
    variants: tuple[str, ...]
    seeds: tuple[int, ...]
    thresholds_mm: tuple[float, ...]
    grid: dict
    config: dict
    mesh: bytes | None = None  # the shape file's content: sent with each task, workers need no shared files

    def points(self) -> list[dict]:
        """Every combination of the grid's values, as ``table.key`` -> value (one empty point
        without a grid)."""
        keys = list(self.grid)
        return [dict(zip(keys, vals)) for vals in itertools.product(*(self.grid[k] for k in keys))]

    def runs(self) -> list[tuple[int, dict, int]]:
        """(point index, point, seed) of every run."""
        return [(i, p, s) for i, p in enumerate(self.points()) for s in self.seeds]


def _known_keys() -> dict[str, set[str]]:
    """The keys each grid table takes."""
    from ronaf.compensation.dryrun.calibrate import TouchOptions
    from ronaf.compensation.online.breakthrough import BreakthroughConfig
    from ronaf.compensation.online.safety import SafetyLimits
    from ronaf.compensation.online.settings import CorrectorConfig
    from ronaf.compensation.online.tables import BREAKTHROUGH_MM_KEYS, MM_KEYS
    from ronaf.compensation.precomp.job import PlanJob
    from ronaf.compensation.sim.simworld import WorldParams

    corrector = {f.name for f in fields(CorrectorConfig)} - {"limits", "X_MT", "X_DI", "model", "breakthrough"}
    return {"sim": {f.name for f in fields(WorldParams)} - {"seed", "world"} | {"world"},
            "corrector": corrector,
            "plan": {f.name for f in fields(PlanJob)} - {"shape", "units", "compensation", "stiffness",
                                                         "placement", "extra_meta"},
            "safety": ({f.name for f in fields(SafetyLimits)} - set(MM_KEYS.values())) | set(MM_KEYS),
            "breakthrough": ({f.name for f in fields(BreakthroughConfig)} - set(BREAKTHROUGH_MM_KEYS.values()))
            | set(BREAKTHROUGH_MM_KEYS),
            "registration": {f.name for f in fields(TouchOptions)}}


def _grid(table: dict) -> dict:
    """[study.grid] as ``table.key`` -> list of values, each key placed in the one table that knows it."""
    known = _known_keys()
    flat = {}
    for k, v in table.items():
        if isinstance(v, dict) and k in GRID_TABLES:
            flat |= {f"{k}.{kk}": vv for kk, vv in v.items()}
        else:
            flat[k] = v
    out = {}
    for k, values in flat.items():
        if "." in k:
            t, key = k.split(".", 1)
            if t not in GRID_TABLES or key not in known[t]:
                raise RonafValueError(f"[study.grid] {k}: not a key of [{t}]" if t in GRID_TABLES else
                                      f"[study.grid] {k}: the table must be one of {', '.join(GRID_TABLES)}")
        else:
            where = [t for t in GRID_TABLES if k in known[t]]
            if not where:
                raise RonafValueError(f"[study.grid] {k}: not a key of {', '.join(f'[{t}]' for t in GRID_TABLES)}")
            if len(where) > 1:
                raise RonafValueError(f"[study.grid] {k}: a key of {' and '.join(f'[{t}]' for t in where)}; "
                                      f"name it {where[0]}.{k} or {where[1]}.{k}")
            t, key = where[0], k
        if not isinstance(values, list) or not values:
            raise RonafValueError(f"[study.grid] {k}: a non-empty list of values expected, got {values!r}")
        out[f"{t}.{key}"] = values
    return out


def read_study(path: str | Path) -> Study:
    """The study a STUDY.toml describes, checked (a bad key or value is named); a mesh path is taken
    relative to the file's directory."""
    import tomllib

    from ronaf.compensation.dryrun.seed import check_variants

    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise FileFormatError(f"study file not found: {path}") from None
    except tomllib.TOMLDecodeError as e:
        raise FileFormatError(f"{path}: not valid TOML: {e}") from None
    st = dict(doc.pop("study", {}))
    grid = _grid(st.pop("grid", {}))
    allowed = {"shape", "units", "variants", "seeds", "first_seed", "overcut_thresholds_mm"}
    if set(st) - allowed:
        raise RonafValueError(f"[study]: unknown keys {sorted(set(st) - allowed)} (known: {sorted(allowed)})")
    shape = str(st.get("shape", "dummy"))
    if shape != "dummy" and not Path(shape).is_absolute():
        shape = str((path.parent / shape).resolve())
    units = st.get("units")
    if units not in (None, "mm", "m"):
        raise RonafValueError(f"[study] units must be mm or m, got {units!r}")
    variants = check_variants(",".join(st.get("variants", ["none", "full"])))
    n, first = st.get("seeds", 10), st.get("first_seed", 0)
    if not (isinstance(n, int) and n >= 1 and isinstance(first, int) and first >= 0):
        raise RonafValueError(f"[study] seeds must be an integer >= 1 and first_seed >= 0, got {n!r}, {first!r}")
    th = st.get("overcut_thresholds_mm", [0.05, 0.1])
    if not (isinstance(th, list) and all(isinstance(x, (int, float)) and x >= 0 for x in th)):
        raise RonafValueError(f"[study] overcut_thresholds_mm must be a list of numbers >= 0, got {th!r}")
    unknown = set(doc) - set(GRID_TABLES) - {"zenoh", "wire", "ros2"}
    if unknown:
        raise RonafValueError(f"{path}: unknown tables {sorted(unknown)} (a study takes [study], [study.grid] and "
                              f"{', '.join(f'[{t}]' for t in GRID_TABLES)})")
    mesh = None
    if shape != "dummy":
        try:
            mesh = Path(shape).read_bytes()
        except OSError as e:
            raise FileFormatError(f"[study] shape {shape}: cannot read it ({e.strerror})") from None
    study = Study(shape, units, variants, tuple(range(first, first + n)), tuple(float(x) for x in th), grid, doc, mesh)
    for point in study.points():  # every point's settings checked before anything runs
        _settings(study, point, study.seeds[0])
    return study


def _settings(study: Study, point: dict, seed: int):
    """(config, world) of one run: the base config with the point's values in their tables."""
    from ronaf.compensation.dryrun.calibrate import TouchOptions
    from ronaf.compensation.online.tables import corrector_config
    from ronaf.compensation.precomp.job import PlanJob
    from ronaf.compensation.sim.simworld import world_params

    cfg = {k: dict(v) if isinstance(v, dict) else v for k, v in study.config.items()}
    for k, v in point.items():
        t, key = k.split(".", 1)
        cfg.setdefault(t, {})[key] = v
    world = world_params(dict(cfg.get("sim", {})) | {"seed": seed})
    corrector_config(cfg, None)  # the stream's tables refused here, by name, not in a worker
    PlanJob.from_options(dict(cfg.get("plan", {})), "[plan]").params()  # ranges too
    TouchOptions.from_table(cfg.get("registration"))
    return cfg, world


def run_one(study: Study, index: int, point: dict, seed: int) -> list[dict]:
    """One run (a grid point and a seed): prepare, stream and score every variant, in this process,
    the files in a temporary directory. One row per variant; a run that fails is one row with its
    error (never a lost study)."""
    from ronaf.compensation.dryrun.seed import DryRunOptions, prepare, score_variant, stream_only, streamed

    base = {"point": index, "seed": seed} | {k: v for k, v in point.items()}
    try:
        cfg, world = _settings(study, point, seed)
        with tempfile.TemporaryDirectory(prefix="ronaf-study-") as tmp:
            shape = study.shape
            if study.mesh is not None:  # this worker's own copy of the mesh the study was started with
                shape = str(Path(tmp) / ("shape" + Path(study.shape).suffix))
                Path(shape).write_bytes(study.mesh)
            opts = DryRunOptions(shape, study.units, study.variants, jobs=1)
            prep = prepare(opts, cfg, world, Path(tmp), log=lambda line: None)
            rows = {}
            for name in streamed(study.variants):
                run = stream_only(name, prep, world)
                rows[name] = score_variant(run, prep, world)
        return [base | {"variant": n, "error": ""} | _flat(rows[n]) for n in study.variants]
    except Exception as e:  # noqa: BLE001 - a failed run is a row of the table, not the study's end
        return [base | {"variant": "", "error": f"{type(e).__name__}: {e}"}]


def _flat(m: dict) -> dict:
    """A variant's metrics as table cells: numbers and words as they are, a point (mm) as x;y;z."""
    out = {}
    for k, v in m.items():
        if isinstance(v, (list, tuple)):
            v = ";".join(f"{x:.4f}" for x in v)
        elif isinstance(v, bool):
            v = int(v)
        out[k] = "" if v is None else v
    return out


def columns(study: Study) -> list[str]:
    """runs.csv's columns: the key, the grid's keys, every metric of a variant, the error."""
    from ronaf.compensation.dryrun.seed import VARIANT_METRICS

    return ["point", "seed", "variant", *study.grid, *VARIANT_METRICS, "error"]


def read_rows(path: Path) -> list[dict]:
    """The rows of a runs.csv, leaving out a last line a crash cut short."""
    if not path.exists():
        return []
    text = path.read_text()
    lines = text.splitlines(keepends=True)
    if lines and not lines[-1].endswith("\n"):
        lines = lines[:-1]
    rows = list(csv.DictReader(io.StringIO("".join(lines))))
    return rows


def done_runs(rows: list[dict], study: Study) -> set[tuple[int, int]]:
    """(point, seed) of the runs a table has whole: every variant, or an error."""
    seen: dict[tuple[int, int], set] = {}
    for r in rows:
        k = (int(r["point"]), int(r["seed"]))
        seen.setdefault(k, set()).add(r["variant"] if not r["error"] else "error")
    return {k for k, v in seen.items() if "error" in v or set(study.variants) <= v}


def clopper_pearson_upper(k: int, n: int, confidence: float = 0.95) -> float:
    """The one-sided upper bound on a rate of which k of n trials were observed (exact binomial)."""
    from scipy.stats import beta

    if n <= 0:
        return 1.0
    return 1.0 if k >= n else float(beta.ppf(confidence, k + 1, n - k))


def summarise(study: Study, rows: list[dict]) -> dict:
    """Per grid point and variant: each metric's median, 95th percentile and worst over the runs, the
    runs and errors counted, and per threshold the rate of runs whose anatomical overcut is beyond it
    with its one-sided 95 % upper bound."""
    from ronaf.compensation.dryrun.goals import LOWER_IS_WORSE

    out = []
    for i, point in enumerate(study.points()):
        mine = [r for r in rows if int(r["point"]) == i]
        errors = sum(1 for r in mine if r["error"])
        for name in study.variants:
            vr = [r for r in mine if r["variant"] == name and not r["error"]]
            metrics = {}
            for key in vr[0] if vr else []:
                try:
                    vals = np.array([float(r[key]) for r in vr if r[key] != ""])
                except ValueError:
                    continue
                if key in KEY or key in study.grid or not len(vals):
                    continue
                worst = vals.min() if key in LOWER_IS_WORSE else vals.max()
                metrics[key] = {"median": float(np.median(vals)), "p95": float(np.percentile(vals, 95)), "worst": float(worst)}
            over = {}
            if vr:
                o = np.array([float(r[OVERCUT]) for r in vr])
                for th in study.thresholds_mm:
                    k = int(np.sum(o > th))
                    over[f"{th:g}"] = {"runs_over": k, "runs": len(o), "rate": k / len(o),
                                       "upper_95": clopper_pearson_upper(k, len(o))}
            out.append({"point": i, "grid": point, "variant": name, "runs": len(vr), "errors": errors, "metrics": metrics,
                        "overcut_beyond_mm": over})
    return {"shape": study.shape, "seeds": [study.seeds[0], study.seeds[-1]], "variants": list(study.variants),
            "grid": study.grid, "thresholds_mm": list(study.thresholds_mm), "overcut_metric": OVERCUT, "summary": out}


def overcut_sentences(summary: dict) -> list[str]:
    """One line per grid point, variant and threshold: "P(anatomical overcut > 0.1 mm) < 3e-3 at 95 %, 0 of 1000 runs"."""
    lines = []
    for s in summary["summary"]:
        where = ", ".join(f"{k} = {v}" for k, v in s["grid"].items())
        for th, o in s["overcut_beyond_mm"].items():
            lines.append(f"{s['variant']}{' (' + where + ')' if where else ''}: P(anatomical overcut > {th} mm) < "
                         f"{o['upper_95']:.2g} at 95 %, {o['runs_over']} of {o['runs']} runs")
    return lines


def plot(summary: dict, rows: list[dict], path: Path) -> None:
    """summary.png: per key metric the distribution over the runs of each variant (and grid point)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ronaf.models.io import atomic_write_bytes

    keys = ["anatomical_max_error_mm", "anatomical_rms_error_mm", OVERCUT, "max_error_mm", "max_overcut_mm", "max_force_n"]
    groups = [(s["point"], s["variant"], s["grid"]) for s in summary["summary"]]
    fig, axes = plt.subplots(2, 3, figsize=(15, 7.5))
    for ax, key in zip(axes.ravel(), keys):
        data, labels = [], []
        for point, name, grid in groups:
            vals = [float(r[key]) for r in rows if r["variant"] == name and int(r["point"]) == point and not r["error"]
                    and r.get(key, "") != ""]
            data.append(vals or [np.nan])
            labels.append(name + ("".join(f"\n{k.split('.')[-1]}={v}" for k, v in grid.items())))
        ax.boxplot(data, whis=(0, 100))
        ax.set_xticks(range(1, len(labels) + 1), labels, fontsize=7)
        ax.set_title(key.replace("_", " "), fontsize=9)
    fig.suptitle(f"{summary['shape']}: distributions over seeds {summary['seeds'][0]}-{summary['seeds'][1]} "
                 "(boxes: quartiles; whiskers: the extremes)")
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())


def finish(study: Study, out: Path) -> dict:
    """The table sorted (by point, seed and variant order), summary.json and summary.png."""
    from ronaf.models.io import atomic_write_text

    cols = columns(study)
    order = {n: i for i, n in enumerate(study.variants)}
    rows = sorted(read_rows(out / "runs.csv"), key=lambda r: (int(r["point"]), int(r["seed"]), order.get(r["variant"], -1)))
    buf = io.StringIO()
    w = csv.DictWriter(buf, cols, extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(out / "runs.csv", buf.getvalue())
    summary = summarise(study, rows)
    atomic_write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    plot(summary, rows, out / "summary.png")
    return summary


class RowWriter:
    """runs.csv, appended to a row at a time and flushed: what is on disk is whole rows (a crash cuts
    at most the line being written, which ``read_rows`` leaves out). An existing table keeps the rows
    of the runs in ``keep`` (those it has whole); the rest are run again."""

    def __init__(self, path: Path, cols: list[str], keep: set[tuple[int, int]]) -> None:
        rows = [r for r in read_rows(path) if (int(r["point"]), int(r["seed"])) in keep]
        fresh = not path.exists() or not path.read_text().strip()
        if not fresh and path.read_text().splitlines()[0].split(",") != cols:
            raise RonafValueError(f"{path}: its columns are not this study's (another study's output? give another --out)")
        if not fresh:  # drop a cut last line and a run's rows without the rest before appending
            buf = io.StringIO()
            w = csv.DictWriter(buf, cols, extrasaction="ignore", lineterminator="\n")
            w.writeheader()
            w.writerows(rows)
            from ronaf.models.io import atomic_write_text

            atomic_write_text(path, buf.getvalue())
        self.f = open(path, "a", newline="")  # noqa: SIM115 - kept open for the study
        self.w = csv.DictWriter(self.f, cols, extrasaction="ignore", lineterminator="\n")
        if fresh:
            self.w.writeheader()
        self.f.flush()

    def add(self, rows: list[dict]) -> None:
        self.w.writerows(rows)
        self.f.flush()
        os.fsync(self.f.fileno())

    def close(self) -> None:
        self.f.close()


def worker_version() -> tuple[str, str]:
    """(ronaf's version, the kernels' source hash) where this runs: what a worker has installed."""
    from ronaf import __version__
    from ronaf.models.jit import source_hash

    return __version__, source_hash()
