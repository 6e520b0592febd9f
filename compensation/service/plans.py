"""Plans over the wire, a plan directory packed as one zip (the run queryable), and planning for a request (the plan queryable)."""

from __future__ import annotations

import base64
import binascii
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


# request sizes the streamer takes (bytes): a plan request carries at most a mesh; a run request a
# zipped plan directory (the dummy's 10-minute plan zips to about 10 MB), unpacked to at most RUN_UNPACKED
PLAN_REQUEST_MAX = 16 * 2**20
RUN_REQUEST_MAX = 64 * 2**20
RUN_UNPACKED_MAX = 512 * 2**20
MESH_FORMATS = ("stl", "obj", "ply", "3mf", "off")


def check_size(data: bytes, limit: int, what: str) -> None:
    if len(data) > limit:
        raise RonafValueError(f"{what} of {len(data) / 2**20:.1f} MB is over the {limit / 2**20:.0f} MB limit")


def unpack_plan(data: bytes, dest: str | Path) -> Path:
    """A run request's zipped plan directory into ``dest``; RonafValueError when it is over the size
    limits (packed or unpacked) or not a plan directory."""
    check_size(data, RUN_REQUEST_MAX, "run request")
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            names = set(z.namelist())
            if not set(PLAN_FILES) <= names:
                raise RonafValueError(f"plan payload lacks {sorted(set(PLAN_FILES) - names)}")
            unpacked = sum(z.getinfo(n).file_size for n in PLAN_FILES)
            if unpacked > RUN_UNPACKED_MAX:
                raise RonafValueError(f"run request unpacks to {unpacked / 2**20:.0f} MB, over the "
                                      f"{RUN_UNPACKED_MAX / 2**20:.0f} MB limit")
            for name in PLAN_FILES:
                (dest / name).write_bytes(z.read(name))
    except zipfile.BadZipFile as e:
        raise RonafValueError("plan payload is not a zip of a plan directory") from e
    return dest


def request_shape(req: dict, out_dir: Path, plans_dir: Path | None) -> str:
    """The shape a plan request names, as a path the planner reads: "dummy"; the mesh itself
    ({"mesh": base64, "format": "stl"}, written next to the plan); or the name of a mesh inside
    ``plans_dir`` (relative, no "..", and still inside after symlinks are followed). Nothing else
    on the streamer's host is ever opened."""
    shape, mesh = req.get("shape", "dummy"), req.get("mesh")
    if mesh is not None:
        fmt = str(req.get("format", "stl")).lower()
        if fmt not in MESH_FORMATS or not isinstance(mesh, str):
            raise RonafValueError(f"plan request: mesh must be base64 text with a format in {', '.join(MESH_FORMATS)}")
        try:
            data = base64.b64decode(mesh, validate=True)
        except (binascii.Error, ValueError):
            raise RonafValueError("plan request: mesh is not valid base64") from None
        f = Path(out_dir).with_suffix(f".mesh.{fmt}")
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_bytes(data)
        return str(f)
    if shape == "dummy":
        return shape
    if not isinstance(shape, str) or not shape:
        raise RonafValueError("plan request: shape must be \"dummy\" or the name of a mesh in the plans directory")
    if plans_dir is None:
        raise RonafValueError("plan request: this streamer has no plans directory (ronaf serve --plans-dir); send the "
                              "mesh itself ({\"mesh\": base64, \"format\": \"stl\"})")
    p = Path(shape)
    if p.is_absolute() or ".." in p.parts:
        raise RonafValueError(f"plan request: shape {shape!r} must name a file inside the plans directory (no absolute "
                              "path, no ..)")
    root = Path(plans_dir).resolve()
    f = (root / p).resolve()
    if not f.is_relative_to(root):
        raise RonafValueError(f"plan request: shape {shape!r} leads out of the plans directory")
    if not f.is_file():
        raise RonafValueError(f"plan request: no mesh {shape!r} in the plans directory")
    return str(f)


def plan_from_request(req: dict, out_dir: Path, plans_dir: Path | None = None) -> Path:
    """Plan for a request {"shape": "dummy" | name in ``plans_dir``, or "mesh": base64 and
    "format", "units": "mm", "placement": [[4x4]], "params": {option: value, ...}} (the options of
    ``ronaf plan``, in its units) into ``out_dir``."""
    if not isinstance(req, dict):
        raise RonafValueError("plan request must be a JSON object")
    unknown = set(req) - {"shape", "mesh", "format", "units", "placement", "params"}
    if unknown:
        raise RonafValueError(f"plan request: unknown fields {sorted(unknown)} "
                              "(known: shape, mesh, format, units, placement, params)")
    params = dict(req.get("params") or {})
    if not isinstance(req.get("params") or {}, dict) or {"out", "shape", "placement", "stiffness"} & {k.replace("-", "_") for k in params}:
        raise RonafValueError("plan request: params must be an object of plan options (not out, shape, placement or stiffness)")
    shape = request_shape(req, out_dir, plans_dir)
    job = PlanJob.from_options({"shape": shape, "units": req.get("units")} | params, "plan request")
    if req.get("placement") is not None:
        f = Path(out_dir).with_suffix(".placement.json")
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps({"X_WI": req["placement"]}))
        job = job.with_(placement=f)
    return make_plan_dir(job, out_dir, picture=False)
