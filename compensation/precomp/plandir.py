"""Plan directories: what ``ronaf plan`` writes and the streamer reads.

A plan directory holds ``plan.csv`` (one row per setpoint: t, planned burr centre x,y,z in I [m],
the pre-compensated command x_cmd.. [m], the predicted force fx.. [N, I] (in a pre-compensated plan
the force its lead is made for, ``precompensate.lead_force``), path speed v [m/s], kind,
layer), ``joints.csv`` (t, q1..q6 [rad]), ``plan.json`` (every parameter, units, limits, the
compensation model and X_WI), ``plan.npz`` (the same columns as binary arrays, read in a fraction
of a second) and optionally ``path.png``. ``write_plan`` writes one (each file atomically, plan.json
last, with the SHA-256 of plan.npz and of the CSV files it was made with); ``StreamPlan.from_dir``
reads one back: the arrays where they are intact and the CSV files are the ones they were made with,
else the CSV files (a user may edit them), refusing a broken directory with a FileFormatError that
names the file and the field.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Callable

import numpy as np

from ronaf.models.errors import FileFormatError
from ronaf.models.io import atomic_write_bytes, atomic_write_text, npz_arrays

if TYPE_CHECKING:  # the writer's types; a reader (the streamer, ronaf stream) imports neither planner nor kernels
    from ronaf.compensation.precomp.precompensate import Compensated
    from ronaf.models.robot import Robot
    from ronaf.models.stiffness import ComplianceModel
    from ronaf.planner import Plan

PLAN_FILES = ("plan.csv", "joints.csv", "plan.json")
ARRAYS = "plan.npz"
_FMT = {k: ".9g" for k in ("x", "y", "z", "x_cmd", "y_cmd", "z_cmd", "v")} | {k: ".5g" for k in ("fx", "fy", "fz")} | {"t": ".3f"}


def write_plan(out: str | Path, plan: "Plan", comp: "Compensated", X_WI: np.ndarray, robot: "Robot",
               model: "ComplianceModel | None", meta: dict | None = None, picture: bool = True,
               log: Callable[[str], None] | None = None, csv_files: bool = True) -> Path:
    """Write the plan directory of a timed plan and its pre-compensation to ``out`` (m, s, N; X_WI
    the implant frame in the robot base frame). ``meta``: further plan.json entries ("shape",
    "compensation_model", "stiffness_file", ...). ``csv_files`` False: plan.npz and plan.json only
    (what the streamer loads). Returns the directory."""
    from ronaf import __version__
    from ronaf.models.stiffness import model_to_params
    from ronaf.planner.path import KINDS
    from ronaf.planner.plan import params_dict, path_picture
    from ronaf.planner.trajectory import cartesian_figures, command_jerk_bound

    traj, tp, fp, pp, rep = plan.trajectory, plan.params.timing, plan.params.feeds, plan.params.path, plan.report
    p_cmd_I = (comp.p_cmd_W - X_WI[:3, 3]) @ X_WI[:3, :3]
    rows = {
        "t": traj.t, "x": traj.position[:, 0], "y": traj.position[:, 1], "z": traj.position[:, 2],
        "x_cmd": p_cmd_I[:, 0], "y_cmd": p_cmd_I[:, 1], "z_cmd": p_cmd_I[:, 2],
        "fx": traj.force[:, 0], "fy": traj.force[:, 1], "fz": traj.force[:, 2], "v": traj.v,
        "kind": np.array([KINDS[k] for k in traj.kind]), "layer": traj.layer,
    }
    fmag = np.linalg.norm(traj.force, axis=1)
    dmag = np.linalg.norm(comp.deflection_W, axis=1)
    fig_path = cartesian_figures(traj.t, traj.position)
    fig_cmd = cartesian_figures(traj.t, p_cmd_I)
    with np.errstate(divide="ignore", invalid="ignore"):
        c_max = float(np.nan_to_num(dmag / fmag).max())  # m/N: the largest expected deflection per newton
    j_cmd_bound = command_jerk_bound(tp.j_max, c_max, fp.force_limit, tp.force_smoothing)
    if log is not None:
        log(f"cartesian burr centre max |v| {fig_path['v_max'] * 1e3:.2f} mm/s, |a| {fig_path['a_max']:.4f} m/s^2, "
            f"|j| {fig_path['j_max']:.3f} m/s^3 (limits {fp.v_max * 1e3:g} mm/s in the cut, {tp.a_max:g}, {tp.j_max:g}); "
            f"command |v| {fig_cmd['v_max'] * 1e3:.2f} mm/s, |a| {fig_cmd['a_max']:.3f} m/s^2, |j| "
            f"{fig_cmd['j_max']:.2f} m/s^3 "
            f"(bound {j_cmd_bound:.0f})")
    extra = dict(meta or {})
    joints = {"t": traj.t} | {f"q{i + 1}": comp.q[:, i] for i in range(comp.q.shape[1])}
    doc = {
        "ronaf_version": __version__,
        "shape": extra.pop("shape", "unknown"),
        "frame": "I (implant): origin on the bone surface, z out of the bone",
        "units": {"length": "m", "time": "s", "force": "N", "speed": "m/s"},
        "columns": {"t": "s", "x,y,z": "planned burr centre T in I [m]", "fx,fy,fz": "predicted force on the tool in I [N]",
                    "v": "path speed [m/s]", "kind": "/".join(KINDS), "layer": "0-based, 0 = top"},
        "tool": {"type": "spherical burr", "radius": pp.tool_radius},
        "path": params_dict(pp) | {"layers": rep.layers, "levels": rep.levels, "length_m": rep.length_m,
                                   "unreachable_area_mm2": rep.unreachable_area_mm2, "warnings": rep.warnings},
        "dt": tp.dt,
        "force_limit": fp.force_limit,
        "plunge_force_limit": fp.plunge_force_limit,
        "material": fp.material,
        "limits": {"v_max": fp.v_max, "a_max": tp.a_max, "j_max": tp.j_max, "v_min": fp.v_min,
                   "v_plunge_max": fp.v_plunge_max, "v_air": fp.v_air, "corner_deg": tp.corner_deg,
                   "turn_rate": tp.turn_rate, "force_smoothing": tp.force_smoothing},
        "compensation": {"model": extra.pop("compensation_model", None if model is None else model.name),
                         "stiffness_file": extra.pop("stiffness_file", None),
                         "lead_fade": extra.pop("lead_fade", None),
                         "parameters": model_to_params(model), "max_expected_deflection_m": float(dmag.max())},
        "X_WI": X_WI,
        "robot": {"urdf": robot.urdf.name, "tool": asdict(robot.tool), "q_start": comp.q[0]},
        "milling_time_s": traj.duration,
        "cartesian": {"path": fig_path, "command": fig_cmd | {"j_bound": j_cmd_bound, "compliance_max_m_per_n": c_max},
                      "note": "finite differences at dt of the planned burr centre (x, y, z) and of the command (x_cmd, ...)"},
        "max_predicted_force_n": float(fmag.max()),
    } | extra
    pic = path_picture(plan.path, f"{doc['shape']}: {_count(rep.layers, 'layer')} ({_count(rep.levels, 'level')})") \
        if picture else None
    return _write_dir(out, rows, joints, doc, pic, csv_files)


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _write_dir(out: str | Path, rows: dict[str, np.ndarray], joints: dict[str, np.ndarray], meta: dict,
               picture: bytes | None, csv_files: bool) -> Path:
    """plan.npz, the CSV files, path.png and plan.json into ``out``, each file atomically (plan.json
    last, with the other files' SHA-256: a directory with a plan.json is complete)."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise FileFormatError(f"the plan directory {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    kinds = np.unique(rows["kind"])  # the kinds as small codes into their names (a byte per row, not 32)
    arrays = {f"plan_{k}": v for k, v in rows.items() if k != "kind"}
    arrays |= {"plan_kind": np.searchsorted(kinds, rows["kind"]).astype(np.int8), "kind_names": kinds.astype("U16")}
    np.savez(buf, **arrays, **{f"joints_{k}": v for k, v in joints.items()})
    data = buf.getvalue()
    atomic_write_bytes(out / ARRAYS, data)
    meta = dict(meta) | {"arrays": {"file": ARRAYS, "sha256": _sha256(data), "stat": _stat(out / ARRAYS), "csv_sha256": {}}}
    if csv_files:
        meta["arrays"]["csv_sha256"], meta["arrays"]["csv_stat"] = _write_csv(out, rows, joints)
    if picture is not None:
        atomic_write_bytes(out / "path.png", picture)
    atomic_write_text(out / "plan.json", json.dumps(meta, indent=2, default=_json_default) + "\n")
    return out


def _write_csv(out: Path, rows: dict[str, np.ndarray], joints: dict[str, np.ndarray]) -> tuple[dict, dict]:
    """plan.csv and joints.csv (atomically); by name their SHA-256 and (size, mtime in ns) as written."""
    from ronaf.planner.plan import plan_csv

    texts = {"plan.csv": plan_csv(rows, _FMT),
             "joints.csv": plan_csv(joints, {"t": ".3f"} | {k: ".12g" for k in joints if k != "t"})}
    for name, text in texts.items():
        atomic_write_text(out / name, text)
    return {name: _sha256(text.encode()) for name, text in texts.items()}, {name: _stat(out / name) for name in texts}


def _stat(f: Path) -> list[int]:
    st = f.stat()
    return [st.st_size, st.st_mtime_ns]


def _count(n: int, what: str) -> str:
    return f"{n} {what}{'' if n == 1 else 's'}"


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o)}")


