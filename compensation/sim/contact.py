"""The simulated burr's contact with the stock, one controller period at a time (compiled, numba).

The quasi-static compliant arm and the cutting force solved together each period: the feed
direction the burr really steps along, the force it ends the period with (docs/MILLING.md). Used by
the simulated cell (``sim.cell.MillingForce``) only: this is the simulated world's truth.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ronaf.models.footprint import ball_removal, tile_max, tiled_lower, tiled_removal, tiled_removals4
from ronaf.models.jit import njit, warms_up
from ronaf.models.poses import mtv, mv


class ContactMaterial(NamedTuple):
    """The cutting constants the contact kernels use: specific force k_c (N/m^2 at v_ref), reference
    speed v_ref (m/s), speed exponent, axial ratio k_axial, edge force k_edge (N/m), the force scale
    of the simulated world, the burr radius (m) and the creep speed v_creep (m/s); the wall-normal
    (radial) force on side engagement over the feed force ``k_radial``; the bone's structure: with
    ``layered`` (1.0) the engagement is weighted by the density (``models.milling.column_weight``):
    1 in the outer cortical table down to ``t_cort`` (m) below the surface z = 0 and in the inner
    one ``t_in`` (m) thick over the inner surface (the grid ``zin`` the kernels are given),
    ``rho_canc`` in the diploe between them, times the local density grid ``rho``; ``rho_soft``
    below the inner surface (0.0: every cell counts 1). ``climb``: the wall-normal force where the
    bone is on the climb side of the feed over where it is on the conventional side (the spindle
    turns clockwise seen from above the bone: the bone left of the feed is cut climbing);
    ``plough`` (N): the edge's ploughing and rubbing force at full engagement, against the feed at
    any feed while engaged, growing as the square root of the engagement (the edge in contact)."""

    k_c: float
    v_ref: float
    exponent: float
    k_axial: float
    k_edge: float
    scale: float
    tool_radius: float
    v_creep: float
    k_radial: float = 0.0
    layered: float = 0.0
    t_cort: float = 1.5e-3
    rho_canc: float = 1.0
    t_in: float = 1.0e-3
    rho_soft: float = 1.0
    climb: float = 1.0
    plough: float = 0.0


@njit(cache=True)
def secular_direction(Cf: np.ndarray, b: np.ndarray, u_old: np.ndarray) -> np.ndarray:
    """The unit u with b = lambda u + Cf u for some lambda >= 0 (Cf symmetric positive semidefinite,
    m; b in m): the burr's own step solved together with the deflection along it (see
    sim.cell.MillingForce._direction). u_old when the step is shorter than the deflection
    (no solution with lambda >= 0) or degenerate."""
    return _secular(Cf, b, u_old)[0]


@njit(cache=True)
def eigh3(A: np.ndarray):
    """(w (3,), Q (3, 3)): the eigenvalues and orthonormal eigenvectors (columns) of a symmetric 3x3,
    by cyclic Jacobi rotations to convergence (scalar arithmetic: no allocation in the loop)."""
    a00, a01, a02, a11, a12, a22 = A[0, 0], 0.5 * (A[0, 1] + A[1, 0]), 0.5 * (A[0, 2] + A[2, 0]), A[1, 1], \
        0.5 * (A[1, 2] + A[2, 1]), A[2, 2]
    Q = np.eye(3)
    scale = abs(a00) + abs(a11) + abs(a22) + 1e-300
    for _ in range(32):
        off = abs(a01) + abs(a02) + abs(a12)
        if off <= 1e-15 * scale:
            break
        for p, q in ((0, 1), (0, 2), (1, 2)):
            if p == 0 and q == 1:
                apq, app, aqq = a01, a00, a11
            elif p == 0:
                apq, app, aqq = a02, a00, a22
            else:
                apq, app, aqq = a12, a11, a22
            if abs(apq) <= 1e-300:
                continue
            theta = (aqq - app) / (2.0 * apq)
            t = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
            c = 1.0 / math.sqrt(t * t + 1.0)
            sn = t * c
            # the rotation in the (p, q) plane zeroes a_pq
            if p == 0 and q == 1:
                a02, a12 = c * a02 - sn * a12, sn * a02 + c * a12
                a00, a11, a01 = app - t * apq, aqq + t * apq, 0.0
            elif p == 0:
                a01, a12 = c * a01 - sn * a12, sn * a01 + c * a12
                a00, a22, a02 = app - t * apq, aqq + t * apq, 0.0
            else:
                a01, a02 = c * a01 - sn * a02, sn * a01 + c * a02
                a11, a22, a12 = app - t * apq, aqq + t * apq, 0.0
            for k in range(3):
                qp, qq = Q[k, p], Q[k, q]
                Q[k, p], Q[k, q] = c * qp - sn * qq, sn * qp + c * qq
    w = np.empty(3)
    w[0], w[1], w[2] = a00, a11, a22
    return w, Q


@njit(cache=True)
def _secular(Cf: np.ndarray, b: np.ndarray, u_old: np.ndarray):
    """(u, s2): secular_direction's u, and s2 = |Cf^-1 b|^2, which is at most 1 where there is no
    solution with lambda >= 0 (Cf = f C: at the force f sqrt(s2) the solution is lambda = 0, the burr
    at rest against the stock)."""
    w, Q = eigh3(Cf)
    w0, w1, w2 = max(w[0], 1e-12), max(w[1], 1e-12), max(w[2], 1e-12)  # m: a direction without compliance
    bq = mtv(Q, b)
    b0, b1, b2 = bq[0], bq[1], bq[2]
    s2 = (b0 / w0) ** 2 + (b1 / w1) ** 2 + (b2 / w2) ** 2
    if s2 <= 1.0:
        return u_old, s2
    # |r(l)| = 1 with r = (l + w)^-1 bq: Newton on psi(l) = 1/|r(l)| - 1, which is increasing, concave
    # and nearly linear in l (the secular-equation form of trust-region solvers), from l = 0 where
    # psi < 0: monotone, no overshoot, a few steps even when an eigenvalue is tiny (Newton on
    # |r|^2 - 1 instead grows l by only ~1.5x per step there)
    lam = 0.0
    for _ in range(60):
        r0, r1, r2 = b0 / (lam + w0), b1 / (lam + w1), b2 / (lam + w2)
        n2 = r0 * r0 + r1 * r1 + r2 * r2
        nr = math.sqrt(n2)
        if nr - 1.0 < 1e-12:
            break
        lam += (nr - 1.0) * n2 / (r0 * r0 / (lam + w0) + r1 * r1 / (lam + w1) + r2 * r2 / (lam + w2))
    y = np.empty(3)
    y[0], y[1], y[2] = b0 / (lam + w0), b1 / (lam + w1), b2 / (lam + w2)
    u = mv(Q, y)
    nu = math.sqrt(u[0] * u[0] + u[1] * u[1] + u[2] * u[2])
    return (u / nu if nu > 1e-12 else u_old), s2


@njit(cache=True)
def _cut_speed(f: float, A: float, mat: np.ndarray) -> float:
    """The feed (m/s) at which a cut of cross-section A (m^2) needs the feed force f (N): the cutting
    model inverted, plus the rubbing creep. mat = (k_c, v_ref, exponent, k_axial, k_edge, scale,
    tool_radius, v_creep)."""
    k_c, v_ref, e, k_edge, s, r, v_creep = mat.k_c, mat.v_ref, mat.exponent, mat.k_edge, mat.scale, mat.tool_radius, mat.v_creep
    edge = k_edge * A / r
    cut = max(f / s - edge, 0.0) / (k_c * A)
    return v_ref * cut ** (1.0 / e) + v_creep * f / (s * (edge + k_c * A) + 1e-12)


@njit(cache=True)
def _axial_part(u: np.ndarray, k_axial: float) -> float:
    return k_axial * max(1.0 - u[2] * u[2], 0.0)


@njit(cache=True)
def _feed_force_end(u: np.ndarray, drive: np.ndarray, C: np.ndarray, has_C: bool, A: float, f_prev: float,
                    dt: float, mat: np.ndarray, rv: np.ndarray) -> float:
    """The feed-opposing force (N) at the end of the period for feed direction u, engagement A and
    the arm's drive (m), from f_prev: df/dt = (v_drive - v(f, A)) / c along u, clipped at the
    equilibrium; backing off unloads the spring."""
    if A <= 1e-12:
        return 0.0
    k_c, v_ref, e, k_axial, k_edge, s, r = mat.k_c, mat.v_ref, mat.exponent, mat.k_axial, mat.k_edge, mat.scale, mat.tool_radius
    v_drive = (drive[0] * u[0] + drive[1] * u[1] + drive[2] * u[2]) / dt
    a = _axial_part(u, k_axial)
    f_eq = s * (k_c * A * (max(v_drive, 0.0) / v_ref) ** e + k_edge * A / r)
    c = 0.0
    if has_C:
        d = np.array([-u[0] + rv[0], -u[1] + rv[1], -u[2] + a + rv[2]])
        Cd = mv(C, d)
        c = -(u[0] * Cd[0] + u[1] * Cd[1] + u[2] * Cd[2])
    if c <= 1e-9:
        return f_eq
    f_new = f_prev + dt * (v_drive - _cut_speed(f_prev, A, mat)) / c
    if v_drive < 0.0:
        return max(f_new, 0.0)
    if f_prev <= f_eq:
        return max(min(f_new, f_eq), 0.0)
    return max(max(f_new, f_eq), 0.0)


@njit(cache=True)
def _feed_direction(n: np.ndarray, p_act: np.ndarray, has_p_act: bool, C: np.ndarray, has_C: bool, f: float,
                    u_keep: np.ndarray, f_axial: float, rv: np.ndarray):
    """The burr's feed direction for the feed force f and the axial force f_axial (N, along +z) it
    ends the period with (see sim.cell.MillingForce), and the largest feed force (N) the spring
    holds without the burr stepping back against its cut: inf where the step equation has a
    solution, f |(f C)^-1 b| below f where it has none (u is then kept)."""
    if not has_p_act:
        return u_keep, np.inf
    if not has_C or f <= 0.0:
        b = n - p_act
        nb = np.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
        return (b / nb if nb > 1e-10 else u_keep), np.inf
    b = n + f_axial * C[:, 2] + f * mv(C, rv) - p_act
    u, s2 = _secular(f * 0.5 * (C + C.T), b, u_keep)
    return u, (f * np.sqrt(s2) if s2 < 1.0 else np.inf)


@njit(cache=True)
def ball_weighted(h: np.ndarray, rho: np.ndarray, zin: np.ndarray, x0: float, y0: float, res: float, cx: float, cy: float,
                  cz: float, r: float, t_cort: float, rho_canc: float, t_in: float = 1e-3, rho_soft: float = 1.0) -> float:
    """The bone a ball of radius r at (cx, cy, cz) would remove from the height map h, weighted by
    its density (m^3 of cortical-equivalent bone; ``models.milling.column_weight`` per column, with
    the density grid rho and the inner surface zin)."""
    return ball_removal(h, rho, zin, x0, y0, res, cx, cy, cz, r, False, True, t_cort, rho_canc, t_in, rho_soft)


@njit(cache=True)
def _volume(h: np.ndarray, tm: np.ndarray, rho: np.ndarray, zin: np.ndarray, x0: float, y0: float, res: float, c: np.ndarray,
            mat) -> float:
    return tiled_removal(h, tm, rho, zin, x0, y0, res, c[0], c[1], c[2], mat.tool_radius, False, mat.layered > 0.0, mat.t_cort,
                         mat.rho_canc, mat.t_in, mat.rho_soft)


@njit(cache=True)
def _probes(h: np.ndarray, tm: np.ndarray, rho: np.ndarray, zin: np.ndarray, x0: float, y0: float, res: float, p: np.ndarray,
            u: np.ndarray, probe: float, mat):
    """The stock a ball at p meets, probed in one pass over the cells (``tiled_removals4``; tm the
    height map's ``tile_max``): (the stock it removes here,
    the cross-section a step ``probe`` along u would cut (m^2), the wall-normal force per unit of
    feed force (I, dimensionless): k_radial times the imbalance of the bone either side of the feed,
    pushing the burr away from the side that holds more; zero in a slot, and for a vertical feed))."""
    nl = np.sqrt(u[0] * u[0] + u[1] * u[1])
    wl = np.array([-u[1] / nl, u[0] / nl, 0.0]) if nl >= 0.1 else np.zeros(3)  # left of the feed, horizontal
    C = np.empty((4, 3))
    for i in range(3):
        C[0, i], C[1, i], C[2, i], C[3, i] = p[i], p[i] + probe * u[i], p[i] + probe * wl[i], p[i] - probe * wl[i]
    here, ahead, left, right = tiled_removals4(h, tm, rho, zin, x0, y0, res, C, mat.tool_radius, mat.layered > 0.0, mat.t_cort,
                                              mat.rho_canc, mat.t_in, mat.rho_soft)
    rv = np.zeros(3)
    a_l, a_r = max(left - here, 0.0), max(right - here, 0.0)
    if mat.k_radial > 0.0 and nl >= 0.1 and a_l + a_r > 1e-18:
        k = -mat.k_radial * (a_l - a_r) / (a_l + a_r) * (mat.climb if a_l > a_r else 1.0)
        for i in range(3):
            rv[i] = k * wl[i]
    return here, max(ahead - here, 0.0) / probe, rv


@njit(cache=True)
def milling_period(h: np.ndarray, tm: np.ndarray, rho: np.ndarray, zin: np.ndarray, x0: float, y0: float, res: float,
                   n: np.ndarray, p: np.ndarray,
                   p_act: np.ndarray, has_p_act: bool, C: np.ndarray, has_C: bool, u_prev: np.ndarray, f_prev: float,
                   drive: np.ndarray, mat: np.ndarray, dt: float, probe: float, f_turn: float, iterations: int):
    """One period of sim.cell.MillingForce (frame I, SI): the feed direction u and the feed force f
    at its end as a fixed point (u solved with the feed and the axial force the period ends at, f
    integrated along u), the engagement A probed again when u turns by more than ~2 degrees from
    where it was last probed. The first pass starts from the forces of the period before; the later
    ones average the last two feed forces (the undamped iteration can alternate between a burr the
    axial force lifts off the stock and one that cuts). Returns (u, f, A, settled); unsettled, the
    first pass. n, p: the undeflected burr centre and where the burr is estimated to be; p_act:
    where it was last period; mat as in _cut_speed; rho the bone's density grid (ContactMaterial).
    Returns (u, f, A, settled, rv) with rv the radial force per unit of f. The stock
    here, the engagement along u_prev and the radial force are probed in one pass (``_probes``); the
    engagement is probed again along u where u turns by more than ~2 degrees from it."""
    k_axial = mat.k_axial
    here, A, rv = _probes(h, tm, rho, zin, x0, y0, res, p, u_prev, probe, mat)
    f, f_ax, u = f_prev, f_prev * _axial_part(u_prev, k_axial), u_prev
    u1, u_A = u_prev, u_prev
    f1, A1 = 0.0, 0.0
    for it in range(iterations):
        u, f_hold = _feed_direction(n, p_act, has_p_act, C, has_C, f, u, f_ax, rv)
        if f_prev > f_turn and u[0] * u_prev[0] + u[1] * u_prev[1] + u[2] * u_prev[2] < 0.5:
            u = u_prev  # a loaded burr sits against the stock: the arm backing off unloads it, not turns it
        if u[0] * u_A[0] + u[1] * u_A[1] + u[2] * u_A[2] < 0.9994:
            A, u_A = max(_volume(h, tm, rho, zin, x0, y0, res, p + probe * u, mat) - here, 0.0) / probe, u
        # a burr whose step would go back against its cut at this force is not pressing into the
        # stock: the force is at most what the spring holds with the burr at rest (lambda = 0)
        f_new = min(_feed_force_end(u, drive, C, has_C, A, f_prev, dt, mat, rv), f_hold)
        a = _axial_part(u, k_axial)
        f_ax_new = f_new * a
        if it == 0:
            u1, f1, A1 = u, f_new, A
        if abs(f_new - f) <= 1e-3 * max(f_new, 1e-3) and abs(f_ax_new - f_ax) <= 1e-3 * max(f_ax_new, 1e-3):
            return u, f_new, A, True, rv
        f = f_new if it == 0 else 0.5 * (f + f_new)
        f_ax = f * a
    return u1, f1, A1, False, rv


@njit(cache=True)
def milling_period_W(h: np.ndarray, tm: np.ndarray, rho: np.ndarray, zin: np.ndarray, x0: float, y0: float, res: float,
                     X_WI: np.ndarray, n_W: np.ndarray,
                     p_W: np.ndarray, p_act: np.ndarray, has_p_act: bool, C_W: np.ndarray, has_C: bool,
                     u_prev: np.ndarray, f_prev: float, n_last: np.ndarray, mat: np.ndarray, dt: float, probe: float,
                     f_turn: float, iterations: int):
    """``milling_period`` with the burr in W: n_W the undeflected burr centre, p_W where it is
    estimated to be, C_W the compliance in W; n_last, p_act (I) from the period before. Returns
    (F_W (N, the force on the burr in W), n_I, u, f, A, settled)."""
    n, p, C = np.empty(3), np.empty(3), np.zeros((3, 3))
    for i in range(3):  # R^T (x - o), R^T C R with R = X_WI[:3, :3], o = X_WI[:3, 3] (3x3: loops beat BLAS)
        n[i] = p[i] = 0.0
        for k in range(3):
            n[i] += X_WI[k, i] * (n_W[k] - X_WI[k, 3])
            p[i] += X_WI[k, i] * (p_W[k] - X_WI[k, 3])
    if has_C:
        for i in range(3):
            for j in range(3):
                acc = 0.0
                for k in range(3):
                    for m in range(3):
                        acc += X_WI[k, i] * C_W[k, m] * X_WI[m, j]
                C[i, j] = acc
    u, f, A, settled, rv = milling_period(h, tm, rho, zin, x0, y0, res, n, p, p_act, has_p_act, C, has_C, u_prev, f_prev,
                                          n - n_last, mat, dt, probe, f_turn, iterations)
    F = np.zeros(3)
    if A > 1e-12:
        d0, d1, d2 = (-u[0] + rv[0]) * f, (-u[1] + rv[1]) * f, (-u[2] + _axial_part(u, mat.k_axial) + rv[2]) * f
        if mat.plough > 0.0:
            fp = mat.plough * math.sqrt(min(A / (0.5 * math.pi * mat.tool_radius * mat.tool_radius), 1.0))
            d0, d1, d2 = d0 - fp * u[0], d1 - fp * u[1], d2 - fp * u[2]
        for i in range(3):
            F[i] = X_WI[i, 0] * d0 + X_WI[i, 1] * d1 + X_WI[i, 2] * d2
    return F, n, u, f, A, settled



# The burr's contact with the stock as the cell keeps it: the cutting constants (ContactMaterial's
# fields, so the kernels above read either), the period's solver settings and the implant frame in
# the patient reference's (X_DI: the stock moves with the patient), and the state carried from period
# to period (the undeflected burr centre and the actual one in I, the feed direction, the feed force,
# the engagement, the periods solved and those whose fixed point did not settle).
MILL_DTYPE = np.dtype([(k, "f8") for k in ContactMaterial._fields] + [
    ("dt", "f8"), ("probe", "f8"), ("f_turn", "f8"), ("iterations", "i8"), ("X_DI", "f8", (4, 4)),
    ("last", "f8", (3,)), ("has_last", "u1"), ("p_act", "f8", (3,)), ("has_p", "u1"), ("u", "f8", (3,)), ("f", "f8"),
    ("A", "f8"), ("periods", "i8"), ("unsettled", "i8"), ("cut_at_p", "u1")], align=True)


@njit(cache=True)
def _to_I(X_WI: np.ndarray, p_W: np.ndarray) -> np.ndarray:
    out = np.empty(3)
    for i in range(3):
        out[i] = X_WI[0, i] * (p_W[0] - X_WI[0, 3]) + X_WI[1, i] * (p_W[1] - X_WI[1, 3]) + X_WI[2, i] * (p_W[2] - X_WI[2, 3])
    return out


@njit(cache=True)
def milling_force(m, h: np.ndarray, tm: np.ndarray, rho: np.ndarray, zin: np.ndarray, x0: float, y0: float,
                  res: float, X_WI: np.ndarray,
                  n_W: np.ndarray, p_W: np.ndarray, C_W: np.ndarray, has_C: bool) -> np.ndarray:
    """The true cutting force (N, W) of one period (sim.cell.MillingForce): n_W the undeflected burr
    centre, p_W where it is estimated to be, C_W the arm's compliance (m/N, W), X_WI the implant frame
    this period; the contact state carried in the record m (MILL_DTYPE); tm the tile grid of the
    height map h (``models.milling.tile_max``), kept by ``milling_moved``."""
    if not m.has_last:
        m.last[:] = _to_I(X_WI, n_W)
        m.has_last = True
        return np.zeros(3)
    C = C_W if has_C else np.zeros((3, 3))
    F, n_I, u, f, A, settled = milling_period_W(h, tm, rho, zin, x0, y0, res, X_WI, n_W, p_W, m.p_act.copy(), m.has_p, C, has_C,
                                                m.u.copy(), m.f, m.last.copy(), m, m.dt, m.probe, m.f_turn, m.iterations)
    m.last[:] = n_I
    m.periods += 1
    if not settled:
        m.unsettled += 1
    m.u[:] = u
    m.f, m.A = f, A
    return F


@njit(cache=True)
def milling_moved(m, h: np.ndarray, tm: np.ndarray, x0: float, y0: float, res: float, X_WI: np.ndarray, p_W: np.ndarray) -> None:
    """Cut the stock where the burr centre really was (W, m) this period."""
    p = _to_I(X_WI, p_W)
    # where the last cut was at p_act, its shadow is not visited (the same surface)
    tiled_lower(h, tm, x0, y0, res, p[0], p[1], p[2], m.tool_radius, m.p_act[0], m.p_act[1], m.p_act[2], bool(m.cut_at_p))
    m.p_act[:] = p
    m.has_p = True
    m.cut_at_p = True


@warms_up
def _warm_up() -> None:
    X, e3 = np.eye(4), np.array([0.0, 0.0, 1.0])
    secular_direction(1e-5 * np.eye(3), np.array([1e-3, 0.0, 0.0]), -e3)
    h = np.zeros((4, 4))
    for mat in (ContactMaterial(5e6, 3e-3, 0.6, 1.4, 1e3, 1.0, 2.25e-3, 5e-5),
                ContactMaterial(5e6, 3e-3, 0.6, 1.4, 1e3, 1.0, 2.25e-3, 5e-5, 0.3, 1.0, 1.5e-3, 0.5, 1e-3, 0.02)):
        milling_period(h, tile_max(h), np.ones_like(h), np.full_like(h, -1.0), 0.0, 0.0, 1e-4, e3, e3, e3, True,
                       1e-5 * np.eye(3), True, -e3, 1.0, e3, mat,
                       0.004, 1e-4, 1.0, 4)
        # the cell passes the burr's position as a column of its 4x4 pose (a strided view)
        milling_period_W(h, tile_max(h), np.ones_like(h), np.full_like(h, -1.0), 0.0, 0.0, 1e-4, X, X[:3, 3], e3, e3, True,
                         1e-5 * np.eye(3), True, -e3, 1.0,
                         e3, mat, 0.004, 1e-4, 1.0, 4)
