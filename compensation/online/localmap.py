"""The local map of the cut: what the cell measured while milling, entered where the burr really was.

A height map over the plan's bed in the registered implant frame I (0.1 mm cells, like the
simulated stock), initially the untouched bone surface z = 0. Every cycle the burr's corrected
centre (the encoders plus the deflection under the measured force, and the tracker's frame
correction where it is on) lowers it under the ball, and the cells it lowers keep the force met
there (|F|, N) and the material index (measured over predicted force, 1 in the bone the plan
expected; NaN where the plan predicted no cut). Cells of a breakthrough region are marked. Nothing
here reads the simulator's truth: the map is what the corrector knows.
"""

from __future__ import annotations

import io
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ronaf.models.footprint import (
    TILE_SHIFT,
    ball_cells,
    chord,
    drop_shadowed,
    live_tiles,
    tile_max,
    tile_refresh,
    tile_runs,
)
from ronaf.models.jit import njit, warms_up
from ronaf.models.milling import HeightMap

MAP_RES = 0.1e-3  # m: the map's cell


@dataclass
class LocalMap:
    """The map's grids (nx, ny) over [x0, x0 + nx res) x [y0, y0 + ny res) in I: ``surface`` (the
    milled surface, m), ``force`` (N; 0 where nothing was cut) and ``index`` of the last cut in each
    cell (NaN where none was measured), ``breach`` (cells of a breakthrough region), ``changed`` (lowered since the last
    ``take_changes``); ``tiles`` the surface's tile grid (``models.milling.tile_max``: the cut skips the
    blocks a ball cannot reach)."""

    surface: HeightMap
    force: np.ndarray
    index: np.ndarray
    breach: np.ndarray
    changed: np.ndarray
    breaches: list = field(default_factory=list)
    tiles: np.ndarray | None = None
    last: np.ndarray = field(default_factory=lambda: np.zeros(4))  # map_ball's last ball (x, y, z, r; m)

    def __post_init__(self) -> None:
        if self.tiles is None:
            self.tiles = tile_max(self.surface.h)  # (x, y, z of the ball's bottom (m, I), radius m) of each region

    @classmethod
    def over(cls, p_I: np.ndarray, r: float, res: float = MAP_RES) -> "LocalMap":
        """An empty map over the burr centres p_I (n, 3; m, I) of a ball of radius r, plus 1 mm."""
        surface = HeightMap.over(p_I, r, res)  # the simulated stock's grid over the same plan
        shape = surface.h.shape
        return cls(surface, np.zeros(shape), np.full(shape, np.nan), np.zeros(shape, bool), np.zeros(shape, bool))

    def enter(self, p_I: np.ndarray, r: float, force: float, index: float) -> int:
        """The ball of radius r (m) at p_I (m, I) cut what lies above it: lower the surface there
        and keep ``force`` (N) and ``index`` in the cells lowered. Returns how many cells were."""
        s = self.surface
        return map_ball(s.h, self.tiles, self.force, self.index, self.changed, s.x0, s.y0, s.res, float(p_I[0]), float(p_I[1]),
                        float(p_I[2]), r, force, index, self.last)

    def mark(self, p_I: np.ndarray, bottom_z: float, radius: float) -> None:
        """A breakthrough region: the cells within ``radius`` (m) of p_I's xy, with the depth
        ``bottom_z`` (m, z of I) at which the burr left bone."""
        s = self.surface
        mark_disc(self.breach, self.changed, s.x0, s.y0, s.res, float(p_I[0]), float(p_I[1]), float(radius))
        self.breaches.append((float(p_I[0]), float(p_I[1]), float(bottom_z), float(radius)))

    def take_changes(self) -> np.ndarray:
        """The cells changed since the last call as points (n, 6) float32: x, y, z (m, I), force (N),
        index, breach (0/1); and forget them."""
        i, j = np.nonzero(self.changed)
        self.changed[i, j] = False
        s = self.surface
        return np.column_stack([s.x0 + s.res * i, s.y0 + s.res * j, s.h[i, j], self.force[i, j], self.index[i, j],
                                self.breach[i, j]]).astype(np.float32)

    def arrays(self) -> dict[str, np.ndarray]:
        """The map as named arrays (map.npz): the grids, their origin and cell (m) and the regions."""
        s = self.surface
        return {"surface": s.h, "force": self.force, "index": self.index, "breach": self.breach,
                "origin": np.array([s.x0, s.y0]), "res": np.array(s.res),
                "breaches": np.array(self.breaches, float).reshape(-1, 4)}

    def save(self, path: str | Path) -> Path:
        """map.npz (compressed, atomically)."""
        return save_arrays(self.arrays(), path)


