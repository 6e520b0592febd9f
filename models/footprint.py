"""The compiled kernels of a ball burr on a height map (numba): the cells a ball's footprint covers
(``ball_cells``, ``chord``), what it removes from the stock (its volume, or its weight in a layered
skull: ``column_weight``), and the cut itself; the tiled variants skip the blocks of the map a ball
cannot reach (``tile_max``). ``models.milling.HeightMap`` and the simulated contact use them."""

from __future__ import annotations

import math

import numpy as np

from ronaf.models.jit import EXACT_FASTMATH, njit, warms_up


@njit(cache=True)
def ball_cells(nx: int, ny: int, x0: float, y0: float, res: float, cx: float, cy: float, r: float):
    """The index ranges [i0, i1) x [j0, j1) of the grid cells a ball of radius r (m) centred over
    (cx, cy) can reach (cell (i, j) at x0 + i res, y0 + j res), clipped to the nx x ny grid."""
    i0 = max(0, int(np.floor((cx - r - x0) / res)))
    i1 = min(nx, int(np.ceil((cx + r - x0) / res)) + 1)
    j0 = max(0, int(np.floor((cy - r - y0) / res)))
    j1 = min(ny, int(np.ceil((cy + r - y0) / res)) + 1)
    return i0, i1, j0, j1


@njit(cache=True)
def chord(ny: int, y0: float, res: float, cy: float, w2: float):
    """The cells [j0, j1) of a grid row (cells at y0 + j res, clipped to ny) that a disc reaches whose
    chord on the row has half-width sqrt(w2) about cy (w2 <= 0: none). The footprint of a ball on a
    row i: w2 = r^2 - (x0 + i res - cx)^2, and a cell j of it lies at w2 - (y0 + j res - cy)^2 > 0."""
    if w2 <= 0.0:
        return 0, 0
    half = math.sqrt(w2)
    return max(0, int(np.ceil((cy - half - y0) / res))), min(ny, int(np.floor((cy + half - y0) / res)) + 1)


@njit(cache=True, inline="always")
def column_weight(top: float, zb: float, rho: float, z_in: float, t_cort: float, rho_canc: float, t_in: float,
                  rho_soft: float) -> float:
    """The weight (m of cortical-equivalent bone) of one column of the skull from zb up to top (m, z
    of I; the bone surface at z = 0; none where zb >= top): the outer cortical table down to -t_cort
    and the inner one t_in above the inner surface z_in count rho, the diploe between them rho
    rho_canc, the soft tissue below z_in rho_soft (the two tables overlap where the skull is thinner
    than both). Without branches, so that a row of columns compiles to vector instructions."""
    soft = max(min(top, z_in) - zb, 0.0)
    lo = max(zb, z_in)
    diploe = max(min(top, -t_cort) - max(lo, z_in + t_in), 0.0)
    return rho_soft * soft + rho * (max(top - lo, 0.0) - (1.0 - rho_canc) * diploe)


@njit(cache=True, fastmath=EXACT_FASTMATH, inline="always")
def _reaches(top: float, cz: float, s: float) -> bool:
    """Whether a column with its top at ``top`` (m) reaches above a ball's lower surface cz - sqrt(s)
    inside the ball's chord (s > 0), decided without the square root: most columns a ball covers in
    a milled cavity end below it."""
    d = cz - top
    return s > 0.0 and (d <= 0.0 or s > d * d)


@njit(cache=True, fastmath=EXACT_FASTMATH, inline="always")
def _above(top: float, cz: float, s: float) -> float:
    """The height (m) of a column with its top at ``top`` above a ball's lower surface cz - sqrt(s)
    (0 where it ends below it, or outside the ball's chord: s <= 0)."""
    return max(top - (cz - math.sqrt(s)), 0.0) if _reaches(top, cz, s) else 0.0


