"""Implant shape -> cavity -> where the burr centre may go.

The implant shape is a closed mesh in the implant frame I (bone surface z = 0, bone z <= 0). The
cavity is that shape grown by a clearance c and clipped to z <= 0; air above z = 0 is free. A ball of
radius r inside the grown shape is checked as a ball of radius r - c inside the bare shape (see
``Cavity.ball_radius``); the burr centre positions are the same.

The allowed region at a burr-centre height z_c is every xy where the ball of radius r centred at
(x, y, z_c) stays inside cavity-or-air: the intersection over dz in [-r, r] of the cavity section at
z_c + dz eroded by sqrt(r^2 - dz^2) (sections above z = 0 impose nothing). The dz samples are
r sin(phi) for uniformly spaced phi, plus every floor height in range, so a sloped wall is
approached to within r (1 - cos(dphi / 2)) (< 5 um by default) and flat floors exactly. Regions are
made accessible from above by intersecting each level with every level above it.

All geometry runs through manifold3d (Clipper2 inside) in metres; arcs are drawn with enough
segments that their chords stay within ``ARC_TOL`` of the true arc.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import manifold3d as m3
import numpy as np
import trimesh

from ronaf.models.errors import FileFormatError, GeometryError, RonafValueError

ARC_TOL = 0.5e-6  # m, sagitta of the polygonal arcs of offsets
BIG = 1.0  # m, size of the clipping box

PLAUSIBLE_SIZE_M = (1.5e-3, 0.15)  # implant footprints from 1.5 mm to 150 mm


def arc_segments(radius: float, tol: float = ARC_TOL) -> int:
    """Segments per full circle so that a chord deviates at most ``tol`` from an arc of ``radius``."""
    if radius <= tol:
        return 8
    return max(8, int(math.ceil(math.pi / math.acos(1.0 - tol / radius))))


def erode(cs: m3.CrossSection, d: float) -> m3.CrossSection:
    """Inward offset by d >= 0 (m) with round joins (exact Minkowski erosion up to ARC_TOL)."""
    if d <= 0:
        return cs
    return cs.offset(-d, m3.JoinType.Round, 2.0, arc_segments(d))


def dilate(cs: m3.CrossSection, d: float) -> m3.CrossSection:
    """Outward offset by d >= 0 (m) with round joins."""
    if d <= 0:
        return cs
    return cs.offset(d, m3.JoinType.Round, 2.0, arc_segments(d))


def mesh_to_manifold(mesh: trimesh.Trimesh) -> m3.Manifold:
    """A manifold3d solid from a trimesh mesh; raises GeometryError if it is not a closed volume."""
    mm = m3.Mesh(vert_properties=np.asarray(mesh.vertices, dtype=np.float32),
                 tri_verts=np.asarray(mesh.faces, dtype=np.uint32))
    solid = m3.Manifold(mm)
    if solid.status() != m3.Error.NoError or solid.is_empty():
        raise GeometryError(f"the shape is not a closed, manifold volume (manifold3d: {solid.status().name})")
    return solid


def manifold_to_mesh(solid: m3.Manifold) -> trimesh.Trimesh:
    m = solid.to_mesh()
    return trimesh.Trimesh(np.asarray(m.vert_properties)[:, :3], np.asarray(m.tri_verts), process=False)


def load_shape(path: str | Path, units: str | None = None) -> trimesh.Trimesh:
    """Read a mesh file (STL, OBJ, PLY, 3MF, ... whatever trimesh reads) and return it in metres.

    ``units`` is "mm" or "m"; None assumes mm and refuses a size implausible for mm, with a hint.
    Meshes that are not watertight are repaired if trimesh can; otherwise GeometryError says why.
    """
    path = Path(path)
    if not path.is_file():
        raise FileFormatError(f"shape file not found: {path}")
    if path.suffix.lower() == ".stl":
        why = stl_fault(path)
        if why is not None:
            raise FileFormatError(f"{path} is not an STL file: {why}")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=True)
    except Exception as e:  # trimesh raises many kinds for unreadable files
        raise FileFormatError(f"cannot read {path} as a mesh: {e}") from e
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise GeometryError(f"{path.name} holds no triangles")
    return to_metres(loaded, units, path.name)


def stl_fault(path: Path) -> str | None:
    """Why a file is neither a binary STL (an 80-byte header, a triangle count n, then 50 bytes per
    triangle: 84 + 50 n bytes in all) nor an ASCII STL (text starting with "solid" and holding
    "facet normal" records); None when it is one of them."""
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(84)
        if head[:5].lower() == b"solid":
            f.seek(0)
            text = f.read(4096)
            if b"facet" in text.lower() or size < 4096 and b"endsolid" in text.lower():
                return None
    if size >= 84:
        n = int.from_bytes(head[80:84], "little")
        if size == 84 + 50 * n:
            return None
        return (f"as binary STL its header counts {n} triangles, which take {84 + 50 * n} bytes, and the file has {size}; "
                "as ASCII STL it does not start with 'solid'")
    return f"{size} bytes: too short for a binary STL (84 bytes at least) and not ASCII STL (it does not start with 'solid')"


def to_metres(mesh: trimesh.Trimesh, units: str | None, name: str = "shape") -> trimesh.Trimesh:
    """Scale a mesh given in ``units`` to metres, check its size is plausible, repair if needed."""
    if units not in (None, "mm", "m"):
        raise RonafValueError(f"units must be mm or m, got {units!r}")
    scale = 1.0 if units == "m" else 1e-3
    mesh = mesh.copy()
    mesh.apply_scale(scale)
    size = float(np.max(mesh.extents))
    lo, hi = PLAUSIBLE_SIZE_M
    if not lo <= size <= hi:
        assumed = units or "mm (the default)"
        other = "m" if scale == 1e-3 else "mm"
        raise GeometryError(
            f"{name}: largest extent is {size * 1e3:.4g} mm when read in {assumed}; an implant bed is "
            f"{lo * 1e3:g}-{hi * 1e3:g} mm. If the file is in {other}, pass --units {other}."
        )
    if not mesh.is_watertight:
        trimesh.repair.fill_holes(mesh)
        trimesh.repair.fix_normals(mesh)
        if not mesh.is_watertight:
            raise GeometryError(f"{name}: the mesh is not watertight (open edges remain after repair), so it bounds no volume")
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def soundbridge_dummy(length: float = 26e-3, width: float = 16e-3, depth: float = 4e-3) -> trimesh.Trimesh:
    """A Soundbridge-like implant body in I (m): a flat slab, one end rounded (radius width/2),
    ``length`` x ``width`` footprint centred on the origin, from z = -depth up to 1 mm above the skin."""
    r = width / 2
    straight = length - r
    cs = m3.CrossSection.square((straight, width)).translate((-length / 2, -width / 2))
    cs = cs + m3.CrossSection.circle(r, arc_segments(r, 1e-6)).translate((length / 2 - r, 0.0))
    solid = m3.Manifold.extrude(cs, depth + 1e-3).translate((0.0, 0.0, -depth))
    return manifold_to_mesh(solid)


@dataclass
class Cavity:
    """The cavity for a ball burr of radius ``tool_radius`` (m), grown by ``clearance`` (m)."""

    shape: trimesh.Trimesh
    tool_radius: float = 2.25e-3
    clearance: float = 0.1e-3
    n_phi: int = 25
    solid: m3.Manifold = field(init=False, repr=False)
    _sections: dict = field(default_factory=dict, init=False, repr=False)
    _allowed: dict = field(default_factory=dict, init=False, repr=False)

    def __post_init__(self) -> None:
        if not 0.1e-3 <= self.tool_radius <= 10e-3:
            raise GeometryError(f"tool radius must be 0.1-10 mm, got {self.tool_radius * 1e3:g} mm")
        if not 0 <= self.clearance <= 2e-3:
            raise GeometryError(f"clearance must be 0-2 mm, got {self.clearance * 1e3:g} mm")
        solid = mesh_to_manifold(self.shape)
        below = solid ^ m3.Manifold.cube((2 * BIG, 2 * BIG, BIG)).translate((-BIG, -BIG, -BIG))
        if below.is_empty() or below.volume() < 1e-12:
            raise GeometryError("nothing of the shape lies below the bone surface z = 0 (frame I: z out of the bone)")
        self.solid = below
        bb = below.bounding_box()
        self.z_min = float(bb[2]) - self.clearance
        self.xy_min = np.array(bb[:2]) - self.clearance
        self.xy_max = np.array(bb[3:5]) + self.clearance
        self.floors = self._floor_heights()

    # --------------------------------------------------------------------------- sections
    def _floor_heights(self) -> list[float]:
        """Heights (m) of the shape's downward-facing flat faces below z = 0: the floors of the bed."""
        m = manifold_to_mesh(self.solid)
        n = m.face_normals
        z = m.triangles_center[:, 2]
        down = (n[:, 2] < -(1 - 1e-6)) & (z < -1e-7)  # the shape's bottom faces are the bed's floors
        hs = np.unique(np.round(z[down], 9))
        return sorted({float(h) for h in hs} | {self.z_min + self.clearance})

    def raw_section(self, z: float) -> m3.CrossSection:
        """Section of the implant shape (without clearance) at height z (m)."""
        return self.solid.slice(z)

    def section(self, z: float) -> m3.CrossSection:
        """Section of the implant shape at height z (m); empty at and above the surface z = 0."""
        key = round(z, 10)
        if key not in self._sections:
            self._sections[key] = m3.CrossSection() if z >= 0 else self.raw_section(z)
        return self._sections[key]

    @property
    def ball_radius(self) -> float:
        """Radius (m) of the ball checked against the bare shape: r - clearance.

        If the ball of radius r - c lies inside the shape S, the ball of radius r lies inside S grown
        by c (B_r = B_(r-c) + B_c, Minkowski sum). So checking r - c on the bare shape never gouges
        the grown cavity, and it is exact except where bone features are thinner than 2c.
        """
        return self.tool_radius - self.clearance

    def dz_samples(self, z_c: float) -> list[float]:
        """Heights offsets dz in [-r, r] at which the ball constraint is checked for centre z_c."""
        r = self.ball_radius
        dz = [r * math.sin(p) for p in np.linspace(-math.pi / 2, math.pi / 2, self.n_phi)]
        eps = 1e-7
        for f in self.floors:  # a floor inside the ball's span: check just above and below it
            for h in (f - eps, f + eps):
                if -r < h - z_c < r:
                    dz.append(h - z_c)
        dz[0] = -r + 1e-9  # the ball's lowest point, just inside the span
        if -r < -z_c < r:  # the ball crosses the skin: its widest slice in bone is just below z = 0
            dz.append(-z_c - 1e-9)
        return sorted(dz)

    def allowed_raw(self, z_c: float) -> m3.CrossSection:
        """xy where the ball at height z_c (m) stays inside cavity-or-air (no accessibility)."""
        key = round(z_c, 10)
        if key in self._allowed:
            return self._allowed[key]
        r = self.ball_radius
        acc: m3.CrossSection | None = None
        for dz in self.dz_samples(z_c):
            z = z_c + dz
            if z >= 0:
                continue
            rho = math.sqrt(max(r * r - dz * dz, 0.0))
            er = erode(self.section(z), rho)
            acc = er if acc is None else acc ^ er
            if acc.is_empty():
                break
        if acc is None:  # the whole ball is in the air
            acc = m3.CrossSection.square((2 * BIG, 2 * BIG)).translate((-BIG, -BIG))
        self._allowed[key] = acc
        return acc

    def unreachable_area(self, z: float, regions: list[tuple[float, m3.CrossSection]]) -> float:
        """Area (m^2) of the cavity section at height z (m) outside the footprint of every burr
        position that reaches down to z: bone a burr of this size cannot mill however it moves
        (corners sharper than the burr, slots narrower than it). The fillets a ball leaves between
        floor and wall are not counted. ``regions`` are (z_c, allowed region) of all levels."""
        if z >= 0:
            return 0.0
        r = self.ball_radius
        parts = [dilate(reg, r) for zc, reg in regions if zc - r <= z + 1e-9]
        if not parts:
            return float(self.section(z).area())
        swept = m3.CrossSection.batch_boolean(parts, m3.OpType.Add)
        return max(0.0, float((self.section(z) - swept).area()))


def polygons(cs: m3.CrossSection) -> list[np.ndarray]:
    """Closed contours of a cross-section as (N, 2) arrays (outer CCW, holes CW), not repeated."""
    return [np.asarray(p, dtype=float) for p in cs.to_polygons() if len(p) >= 3]
