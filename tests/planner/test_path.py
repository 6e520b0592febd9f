"""The planner's path on six shapes, checked by independent geometry (tests/planner/shapes.py)."""

import numpy as np
import pytest

from ronaf.models.milling import HeightMap
from ronaf.planner.path import CUT, LINK, PLUNGE, RETRACT
from ronaf.planner.plan import PathParams, plan_path
from tests.planner import shapes

PARAMS = PathParams()  # burr 2.25 mm, clearance 0.1 mm, scallop 0.05 mm, 1 mm layers
R = PARAMS.tool_radius
C = PARAMS.clearance
GOUGE_TOL = 0.01e-3  # the tolerance


@pytest.fixture(scope="module", params=[f.__name__ for f in shapes.ALL])
def planned(request):
    shape = getattr(shapes, request.param)()
    path, rep = plan_path(shape.mesh, PARAMS)
    return shape, path, rep


def milled(path, r, upto_layer=None, res=0.1e-3):
    pts, kinds, layers = path.densify(0.05e-3)
    if upto_layer is not None:
        pts = pts[layers <= upto_layer]
    hm = HeightMap.flat(pts[:, :2].min(0) - r - 1e-3, pts[:, :2].max(0) + r + 1e-3, res)
    for c in pts:
        hm.cut_ball(c, r)
    return hm


def path_gouge(shape, path) -> float:
    """How far (m) the ball of radius r - c reaches outside the bare shape anywhere along the path
    sampled at 0.05 mm (exactly: shapes.max_gouge)."""
    pts, _, _ = path.densify(0.05e-3)
    depth = -min(p[0] for p in shape.prisms) if shape.prisms else 2.5e-3
    return shapes.max_gouge(shape, pts, R - C, depth)


def test_gouge_free(planned):
    """The burr (radius r) stays inside the shape grown by the clearance: equivalently the ball of
    radius r - c stays inside the bare shape, checked exactly along the path sampled at 0.05 mm."""
    shape, path, rep = planned
    assert path_gouge(shape, path) <= GOUGE_TOL


def interior_points(shape, hm, margin):
    """Grid points whose footprint inside distance at their floor exceeds ``margin``."""
    x, y = hm.coords()
    X, Y = np.meshgrid(x, y, indexing="ij")
    xy = np.column_stack([X.ravel(), Y.ravel()])
    floor = shape.z_floor_of_xy(xy)
    if shape.prisms:
        d = np.full(len(xy), -np.inf)
        for z_lo, z_hi, dfun in shape.prisms:
            at = (floor >= z_lo - 1e-9) & (floor < z_hi)
            d = np.where(at, dfun(xy), d)
            # the column above the floor must also clear the walls of higher ranges
        for z_lo, z_hi, dfun in shape.prisms:
            above = floor < z_lo - 1e-9
            d = np.where(above, np.minimum(d, dfun(xy)), d)
    else:
        d = shape.radius_of_z(floor) - np.hypot(*xy.T)
    # away from steps: the floor is the same all round within the margin
    same = np.ones(len(xy), bool)
    for a in np.linspace(0, 2 * np.pi, 24, endpoint=False):
        same &= shape.z_floor_of_xy(xy + margin * np.array([np.cos(a), np.sin(a)])) == floor
    return xy, floor, (d > margin) & same


def test_complete_on_floors(planned):
    """Wherever the burr can reach the floor, the milled surface is within the scallop target of the
    floor grown by the clearance (max residual thickness), and the residual volume is small."""
    shape, path, rep = planned
    hm = milled(path, R)
    xy, floor, ok = interior_points(shape, hm, R + 0.15e-3)
    h = hm.h.ravel()
    residual = h[ok] - (floor[ok] - C)
    assert ok.sum() > 100
    assert residual.max() <= PARAMS.scallop + 2e-6, f"largest residual {residual.max() * 1e3:.3f} mm"
    assert residual.min() >= -GOUGE_TOL
    assert residual.mean() < 0.5 * PARAMS.scallop