@njit(cache=True, fastmath=EXACT_FASTMATH, inline="always")
def _cell_removal(hr: np.ndarray, rr: np.ndarray, zr: np.ndarray, j: int, y0: float, res: float, cy: float, cz: float,
                  w2: float, weighted: bool, t_cort: float, rho_canc: float, t_in: float, rho_soft: float) -> float:
    """What a ball's chord of half-width sqrt(w2) removes from cell j of the row hr, per unit of area:
    the column's height above the ball (m), or with ``weighted`` its weight by the skull's structure
    (``column_weight``, the density row rr and the inner-surface row zr); 0 outside the chord."""
    y = y0 + res * j - cy
    s = w2 - y * y
    top = hr[j]
    if not weighted:
        return _above(top, cz, s)
    if not _reaches(top, cz, s):
        return 0.0
    return column_weight(top, cz - math.sqrt(s), rr[j], zr[j], t_cort, rho_canc, t_in, rho_soft)


@njit(cache=True, fastmath=EXACT_FASTMATH, inline="always")
def _row_removal(hr: np.ndarray, rr: np.ndarray, zr: np.ndarray, j0: int, j1: int, y0: float, res: float, cy: float,
                 cz: float, w2: float, weighted: bool, t_cort: float, rho_canc: float, t_in: float, rho_soft: float) -> float:
    """``_cell_removal`` summed over the cells j0..j1 of a row, in four partial sums (cells j, j+1,
    j+2, j+3 of each group of four, the remainder in the first) added pairwise at the end: four
    additions that do not wait on each other, in an order the code fixes (EXACT_FASTMATH: the
    compiler may not reorder a sum)."""
    a0 = a1 = a2 = a3 = 0.0
    j = j0
    while j + 4 <= j1:
        a0 += _cell_removal(hr, rr, zr, j, y0, res, cy, cz, w2, weighted, t_cort, rho_canc, t_in, rho_soft)
        a1 += _cell_removal(hr, rr, zr, j + 1, y0, res, cy, cz, w2, weighted, t_cort, rho_canc, t_in, rho_soft)
        a2 += _cell_removal(hr, rr, zr, j + 2, y0, res, cy, cz, w2, weighted, t_cort, rho_canc, t_in, rho_soft)
        a3 += _cell_removal(hr, rr, zr, j + 3, y0, res, cy, cz, w2, weighted, t_cort, rho_canc, t_in, rho_soft)
        j += 4
    while j < j1:
        a0 += _cell_removal(hr, rr, zr, j, y0, res, cy, cz, w2, weighted, t_cort, rho_canc, t_in, rho_soft)
        j += 1
    return (a0 + a1) + (a2 + a3)


@njit(cache=True, fastmath=EXACT_FASTMATH, inline="always")
def _row_cut(hr: np.ndarray, j0: int, j1: int, y0: float, res: float, cy: float, cz: float, w2: float) -> None:
    """Lower the row hr (cells j0..j1) to the ball's chord of half-width sqrt(w2) (a vectorised loop
    of selects)."""
    for j in range(j0, j1):
        y = y0 + res * j - cy
        s = w2 - y * y
        zb = cz - math.sqrt(max(s, 0.0))
        hr[j] = min(hr[j], zb) if s > 0.0 else hr[j]


@njit(cache=True, fastmath=EXACT_FASTMATH)
def ball_lower(h: np.ndarray, x0: float, y0: float, res: float, cx: float, cy: float, cz: float, r: float) -> None:
    """Lower the height map h under a ball of radius r (m) at (cx, cy, cz): ``ball_cut``'s commit
    without its volume."""
    if cz - r >= 0.0:
        return
    nx, ny = h.shape
    i0, i1, _, _ = ball_cells(nx, ny, x0, y0, res, cx, cy, r)
    r2 = r * r
    for i in range(i0, i1):
        x = x0 + res * i - cx
        w2 = r2 - x * x
        j0, j1 = chord(ny, y0, res, cy, w2)
        _row_cut(h[i], j0, j1, y0, res, cy, cz, w2)


