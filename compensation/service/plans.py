"""Plans over the wire, a plan directory packed as one zip (the run queryable), and planning for a request (the plan queryable)."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

from ronaf.compensation.precomp.job import PlanJob, make_plan_dir
from ronaf.compensation.precomp.plandir import PLAN_FILES
from ronaf.models.errors import RonafValueError


def pack_plan(plan_dir: str | Path) -> bytes:
    """The plan directory's files as one zip (for the run queryable and the plan reply)."""
    plan_dir = Path(plan_dir)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
        for name in PLAN_FILES:
            f = plan_dir / name
            if not f.is_file():
                raise RonafValueError(f"{plan_dir} is not a plan directory: {name} is missing")
            z.write(f, name)
    return buf.getvalue()


def unpack_plan(data: bytes, dest: str | Path) -> Path:
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            names = set(z.namelist())
            if not set(PLAN_FILES) <= names:
                raise RonafValueError(f"plan payload lacks {sorted(set(PLAN_FILES) - names)}")
            for name in PLAN_FILES:
                (dest / name).write_bytes(z.read(name))
    except zipfile.BadZipFile as e:
        raise RonafValueError("plan payload is not a zip of a plan directory") from e
    return dest


def plan_from_request(req: dict, out_dir: Path) -> Path:
    """Plan for a request {"shape": path|"dummy", "units": "mm", "placement": [[4x4]], "params":
    {option: value, ...}} (the options of ``ronaf plan``, in its units) into ``out_dir``."""
    if not isinstance(req, dict):
        raise RonafValueError("plan request must be a JSON object")
    unknown = set(req) - {"shape", "units", "placement", "params"}
    if unknown:
        raise RonafValueError(f"plan request: unknown fields {sorted(unknown)} (known: shape, units, placement, params)")
    params = dict(req.get("params") or {})
    if not isinstance(req.get("params") or {}, dict) or {"out", "shape", "placement", "stiffness"} & {k.replace("-", "_") for k in params}:
        raise RonafValueError("plan request: params must be an object of plan options (not out, shape, placement or stiffness)")
    job = PlanJob.from_options({"shape": req.get("shape", "dummy"), "units": req.get("units")} | params, "plan request")
    if req.get("placement") is not None:
        f = Path(out_dir).with_suffix(".placement.json")
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps({"X_WI": req["placement"]}))
        job = job.with_(placement=f)
    return make_plan_dir(job, out_dir, picture=False)