def test_sloped_wall_finished():
    """On the 45 degree wall the residual normal to the wall stays near the scallop target."""
    shape = shapes.sloped()
    path, _ = plan_path(shape.mesh, PARAMS)
    hm = milled(path, R)
    x, y = hm.coords()
    X, Y = np.meshgrid(x, y, indexing="ij")
    rho = np.hypot(X, Y).ravel()
    # wall: R(z) = 3.5 + (z + 2.5) mm  ->  z_wall(rho) = rho - 6 mm, grown by c normal to the wall
    z_wall = rho - 6e-3 - C * np.sqrt(2)
    band = (rho > 4.2e-3) & (rho < 5.5e-3)
    normal_residual = (hm.h.ravel()[band] - z_wall[band]) / np.sqrt(2)
    assert normal_residual.max() < 0.08e-3, normal_residual.max()
    assert normal_residual.min() > -GOUGE_TOL


def test_layers_top_down_and_anytime():
    shape = shapes.dummy()
    path, rep = plan_path(shape.mesh, PARAMS)
    assert rep.layers == 4  # 4 mm deep, 1 mm layers (+0.1 mm clearance folded into the last)
    assert np.all(np.diff(path.layer) >= 0)
    for L in range(rep.layers):
        sel = path.layer == L
        z_cut = path.points[sel & (path.kind == CUT), 2]
        assert z_cut.min() >= -(L + 1) * 1e-3 + R - 1e-6 - (C if L == rep.layers - 1 else 0)
        hm = milled(path, R, upto_layer=L)
        xy, floor, ok = interior_points(shape, hm, R + 0.15e-3)
        target = np.maximum(floor - C, -(L + 1) * 1e-3) if L < rep.layers - 1 else floor - C
        res = hm.h.ravel()[ok] - target[ok]
        assert res.max() <= PARAMS.scallop + 2e-6 and res.min() >= -GOUGE_TOL


def test_plunges_are_vertical_and_enter_each_layer(planned):
    shape, path, rep = planned
    p = path.points
    for i in np.where(path.kind == PLUNGE)[0]:
        np.testing.assert_allclose(p[i, :2], p[i - 1, :2], atol=1e-12)
        assert p[i, 2] < p[i - 1, 2]
    for L in range(rep.layers):
        first = np.where((path.layer == L) & (path.kind == CUT))[0][0]
        kinds_before = path.kind[np.where(path.layer == L)[0][0]:first]
        assert PLUNGE in kinds_before
    # retracts only where a link would leave the region: the two pockets need them, a disc not
    assert path.kind[0] == RETRACT and path.kind[-1] == RETRACT


def test_retract_only_between_pockets():
    disc_path, _ = plan_path(shapes.disc().mesh, PARAMS)
    inner = disc_path.kind[1:-1]
    assert (inner == RETRACT).sum() == 0
    two, _ = plan_path(shapes.two_pockets().mesh, PARAMS)
    assert (two.kind[1:-1] == RETRACT).sum() >= 2
    assert (two.kind == LINK).sum() > 0


def _max_gap(region_pts: np.ndarray, loops: list[np.ndarray]) -> float:
    """Largest distance (m) from sample points to the nearest pass (closed loops; a 1-point loop is
    a visit of that point)."""
    best = np.full(len(region_pts), np.inf)
    for lp in loops:
        a = lp
        b = np.roll(lp, -1, axis=0)
        ab = b - a
        for i in range(len(a)):
            t = np.clip(((region_pts - a[i]) @ ab[i]) / max(float(ab[i] @ ab[i]), 1e-30), 0, 1)
            best = np.minimum(best, np.linalg.norm(region_pts - (a[i] + t[:, None] * ab[i]), axis=1))
    return float(best.max())