@njit(cache=True, fastmath=EXACT_FASTMATH)
def ball_removal(h: np.ndarray, rho: np.ndarray, zin: np.ndarray, x0: float, y0: float, res: float, cx: float, cy: float,
                 cz: float, r: float, commit: bool, weighted: bool, t_cort: float, rho_canc: float, t_in: float,
                 rho_soft: float) -> float:
    """What a ball of radius r (m) at (cx, cy, cz) removes from the height map h: its volume (m^3),
    or with ``weighted`` the stock's weight of it (``column_weight``: a skull of varying density
    rho[i, j] with its inner surface at zin[i, j]); lowers h when ``commit``. The ball's footprint row
    by row (``chord``), each row one vectorised loop."""
    if cz - r >= 0.0:
        return 0.0
    nx, ny = h.shape
    i0, i1, _, _ = ball_cells(nx, ny, x0, y0, res, cx, cy, r)
    r2 = r * r
    removed = 0.0
    for i in range(i0, i1):
        x = x0 + res * i - cx
        w2 = r2 - x * x
        j0, j1 = chord(ny, y0, res, cy, w2)
        removed += _row_removal(h[i], rho[i], zin[i], j0, j1, y0, res, cy, cz, w2, weighted, t_cort, rho_canc, t_in, rho_soft)
        if commit:
            _row_cut(h[i], j0, j1, y0, res, cy, cz, w2)
    return removed * res * res


@njit(cache=True, inline="always")
def chord4(ny: int, y0: float, res: float, ay: float, by: float, cy: float, dy: float, wa: float, wb: float, wc: float,
           wd: float):
    """The cells [j0, j1) of a row that any of four discs reaches (``chord`` of each: centres at y = ay..dy,
    half-widths squared wa..wd); (ny, 0) where none does."""
    j0, j1 = ny, 0
    for w, yc in ((wa, ay), (wb, by), (wc, cy), (wd, dy)):
        k0, k1 = chord(ny, y0, res, yc, w)
        if k1 > k0:
            j0, j1 = min(j0, k0), max(j1, k1)
    return j0, j1


@njit(cache=True, fastmath=EXACT_FASTMATH)
def ball_removals4(h: np.ndarray, rho: np.ndarray, zin: np.ndarray, x0: float, y0: float, res: float, C: np.ndarray, r: float,
                   weighted: bool, t_cort: float, rho_canc: float, t_in: float, rho_soft: float):
    """``ball_removal`` (no commit) of four balls of radius r at the rows of C (4, 3; m), in one pass
    over the union of their footprints: a period's probes lie within a cell of each other, and each
    cell is read once for the four (40 % less time than four passes). Returns the four removals."""
    nx, ny = h.shape
    ax, ay, az, bx, by, bz = C[0, 0], C[0, 1], C[0, 2], C[1, 0], C[1, 1], C[1, 2]
    cx, cy, cz, dx, dy, dz = C[2, 0], C[2, 1], C[2, 2], C[3, 0], C[3, 1], C[3, 2]
    if min(az, bz, cz, dz) - r >= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    i0, _, _, _ = ball_cells(nx, ny, x0, y0, res, min(ax, bx, cx, dx), ay, r)
    _, i1, _, _ = ball_cells(nx, ny, x0, y0, res, max(ax, bx, cx, dx), ay, r)
    r2 = r * r
    va = vb = vc = vd = 0.0
    for i in range(i0, i1):
        x = x0 + res * i
        wa, wb, wc, wd = r2 - (x - ax) ** 2, r2 - (x - bx) ** 2, r2 - (x - cx) ** 2, r2 - (x - dx) ** 2
        j0, j1 = chord4(ny, y0, res, ay, by, cy, dy, wa, wb, wc, wd)
        sa_, sb_, sc_, sd_ = _row4(h[i], rho[i], zin[i], j0, j1, y0, res, ay, by, cy, dy, az, bz, cz, dz, wa, wb, wc, wd,
                                   weighted, t_cort, rho_canc, t_in, rho_soft)
        va, vb, vc, vd = va + sa_, vb + sb_, vc + sc_, vd + sd_
    s = res * res
    return va * s, vb * s, vc * s, vd * s


# ------------------------------------------------ compiled, skipping the stock a ball cannot reach
# A tile grid beside the height map: the highest surface of each TILE x TILE block of cells (an upper
# bound: it stays one while the map is only lowered). A block whose highest cell lies below the
# lowest the ball's surface can be over it holds nothing the ball removes, and is not visited; the
# blocks it does reach are visited row by row in runs as long as the ball's chord allows (vector
# loops as before). Results equal the plain kernels' up to the order of the sums.
TILE = 4
TILE_SHIFT = 2
_TILE_MARGIN = 1e-9  # m: a block within a nanometre of the ball is visited (rounding of the bound)