@dataclass(frozen=True)
class StreamPlan:
    """A plan as the streamer uses it (arrays per setpoint row; SI, frames in the names)."""

    t: np.ndarray
    p_I: np.ndarray
    p_cmd_I: np.ndarray
    F_I: np.ndarray
    q: np.ndarray
    X_WI: np.ndarray
    model: "ComplianceModel | None"
    dt: float
    material: str = "bone"
    tool_radius: float = 2.25e-3
    force_limit: float = 30.0  # N, what the plan's feeds were limited to
    shape: str = "unknown"  # the implant shape it was planned for ("dummy" or the mesh file's path)

    @property
    def n(self) -> int:
        return len(self.t)

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    def row_at(self, tau: float) -> tuple[int, float]:
        """(k, w): plan time tau (s) lies between rows k and k + 1, at fraction w in [0, 1]."""
        k = min(int(tau / self.dt), self.n - 2)
        return k, min(max(tau / self.dt - k, 0.0), 1.0)

    @classmethod
    def from_dir(cls, path: str | Path) -> "StreamPlan":
        """Read a plan directory as ``write_plan`` writes it: plan.npz where it is intact and the CSV
        files (if any) are the ones it was made with, else plan.csv and joints.csv; a missing file,
        column or field, a value that is not a number, NaN or inf: FileFormatError naming it."""
        path = Path(path)
        meta, cols, qs, q_names, _ = _plan_columns(path)
        return cls._of(path, meta, cols, qs, q_names)

    @classmethod
    def from_packed(cls, meta_bytes: bytes, npz: bytes, where: str | Path) -> "StreamPlan":
        """A plan from the bytes of its plan.json and plan.npz (a run request's, read in memory),
        checked as ``from_dir`` checks a plan directory's (its SHA-256 plan.json's, finite columns,
        as many joint rows as setpoints); ``where`` names it in the errors."""
        path = Path(where)
        try:
            meta = json.loads(meta_bytes)
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise FileFormatError(f"{path / 'plan.json'}: not valid JSON ({e})") from None
        rec = meta.get("arrays") if isinstance(meta, dict) else None
        if not isinstance(rec, dict) or _sha256(npz) != rec.get("sha256"):
            raise FileFormatError(f"{path / ARRAYS} is not the one {path / 'plan.json'} names (its SHA-256 differs)")
        cols, qs, q_names = _npz_columns(npz, path / ARRAYS)
        _check_counts(path, cols, qs)
        return cls._of(path, meta, cols, qs, q_names)

    @classmethod
    def _of(cls, path: Path, meta: dict, cols: dict, qs: dict, q_names: tuple) -> "StreamPlan":
        try:
            X_WI = np.asarray(meta["X_WI"], float)
            dt = float(meta["dt"])
            from ronaf.models.stiffness import model_from_params

            model = model_from_params(meta.get("compensation", {}).get("parameters"))
            material = str(meta.get("material", "bone"))
            tool_radius = float(meta.get("tool", {}).get("radius", 2.25e-3))
            force_limit = float(meta.get("force_limit", 30.0))
            shape = str(meta.get("shape", "unknown"))
        except KeyError as e:
            raise FileFormatError(f"{path / 'plan.json'}: field {e} is missing") from None
        except (TypeError, ValueError) as e:
            raise FileFormatError(f"{path / 'plan.json'}: {e}") from None
        if X_WI.shape != (4, 4) or not np.all(np.isfinite(X_WI)) or not dt > 0:
            raise FileFormatError(f"{path / 'plan.json'}: X_WI must be a finite 4x4 pose and dt > 0")
        return cls(
            t=np.array(cols["t"], float), p_I=np.column_stack([cols[k] for k in "xyz"]),
            p_cmd_I=np.column_stack([cols[k] for k in ("x_cmd", "y_cmd", "z_cmd")]),
            F_I=np.column_stack([cols[k] for k in ("fx", "fy", "fz")]),
            q=np.column_stack([qs[k] for k in q_names]), X_WI=X_WI, model=model, dt=dt,
            material=material, tool_radius=tool_radius, force_limit=force_limit, shape=shape,
        )