@pytest.mark.parametrize("radius_mm, tiny", [(2.1, True), (2.35, False)])
def test_tiny_innermost_ring_becomes_a_centre_visit(radius_mm, tiny):
    """Rings every stepover (0.8 mm) from a disc's edge inward, then a half-step ring; when that ring
    would fit within stepover/4 of its centre (0.1 mm radius here), the burr visits the centre
    instead. Either way no point of the disc is more than stepover/2 from a pass."""
    import manifold3d as m3

    from ronaf.planner.layers import concentric_loops

    s, R = 0.8e-3, radius_mm * 1e-3
    (loops,) = concentric_loops(m3.CrossSection.circle(R, 256), s)
    assert (len(loops[0]) == 1) == tiny
    if tiny:
        assert np.linalg.norm(loops[0][0]) < 1e-5
    rng = np.random.default_rng(1)
    r, phi = R * np.sqrt(rng.uniform(0, 1, 4000)), rng.uniform(0, 2 * np.pi, 4000)
    gap = _max_gap(np.c_[r * np.cos(phi), r * np.sin(phi)], loops)
    assert gap <= s / 2 * 1.02, gap


RAMP = PathParams(entry="ramp")


@pytest.fixture(scope="module", params=[f.__name__ for f in shapes.ALL])
def ramped(request):
    shape = getattr(shapes, request.param)()
    path, rep = plan_path(shape.mesh, RAMP)
    return shape, path, rep


def _ramp_segments(path):
    """Indices i of PLUNGE segments (i - 1 -> i) that move sideways: the ramps."""
    p = path.points
    side = np.linalg.norm(p[1:, :2] - p[:-1, :2], axis=1)
    return np.where((path.kind[1:] == PLUNGE) & (side > 1e-12))[0] + 1


def test_ramped_entries_are_gouge_free_and_no_steeper_than_asked(ramped):
    """With entry="ramp" the levels below the first are entered by sinking along their first ring:
    never steeper than ramp_slope, always downward, and, like every other move, inside the shape
    grown by the clearance (the exact check of test_gouge_free)."""
    shape, path, rep = ramped
    p = path.points
    for i in _ramp_segments(path):
        dz = p[i - 1, 2] - p[i, 2]
        assert dz > 0 and dz <= RAMP.ramp_slope * np.linalg.norm(p[i, :2] - p[i - 1, :2]) * (1 + 1e-9) + 1e-12
    assert path_gouge(shape, path) <= GOUGE_TOL


def test_ramps_mill_the_bed_the_plunges_mill():
    """The dummy (4 layers): its lower levels are ramped into, and the bed milled by the ramped path
    is the plunged path's bed to within the scallop target both ways: a ramp only takes cusp material
    between the passes (where it goes deeper; that it never leaves the shape is
    test_ramped_entries_are_gouge_free_and_no_steeper_than_asked), and the centre visits it makes
    unneeded lie within stepover/2 of the ring it goes round (where it is higher)."""
    shape = shapes.dummy()
    plunged, _ = plan_path(shape.mesh, PARAMS)
    ramped_path, rep = plan_path(shape.mesh, RAMP)
    ramps = _ramp_segments(ramped_path)
    assert set(ramped_path.layer[ramps].tolist()) >= {1, 2, 3}, "no ramp into the lower layers"
    first = int(np.where(ramped_path.kind == PLUNGE)[0][0])  # the first entry, from the surface, still plunges
    assert first < ramps.min()
    np.testing.assert_allclose(ramped_path.points[first, :2], ramped_path.points[first - 1, :2], atol=1e-12)
    a, b = milled(plunged, R), milled(ramped_path, R)
    assert a.h.shape == b.h.shape and a.x0 == b.x0 and a.y0 == b.y0
    assert np.abs(b.h - a.h).max() <= PARAMS.scallop


def test_entry_is_checked():
    with pytest.raises(Exception, match="entry"):
        PathParams(entry="spiral")
    with pytest.raises(Exception, match="ramp_slope"):
        PathParams(entry="ramp", ramp_slope=2.0)