@njit(cache=True)
def tile_max(h: np.ndarray) -> np.ndarray:
    """The tile grid of h: the highest cell of each TILE x TILE block (m)."""
    nx, ny = h.shape
    tm = np.full(((nx + TILE - 1) >> TILE_SHIFT, (ny + TILE - 1) >> TILE_SHIFT), -np.inf)
    for i in range(nx):
        for j in range(ny):
            a, b = i >> TILE_SHIFT, j >> TILE_SHIFT
            if h[i, j] > tm[a, b]:
                tm[a, b] = h[i, j]
    return tm


@njit(cache=True, inline="always")
def tile_refresh(h: np.ndarray, tm: np.ndarray, a: int, b: int) -> None:
    nx, ny = h.shape
    top = -np.inf
    for i in range(a << TILE_SHIFT, min(nx, (a + 1) << TILE_SHIFT)):
        for j in range(b << TILE_SHIFT, min(ny, (b + 1) << TILE_SHIFT)):
            top = max(top, h[i, j])
    tm[a, b] = top


@njit(cache=True, inline="always")
def live_tiles(tm: np.ndarray, a: int, b0: int, b1: int, x0: float, y0: float, res: float, xa: float, xb: float, ya: float,
                yb: float, zmin: float, r2: float, live: np.ndarray) -> bool:
    """live[b - b0] for the blocks (a, b0..b1) of tile row a: may a ball of radius sqrt(r2) centred
    anywhere in [xa, xb] x [ya, yb] at heights >= zmin remove anything there? Whether any may."""
    span = (TILE - 1) * res
    xl = x0 + res * (a << TILE_SHIFT)
    dx = max(0.0, xl - xb, xa - (xl + span))
    any_live = False
    for b in range(b0, b1):
        yl = y0 + res * (b << TILE_SHIFT)
        dy = max(0.0, yl - yb, ya - (yl + span))
        s = r2 - dx * dx - dy * dy
        ok = s > 0.0 and tm[a, b] > zmin - math.sqrt(max(s, 0.0)) - _TILE_MARGIN
        live[b - b0] = ok
        any_live = any_live or ok
    return any_live


@njit(cache=True, inline="always")
def shadowed(a: int, b: int, x0: float, y0: float, res: float, px: float, py: float, pz: float, qx: float, qy: float,
             qz: float, r: float) -> bool:
    """Is block (a, b) in the shadow of the ball last cut at (px, py, pz), for a ball of the same
    radius r at (qx, qy, qz)? Cutting at p left every cell c of p's footprint at or below p's lower
    surface z_p(c); where, over the whole block, q's lower surface lies above p's (by more than a
    picometre), q removes nothing there. The point X = (c, z_p(c)) of sphere p lies outside sphere q
    exactly where (X - p).n <= |n|^2 / 2 (n = q - p); bounding that over the block's corners (and
    X below q's centre, which holds on the footprint of radius sqrt(r^2 - n_z^2) when q is lower)
    makes the test conservative. The trailing half of a ball that moves on is shadowed."""
    span = (TILE - 1) * res
    xl, yl = x0 + res * (a << TILE_SHIFT) - px, y0 + res * (b << TILE_SHIFT) - py  # the block's near corner, from p
    xh, yh = xl + span, yl + span
    fx, fy = max(xl * xl, xh * xh), max(yl * yl, yh * yh)
    far2 = fx + fy  # the block's farthest point from p, squared
    nx, ny, nz = qx - px, qy - py, qz - pz
    reach = r * r - (nz * nz if nz < 0.0 else 0.0)
    if math.sqrt(far2) >= math.sqrt(max(reach, 0.0)) - 1e-9:  # not all of it on p's footprint (with a margin)
        return False
    lin = max(xl * nx, xh * nx) + max(yl * ny, yh * ny)  # max over the block of (c - p).n_xy
    if nz >= 0.0:
        lin -= math.sqrt(r * r - far2) * nz
    else:
        dx, dy = max(xl, 0.0, -xh), max(yl, 0.0, -yh)  # the block's nearest point, from p
        lin -= math.sqrt(max(r * r - dx * dx - dy * dy, 0.0)) * nz
    return lin <= 0.5 * (nx * nx + ny * ny + nz * nz) - 1.5e-12 * r