_PLAN_COLUMNS = ("t", "x", "y", "z", "x_cmd", "y_cmd", "z_cmd", "fx", "fy", "fz")


def _plan_columns(path: Path):
    """(plan.json, plan columns, joint columns, joint names, the file the joints came from) of a
    plan directory: plan.npz where it is intact, else the CSV files; as many joint rows as
    setpoints, two at least, or FileFormatError naming what is wrong."""
    meta = _read_meta(path)
    arrays = _arrays_if_intact(path, meta)
    if arrays is None:
        for f in PLAN_FILES:
            if not (path / f).is_file():
                raise FileFormatError(f"{path} is not a plan directory: {f} is missing (make one with ronaf plan)")
        cols, qs, q_names = _read_csv_columns(path)
        qfile = path / "joints.csv"
    else:
        (cols, qs, q_names), qfile = arrays, path / ARRAYS
    _check_counts(path, cols, qs)
    return meta, cols, qs, q_names, qfile


def _check_counts(path: Path, cols: dict, qs: dict) -> None:
    n = len(cols["t"])
    if len(qs["t"]) != n:
        raise FileFormatError(_count_fault(path, n, len(qs["t"])))
    if n < 2:
        raise FileFormatError(f"{path}: plan.csv has {n} setpoints; a plan to stream needs at least two")