def save_arrays(arrays: dict[str, np.ndarray], path: str | Path) -> Path:
    """A map's arrays (``LocalMap.arrays``) as a compressed .npz, atomically."""
    from ronaf.models.io import atomic_write_bytes

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


def load_map(path: str | Path) -> dict[str, np.ndarray]:
    """The arrays of a map.npz (``LocalMap.arrays``)."""
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def extent_mm(m: dict[str, np.ndarray]) -> list[float]:
    """The map's grid as imshow's extent (x0, x1, y0, y1), mm."""
    (x0, y0), res, (nx, ny) = m["origin"] * 1e3, float(m["res"]) * 1e3, m["surface"].shape
    return [x0, x0 + res * nx, y0, y0 + res * ny]


def draw_map(fig, axes, m: dict[str, np.ndarray], title: str) -> None:
    """The milled depth and the material index on two axes, breakthrough regions outlined."""
    extent = extent_mm(m)
    im = axes[0].imshow(-m["surface"].T * 1e3, origin="lower", extent=extent, cmap="viridis")
    fig.colorbar(im, ax=axes[0], label="milled depth [mm]")
    im = axes[1].imshow(m["index"].T, origin="lower", extent=extent, cmap="RdYlGn", vmin=0.0, vmax=1.5)
    fig.colorbar(im, ax=axes[1], label="material index (measured / predicted force)")
    for ax, what in zip(axes, ("milled surface", "material index (red: breakthrough regions)")):
        if m["breach"].any():
            ax.contour(m["breach"].T.astype(float), levels=[0.5], colors="red", extent=extent, linewidths=1.2)
        ax.set_xlabel("x in I [mm]")
        ax.set_title(f"{title}: {what}", fontsize=9)
    axes[0].set_ylabel("y in I [mm]")


def save_map(arrays: dict[str, np.ndarray], directory: Path, title: str, log) -> None:
    """map.npz and map.png of a run's map into ``directory``; a failure (a full disk) is logged, never
    raised (it runs on a thread of its own beside the stream)."""
    try:
        save_arrays(arrays, Path(directory) / "map.npz")
        save_picture(arrays, Path(directory) / "map.png", title)
        log.info("wrote %s and map.png", Path(directory) / "map.npz")
    except Exception as e:  # noqa: BLE001 - a full disk must not take the streamer down
        log.error("could not save the map to %s: %s", directory, e)