@njit(cache=True, inline="always")
def drop_shadowed(live: np.ndarray, a: int, b0: int, b1: int, x0: float, y0: float, res: float, px: float, py: float,
                  pz: float, qx: float, qy: float, qz: float, r: float) -> bool:
    """Mark the live blocks b0..b1 of block row a that lie in the shadow of the ball before
    (``shadowed``) as not live; whether any is still live."""
    any_live = False
    for b in range(b0, b1):
        if live[b - b0] and shadowed(a, b, x0, y0, res, px, py, pz, qx, qy, qz, r):
            live[b - b0] = False
        any_live = any_live or live[b - b0]
    return any_live


@njit(cache=True, inline="always")
def tile_runs(j0: int, j1: int, live: np.ndarray, b0: int, runs: np.ndarray) -> int:
    """The runs [runs[k, 0], runs[k, 1]) of cells j0..j1 of a row that lie in live blocks; how many."""
    n, j = 0, j0
    while j < j1:
        b = j >> TILE_SHIFT
        if not live[b - b0]:
            j = (b + 1) << TILE_SHIFT
            continue
        e = (b + 1) << TILE_SHIFT
        while e < j1 and live[(e >> TILE_SHIFT) - b0]:
            e += TILE
        runs[n, 0], runs[n, 1] = j, min(e, j1)
        n += 1
        j = e
    return n


@njit(cache=True, fastmath=EXACT_FASTMATH)
def tiled_removal(h: np.ndarray, tm: np.ndarray, rho: np.ndarray, zin: np.ndarray, x0: float, y0: float, res: float, cx: float,
                  cy: float, cz: float, r: float, commit: bool, weighted: bool, t_cort: float, rho_canc: float, t_in: float,
                  rho_soft: float, measure: bool = True, px: float = 0.0, py: float = 0.0, pz: float = 0.0,
                  after: bool = False) -> float:
    """``ball_removal`` visiting only the blocks of the tile grid tm (``tile_max`` of h) the ball can
    reach; with ``commit`` h is lowered and tm kept up to date; ``measure`` False: only that (0.0).
    ``after``: h was cut by a ball of radius r at (px, py, pz) since it was last raised (the ball
    before on a path); the blocks in its shadow (``shadowed``) are not visited either."""
    if cz - r >= 0.0:
        return 0.0
    nx, ny = h.shape
    i0, i1, jA, jB = ball_cells(nx, ny, x0, y0, res, cx, cy, r)
    if i1 <= i0 or jB <= jA:
        return 0.0
    b0, b1 = jA >> TILE_SHIFT, ((jB - 1) >> TILE_SHIFT) + 1
    live = np.empty(b1 - b0, np.bool_)
    runs = np.empty((b1 - b0 + 1, 2), np.int64)
    r2 = r * r
    removed = 0.0
    for a in range(i0 >> TILE_SHIFT, ((i1 - 1) >> TILE_SHIFT) + 1):
        if not live_tiles(tm, a, b0, b1, x0, y0, res, cx, cx, cy, cy, cz, r2, live):
            continue
        if after and not drop_shadowed(live, a, b0, b1, x0, y0, res, px, py, pz, cx, cy, cz, r):
            continue
        for i in range(max(i0, a << TILE_SHIFT), min(i1, (a + 1) << TILE_SHIFT)):
            x = x0 + res * i - cx
            w2 = r2 - x * x
            j0, j1 = chord(ny, y0, res, cy, w2)
            for k in range(tile_runs(j0, j1, live, b0, runs)):
                ja, jb = runs[k, 0], runs[k, 1]
                if measure:
                    removed += _row_removal(h[i], rho[i], zin[i], ja, jb, y0, res, cy, cz, w2, weighted, t_cort, rho_canc,
                                            t_in, rho_soft)
                if commit:
                    _row_cut(h[i], ja, jb, y0, res, cy, cz, w2)
        if commit:
            for b in range(b0, b1):
                if live[b - b0]:
                    tile_refresh(h, tm, a, b)
    return removed * res * res