def _read_meta(path: Path) -> dict:
    if not (path / "plan.json").is_file():
        what = "is not a directory" if not path.is_dir() else "has no plan.json"
        raise FileFormatError(f"{path} is not a plan directory: it {what} (make one with ronaf plan)")
    try:
        meta = json.loads((path / "plan.json").read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise FileFormatError(f"{path / 'plan.json'}: not valid JSON ({e})") from None
    if not isinstance(meta, dict):
        raise FileFormatError(f"{path / 'plan.json'}: expected a JSON object")
    return meta


def stream_payload(path: str | Path) -> dict[str, bytes]:
    """The files of a plan directory a streamer needs, by name, as read: plan.json and plan.npz where
    the arrays are intact and the CSV files (if any) the ones they were written with; else plan.json
    and the CSV files (a plan of an older ronaf, or edited by hand)."""
    path = Path(path)
    meta = _read_meta(path)
    rec = meta.get("arrays")
    if isinstance(rec, dict) and (path / ARRAYS).is_file():
        data = (path / ARRAYS).read_bytes()
        if _intact(path, rec, data):
            return {"plan.json": (path / "plan.json").read_bytes(), ARRAYS: data}
    for f in PLAN_FILES:
        if not (path / f).is_file():
            raise FileFormatError(f"{path} is not a plan directory: {f} is missing (make one with ronaf plan)")
    return {f: (path / f).read_bytes() for f in PLAN_FILES}


_VERIFIED: set[tuple] = set()  # (plan.npz, size, mtime_ns, sha256) found intact in this process


def _intact(path: Path, rec: dict, data: bytes) -> bool:
    """plan.npz's bytes ``data`` are the ones plan.json names, and the CSV files present are unedited:
    each file's size and modification time as written (an edit changes the time; a copy without its
    times is hashed instead), else its SHA-256 as written. (A streamer hashes the arrays it is sent
    whatever their times: ``StreamPlan.from_packed``.)"""
    f = path / ARRAYS
    seen = (str(f.resolve()), *_stat(f), rec.get("sha256")) if f.is_file() else None
    if seen is None or seen not in _VERIFIED:
        as_written = seen is not None and list(seen[1:3]) == rec.get("stat")
        if not as_written and _sha256(data) != rec.get("sha256"):
            return False
        if seen is not None:
            _VERIFIED.add(seen)  # this file, unchanged since: not hashed again in this process
    csv_sha, csv_stat = rec.get("csv_sha256") or {}, rec.get("csv_stat") or {}
    for name in PLAN_FILES[:2]:
        f = path / name
        if not f.is_file() or _stat(f) == csv_stat.get(name):
            continue
        if name not in csv_sha or _sha256(f.read_bytes()) != csv_sha[name]:
            return False
    return True


def _arrays_if_intact(path: Path, meta: dict):
    """(plan columns, joint columns, joint names) from plan.npz, or None where there is none, its
    SHA-256 is not plan.json's, or a CSV file differs from the one it was made with (edited)."""
    rec = meta.get("arrays")
    if not isinstance(rec, dict) or not (path / ARRAYS).is_file():
        return None
    data = (path / ARRAYS).read_bytes()
    if not _intact(path, rec, data):
        return None
    return _npz_columns(data, path / ARRAYS)


def _npz_columns(data: bytes | memoryview, name: Path):
    """(plan columns, joint columns, joint names) from plan.npz's bytes; FileFormatError naming
    ``name`` where a column is missing or not a finite 1-D array."""
    try:
        try:
            z = npz_arrays(data)  # views into the bytes (their SHA-256 checked by the caller)
        except ValueError:
            with np.load(io.BytesIO(data)) as f:  # e.g. written by np.savez_compressed
                z = {k: f[k] for k in f.files}
        cols = {k: np.asarray(z[f"plan_{k}"], float) for k in _PLAN_COLUMNS}  # read-only views: StreamPlan copies
        q_names = tuple(sorted((k[7:] for k in z if k.startswith("joints_q")), key=lambda n: int(n[1:])))
        qs = {k: np.asarray(z[f"joints_{k}"], float) for k in ("t",) + q_names}
    except (KeyError, ValueError, OSError, EOFError) as e:
        raise FileFormatError(f"{name}: {e}") from None
    for k, v in list(cols.items()) + list(qs.items()):
        if v.ndim != 1 or not np.all(np.isfinite(v)):
            raise FileFormatError(f"{name}: column {k} is not a finite 1-D array")
    return cols, qs, q_names


def _read_csv_columns(path: Path):
    """(plan columns, joint columns, joint names) from plan.csv and joints.csv."""
    cols = _read_csv(path / "plan.csv", _PLAN_COLUMNS)
    with open(path / "joints.csv", newline="") as f:
        header = next(csv.reader(f), [])
    q_names = tuple(h for h in header if h.startswith("q") and h[1:].isdigit())
    if not q_names:
        raise FileFormatError(f"{path / 'joints.csv'}: no joint columns q1, q2, ...")
    return cols, _read_csv(path / "joints.csv", ("t",) + q_names), q_names


def _read_csv(path: Path, need: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The columns ``need`` of a numeric CSV file with a header row, as float arrays."""
    with open(path, newline="") as f:
        header = next(csv.reader(f), [])
    missing = [c for c in need if c not in header]
    if missing:
        raise FileFormatError(f"{path}: missing columns {missing}")
    try:  # numpy's C reader: a plan has 100k+ rows (10x csv.reader; the same correctly rounded floats)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # "no data": an empty plan is refused below, by name
            M = np.loadtxt(path, delimiter=",", skiprows=1, usecols=[header.index(k) for k in need], dtype=float,
                           comments=None, ndmin=2, encoding="utf-8")
    except ValueError:  # a field that is not a number, or a row with the wrong number of fields
        raise FileFormatError(_csv_fault(path, header, need)) from None
    out = {k: M[:, i].copy() for i, k in enumerate(need)}
    for k, v in out.items():
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise FileFormatError(f"{path} line {bad[0] + 2} (setpoint {bad[0]}): {k} is {v[bad[0]]}: a finite number expected")
    return out


def _ends_mid_row(f: Path) -> bool:
    """The file's last line is not ended (ronaf ends every line): it was cut short."""
    size = f.stat().st_size
    with open(f, "rb") as h:
        h.seek(max(0, size - 1))
        return size > 0 and h.read(1) != b"\n"


def _count_fault(path: Path, n_plan: int, n_joints: int) -> str:
    """plan.csv and joints.csv disagree on the number of setpoints: which one was cut short, if one was."""
    short = path / ("plan.csv" if n_plan < n_joints else "joints.csv")
    if short.is_file() and _ends_mid_row(short):
        n = min(n_plan, n_joints)
        return (f"{short} is truncated: it ends in the middle of line {n + 1} (setpoint {n - 1}), {n} setpoints where the "
                f"other file has {max(n_plan, n_joints)} (an interrupted copy or write? make it again with ronaf plan)")
    return f"{path}: plan.csv has {n_plan} setpoints and joints.csv {n_joints}"


def _csv_fault(path: Path, header: list[str], need: tuple[str, ...]) -> str:
    """What is wrong with a CSV file numpy could not read: truncated (it ends in the middle of a
    row), a row with the wrong number of fields, or a field that is not a number, with its line."""
    cut = _ends_mid_row(path)
    cols = [header.index(k) for k in need]
    with open(path, newline="", encoding="utf-8", errors="replace") as f:
        rows = list(csv.reader(f))[1:]
    for line, row in enumerate(rows, start=2):
        if cut and line == len(rows) + 1 and (len(row) != len(header) or not all(row[c] for c in cols)):
            return (f"{path} is truncated: it ends in the middle of line {line} (setpoint {line - 2}), with "
                    f"{len(row)} of its {len(header)} fields (an interrupted copy or write? make "
                    f"it again with ronaf plan)")
        if len(row) != len(header):
            return f"{path} line {line} (setpoint {line - 2}): {len(row)} fields, the header has {len(header)}"
        for c in cols:
            try:
                float(row[c])
            except ValueError:
                return f"{path} line {line} (setpoint {line - 2}): {header[c]} = {row[c]!r} is not a number"
    return f"{path}: unreadable after line {len(rows) + 1}"


def _urdf_limits() -> tuple[np.ndarray, np.ndarray]:
    """The RX90's joint limits (rad) from its URDF, without building the robot model."""
    import xml.etree.ElementTree as ET

    import ronaf.models

    lo, hi = [], []
    for j in ET.parse(Path(ronaf.models.__file__).with_name("rx90.urdf")).getroot().iter("joint"):
        lim = j.find("limit")
        if j.get("type") == "revolute" and lim is not None:
            lo.append(float(lim.get("lower")))
            hi.append(float(lim.get("upper")))
    return np.array(lo), np.array(hi)


def check_plan_dir(path: str | Path, q_limits: tuple[np.ndarray, np.ndarray] | None = None) -> int:
    """Check a plan directory before it is sent or run: readable, every value finite, as many joint
    rows as setpoints, time rising, every joint within its limits (``q_limits``: (lo,
    hi) rad; default the RX90's). A fault is a FileFormatError naming the file and the setpoint's row.
    Returns the number of setpoints."""
    path = Path(path)
    _, cols, qs, q_names, qfile = _plan_columns(path)
    n = len(cols["t"])
    step = np.diff(cols["t"])
    bad = np.flatnonzero(step <= 0)
    if bad.size:
        raise FileFormatError(f"{path}: time does not rise at setpoint {bad[0] + 1} ({cols['t'][bad[0]]:g} s, then "
                              f"{cols['t'][bad[0] + 1]:g} s)")
    lo, hi = q_limits if q_limits is not None else _urdf_limits()
    fault = joints_fault(np.column_stack([qs[k] for k in q_names]), qs["t"], lo, hi)
    if fault is not None:
        raise FileFormatError(f"{qfile}, {fault}")
    return n


def joints_fault(Q: np.ndarray, t: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> str | None:
    """Where the joints ``Q`` (n, nq; rad) at times ``t`` (s) leave the limits lo..hi (rad): the first
    setpoint and joint, in words; None where they never do."""
    if Q.shape[1] != len(lo):
        return f"{Q.shape[1]} joints: the robot has {len(lo)}"
    out = (Q < lo) | (Q > hi)
    if not out.any():
        return None
    i, j = np.argwhere(out)[0]
    lim = lo[j] if Q[i, j] < lo[j] else hi[j]
    return f"setpoint {i} (t = {t[i]:.3f} s): q{j + 1} = {Q[i, j]:.4f} rad is beyond its limit {lim:.4f} rad"
