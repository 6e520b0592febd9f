"""Plans over the wire, a plan directory packed as one zip (the run queryable), and planning for a request (the plan
queryable)."""

from __future__ import annotations

import base64
import binascii
import io
import json
import zipfile
from pathlib import Path

from ronaf.compensation.precomp.plandir import ARRAYS, PLAN_FILES, stream_payload
from ronaf.models.errors import RonafValueError
from ronaf.models.io import stored_members


def pack_plan(plan_dir: str | Path, whole: bool = False) -> bytes:
    """The files of the plan directory a streamer needs (``stream_payload``: plan.json and plan.npz,
    or the CSV files of a plan without intact arrays) as one uncompressed zip, for the run queryable:
    packed and unpacked in tens of milliseconds for a plan of 250 000 setpoints. ``whole``: every
    file of the directory (the plan reply: the CSV files and the picture for the one who asked)."""
    plan_dir = Path(plan_dir)
    files = stream_payload(plan_dir)
    if whole:
        files = {n: files[n] if n in files else (plan_dir / n).read_bytes() for n in PACKABLE if (plan_dir / n).is_file()}
    return pack_files(files)


def pack_files(files: dict[str, bytes]) -> bytes:
    """Files by name as one uncompressed zip."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        for name, data in files.items():
            z.writestr(name, data)
    return buf.getvalue()


# request sizes the streamer takes (bytes): a plan request carries at most a mesh; a run request a
# plan directory (plan.npz of a plan of 250 000 setpoints, 17 minutes of milling, is about 45 MB;
# its CSV files about 70 MB), unpacked to at most RUN_UNPACKED_MAX
PLAN_REQUEST_MAX = 16 * 2**20
RUN_REQUEST_MAX = 256 * 2**20
RUN_UNPACKED_MAX = 512 * 2**20
MESH_FORMATS = ("stl", "obj", "ply", "3mf", "off")
PACKED_SETS = (("plan.json", ARRAYS), PLAN_FILES)  # a packed plan holds one of these sets ...
PACKABLE = (*PLAN_FILES, ARRAYS, "path.png")  # ... and may hold these files: nothing else is unpacked


def check_size(data: bytes, limit: int, what: str) -> None:
    if len(data) > limit:
        raise RonafValueError(f"{what} of {len(data) / 2**20:.1f} MB is over the {limit / 2**20:.0f} MB limit")


def packed_arrays(data: bytes) -> tuple[bytes, bytes | memoryview] | None:
    """(plan.json, plan.npz) of a run request that carries its arrays, read in memory (nothing is
    written); None for a request of CSV files (``unpack_plan`` them); RonafValueError when it is over
    the size limits or not a zip."""
    check_size(data, RUN_REQUEST_MAX, "run request")
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            names = set(z.namelist())
            if not {"plan.json", ARRAYS} <= names:
                return None
            size = z.getinfo(ARRAYS).file_size + z.getinfo("plan.json").file_size
            if size > RUN_UNPACKED_MAX:
                raise RonafValueError(f"run request unpacks to {size / 2**20:.0f} MB, over the "
                                      f"{RUN_UNPACKED_MAX / 2**20:.0f} MB limit")
            try:  # stored, as ronaf stream sends it: plan.npz as a view of the payload (its SHA-256 is checked)
                members = stored_members(data)
                return bytes(members["plan.json"]), members[ARRAYS]
            except ValueError:
                return z.read("plan.json"), z.read(ARRAYS)
    except zipfile.BadZipFile as e:
        raise RonafValueError("plan payload is not a zip of a plan directory") from e


def unpack_plan(data: bytes, dest: str | Path) -> Path:
    """A run request's zipped plan directory into ``dest`` (plan.json with plan.npz or with the CSV
    files; nothing else is written); RonafValueError when it is over the size limits (packed or
    unpacked) or not a plan directory."""
    check_size(data, RUN_REQUEST_MAX, "run request")
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            names = set(z.namelist())
            files = next((f for f in PACKED_SETS if set(f) <= names), None)
            if files is None:
                raise RonafValueError(f"plan payload lacks {sorted(set(PLAN_FILES) - names)} "
                                      f"(a plan directory has {', '.join(PLAN_FILES)}, or plan.json and {ARRAYS})")
            unpacked = sum(z.getinfo(n).file_size for n in PACKABLE if n in names)
            if unpacked > RUN_UNPACKED_MAX:
                raise RonafValueError(f"run request unpacks to {unpacked / 2**20:.0f} MB, over the "
                                      f"{RUN_UNPACKED_MAX / 2**20:.0f} MB limit")
            for name in (n for n in PACKABLE if n in names):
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
    from ronaf.compensation.precomp.job import PlanJob, make_plan_dir

    if not isinstance(req, dict):
        raise RonafValueError("plan request must be a JSON object")
    unknown = set(req) - {"shape", "mesh", "format", "units", "placement", "params"}
    if unknown:
        raise RonafValueError(f"plan request: unknown fields {sorted(unknown)} "
                              "(known: shape, mesh, format, units, placement, params)")
    params = dict(req.get("params") or {})
    fixed = {"out", "shape", "placement", "stiffness"}  # the request's own, never a plan option
    if not isinstance(req.get("params") or {}, dict) or fixed & {k.replace("-", "_") for k in params}:
        raise RonafValueError("plan request: params must be an object of plan options (not out, shape, placement or stiffness)")
    shape = request_shape(req, out_dir, plans_dir)
    job = PlanJob.from_options({"shape": shape, "units": req.get("units")} | params, "plan request")
    if req.get("placement") is not None:
        f = Path(out_dir).with_suffix(".placement.json")
        f.parent.mkdir(parents=True, exist_ok=True)
        f.write_text(json.dumps({"X_WI": req["placement"]}))
        job = job.with_(placement=f)
    return make_plan_dir(job, out_dir, picture=False)