@njit(cache=True)
def tiled_lower(h: np.ndarray, tm: np.ndarray, x0: float, y0: float, res: float, cx: float, cy: float, cz: float,
                r: float, px: float = 0.0, py: float = 0.0, pz: float = 0.0, after: bool = False) -> None:
    """``ball_lower`` on the blocks the ball reaches (``tiled_removal``'s commit without its volume;
    ``after``: h cut by the ball at (px, py, pz) last, whose shadow is skipped). Lowering is a
    minimum per cell: the result does not depend on which blocks that change nothing are visited."""
    tiled_removal(h, tm, _UNIFORM, _UNIFORM, x0, y0, res, cx, cy, cz, r, True, False, 0.0, 1.0, 0.0, 1.0, False, px, py, pz,
                  after)


@njit(cache=True, fastmath=EXACT_FASTMATH, inline="always")
def _row4(hr: np.ndarray, rr: np.ndarray, zr: np.ndarray, ja: int, jb: int, y0: float, res: float, ay: float, by: float,
          cy: float, dy: float, az: float, bz: float, cz: float, dz: float, wa: float, wb: float, wc: float, wd: float,
          weighted: bool, t_cort: float, rho_canc: float, t_in: float, rho_soft: float):
    """The four balls' removals from cells ja..jb of one row (``ball_removals4``'s inner loop)."""
    sa_ = sb_ = sc_ = sd_ = 0.0
    for j in range(ja, jb):
        sa_ += _cell_removal(hr, rr, zr, j, y0, res, ay, az, wa, weighted, t_cort, rho_canc, t_in, rho_soft)
        sb_ += _cell_removal(hr, rr, zr, j, y0, res, by, bz, wb, weighted, t_cort, rho_canc, t_in, rho_soft)
        sc_ += _cell_removal(hr, rr, zr, j, y0, res, cy, cz, wc, weighted, t_cort, rho_canc, t_in, rho_soft)
        sd_ += _cell_removal(hr, rr, zr, j, y0, res, dy, dz, wd, weighted, t_cort, rho_canc, t_in, rho_soft)
    return sa_, sb_, sc_, sd_


@njit(cache=True, fastmath=EXACT_FASTMATH)
def tiled_removals4(h: np.ndarray, tm: np.ndarray, rho: np.ndarray, zin: np.ndarray, x0: float, y0: float, res: float,
                    C: np.ndarray, r: float, weighted: bool, t_cort: float, rho_canc: float, t_in: float, rho_soft: float):
    """``ball_removals4`` visiting only the blocks of tm (``tile_max`` of h) one of the balls can reach."""
    nx, ny = h.shape
    ax, ay, az, bx, by, bz = C[0, 0], C[0, 1], C[0, 2], C[1, 0], C[1, 1], C[1, 2]
    cx, cy, cz, dx, dy, dz = C[2, 0], C[2, 1], C[2, 2], C[3, 0], C[3, 1], C[3, 2]
    zmin = min(az, bz, cz, dz)
    if zmin - r >= 0.0:
        return 0.0, 0.0, 0.0, 0.0
    xa, xb, ya, yb = min(ax, bx, cx, dx), max(ax, bx, cx, dx), min(ay, by, cy, dy), max(ay, by, cy, dy)
    i0, _, jA, _ = ball_cells(nx, ny, x0, y0, res, xa, ya, r)
    _, i1, _, jB = ball_cells(nx, ny, x0, y0, res, xb, yb, r)
    if i1 <= i0 or jB <= jA:
        return 0.0, 0.0, 0.0, 0.0
    b0, b1 = jA >> TILE_SHIFT, ((jB - 1) >> TILE_SHIFT) + 1
    live = np.empty(b1 - b0, np.bool_)
    runs = np.empty((b1 - b0 + 1, 2), np.int64)
    r2 = r * r
    va = vb = vc = vd = 0.0
    for a in range(i0 >> TILE_SHIFT, ((i1 - 1) >> TILE_SHIFT) + 1):
        if not live_tiles(tm, a, b0, b1, x0, y0, res, xa, xb, ya, yb, zmin, r2, live):
            continue
        for i in range(max(i0, a << TILE_SHIFT), min(i1, (a + 1) << TILE_SHIFT)):
            x = x0 + res * i
            wa, wb, wc, wd = r2 - (x - ax) ** 2, r2 - (x - bx) ** 2, r2 - (x - cx) ** 2, r2 - (x - dx) ** 2
            j0, j1 = chord4(ny, y0, res, ay, by, cy, dy, wa, wb, wc, wd)
            hr, rr, zr = h[i], rho[i], zin[i]
            for k in range(tile_runs(j0, j1, live, b0, runs)):
                sa_, sb_, sc_, sd_ = _row4(hr, rr, zr, runs[k, 0], runs[k, 1], y0, res, ay, by, cy, dy, az, bz, cz, dz, wa, wb,
                                           wc, wd, weighted, t_cort, rho_canc, t_in, rho_soft)
                va, vb, vc, vd = va + sa_, vb + sb_, vc + sc_, vd + sd_
    s = res * res
    return va * s, vb * s, vc * s, vd * s