def save_picture(m: dict[str, np.ndarray], path: str | Path, title: str = "local map") -> Path:
    """The map as a picture (PNG, atomically): ``draw_map``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ronaf.models.io import atomic_write_bytes

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    fig.subplots_adjust(left=0.06, right=0.97, bottom=0.12, top=0.92, wspace=0.25)  # fixed: a layout engine doubles the time
    draw_map(fig, axes, m, title)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())
    return Path(path)


# ---------------------------------------------------------------- compiled
@njit(cache=True, fastmath={"nsz"})  # no nnan: the index may be NaN
def map_ball(h: np.ndarray, tm: np.ndarray, force: np.ndarray, index: np.ndarray, changed: np.ndarray, x0: float, y0: float,
             res: float, cx: float, cy: float, cz: float, r: float, f: float, idx: float, last: np.ndarray) -> int:
    """Lower h under a ball of radius r at (cx, cy, cz) (m; cell (i, j) at x0 + i res, y0 + j res),
    writing f and idx into the cells lowered and flagging them in ``changed``; how many were. The
    ball's footprint row by row (``models.milling.chord``), in the blocks of the tile grid tm
    (``models.milling.tile_max`` of h, kept here) the ball can reach, each run one vectorised loop
    of selects. ``last`` (x, y, z, radius; m): the ball that lowered h last (kept here; radius 0: none
    yet): the blocks in its shadow, which it left below this ball, are not visited
    (``models.footprint.shadowed``; the result is the same)."""
    if cz - r >= 0.0:
        return 0
    nx, ny = h.shape
    i0, i1, jA, jB = ball_cells(nx, ny, x0, y0, res, cx, cy, r)
    if i1 <= i0 or jB <= jA:
        return 0
    b0, b1 = jA >> TILE_SHIFT, ((jB - 1) >> TILE_SHIFT) + 1
    live = np.empty(b1 - b0, np.bool_)
    runs = np.empty((b1 - b0 + 1, 2), np.int64)
    r2, n = r * r, 0
    after = last[3] == r
    for a in range(i0 >> TILE_SHIFT, ((i1 - 1) >> TILE_SHIFT) + 1):
        if not live_tiles(tm, a, b0, b1, x0, y0, res, cx, cx, cy, cy, cz, r2, live):
            continue
        if after and not drop_shadowed(live, a, b0, b1, x0, y0, res, last[0], last[1], last[2], cx, cy, cz, r):
            continue
        for i in range(max(i0, a << TILE_SHIFT), min(i1, (a + 1) << TILE_SHIFT)):
            dx = x0 + res * i - cx
            w2 = r2 - dx * dx
            j0, j1 = chord(ny, y0, res, cy, w2)
            hr, fr, ir, cr = h[i], force[i], index[i], changed[i]
            for k in range(tile_runs(j0, j1, live, b0, runs)):
                for j in range(runs[k, 0], runs[k, 1]):
                    dy = y0 + res * j - cy
                    s = w2 - dy * dy
                    zb = cz - np.sqrt(max(s, 0.0))
                    low = s > 0.0 and zb < hr[j]
                    hr[j] = zb if low else hr[j]
                    fr[j] = f if low else fr[j]
                    ir[j] = idx if low else ir[j]
                    cr[j] = cr[j] or low
                    n += 1 if low else 0
        for b in range(b0, b1):
            if live[b - b0]:
                tile_refresh(h, tm, a, b)
    last[0], last[1], last[2], last[3] = cx, cy, cz, r
    return n


@njit(cache=True)
def mark_disc(breach: np.ndarray, changed: np.ndarray, x0: float, y0: float, res: float, x: float, y: float,
              radius: float) -> None:
    """Mark the cells within ``radius`` (m) of (x, y) as a breakthrough region (grid as ``map_ball``'s);
    every cell of a region is flagged changed (the whole region goes out with the next update)."""
    nx, ny = breach.shape
    for i in range(nx):
        dx = x0 + res * i - x
        for j in range(ny):
            dy = y0 + res * j - y
            if dx * dx + dy * dy <= radius * radius:
                breach[i, j] = True
            if breach[i, j]:
                changed[i, j] = True


@warms_up
def _warm_up() -> None:
    z = np.zeros((4, 4))
    map_ball(z, tile_max(z), z.copy(), z.copy(), np.zeros((4, 4), np.bool_), 0.0, 0.0, 1e-4, 1e-4, 1e-4, 0.0,
             2e-4, 1.0, 1.0, np.zeros(4))
    mark_disc(np.zeros((4, 4), np.bool_), np.zeros((4, 4), np.bool_), 0.0, 0.0, 1e-4, 1e-4, 1e-4, 2e-4)