@njit(cache=True)
def ball_cut(h: np.ndarray, x0: float, y0: float, res: float, cx: float, cy: float, cz: float, r: float,
             commit: bool) -> float:
    """Volume (m^3) a ball of radius r (m) centred at (cx, cy, cz) removes from the height map h
    (cell (i, j) at x0 + i res, y0 + j res; surface heights in m); lowers h there when ``commit``."""
    return ball_removal(h, _UNIFORM, _UNIFORM, x0, y0, res, cx, cy, cz, r, commit, False, 0.0, 1.0, 0.0, 1.0)


_UNIFORM = np.ones((1, 1))  # ball_cut's density and inner-surface grids: unread (not weighted)


@njit(cache=True)
def ball_path(h: np.ndarray, x0: float, y0: float, res: float, centres: np.ndarray, r: float) -> np.ndarray:
    """``ball_cut`` (committed) at each of the consecutive centres (n, 3; m); the volume (m^3) each removed."""
    out = np.empty(centres.shape[0])
    tm = tile_max(h)  # consecutive balls overlap: most of each one's footprint is cut already
    for k in range(centres.shape[0]):
        out[k] = tiled_removal(h, tm, _UNIFORM, _UNIFORM, x0, y0, res, centres[k, 0], centres[k, 1], centres[k, 2], r, True,
                               False, 0.0, 1.0, 0.0, 1.0)
    return out


@njit(cache=True)
def ball_path_lower(h: np.ndarray, x0: float, y0: float, res: float, centres: np.ndarray, r: float) -> None:
    """``ball_path``'s cut without its volumes: each ball skips the shadow of the one before it
    (``tiled_lower``)."""
    tm = tile_max(h)
    for k in range(centres.shape[0]):
        c, p = centres[k], centres[max(k - 1, 0)]
        tiled_lower(h, tm, x0, y0, res, c[0], c[1], c[2], r, p[0], p[1], p[2], k > 0)


@warms_up
def _warm_up() -> None:
    z = np.zeros((4, 4))
    ball_cut(z, 0.0, 0.0, 1e-4, 1e-4, 1e-4, 0.0, 2e-4, False)
    ball_path(z, 0.0, 0.0, 1e-4, np.zeros((1, 3)), 2e-4)
    ball_lower(z, 0.0, 0.0, 1e-4, 1e-4, 1e-4, 0.0, 2e-4)
    for w in (False, True):
        ball_removal(z, z + 1.0, z - 1.0, 0.0, 0.0, 1e-4, 1e-4, 1e-4, 0.0, 2e-4, False, w, 1e-3, 0.5, 1e-3, 0.02)
        ball_removals4(z, z + 1.0, z - 1.0, 0.0, 0.0, 1e-4, np.zeros((4, 3)), 2e-4, w, 1e-3, 0.5, 1e-3, 0.02)
        tm = tile_max(z)
        tiled_removal(z, tm, z + 1.0, z - 1.0, 0.0, 0.0, 1e-4, 1e-4, 1e-4, 0.0, 2e-4, False, w, 1e-3, 0.5, 1e-3, 0.02)
        tiled_removals4(z, tm, z + 1.0, z - 1.0, 0.0, 0.0, 1e-4, np.zeros((4, 3)), 2e-4, w, 1e-3, 0.5, 1e-3, 0.02)
    tiled_lower(z, tile_max(z), 0.0, 0.0, 1e-4, 1e-4, 1e-4, 0.0, 2e-4)
