"""The mill path: positions of the burr centre T in the implant frame I, with kind and layer."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ronaf.models.errors import RonafValueError

KINDS = ("plunge", "cut", "link", "retract")
PLUNGE, CUT, LINK, RETRACT = range(4)


@dataclass(frozen=True)
class Path:
    """A polyline of burr-centre positions p_IT (N, 3) in m; consecutive points are joined by
    straight tool motion. ``kind[i]`` (index into KINDS) describes the motion that arrives at point i
    (point 0: the start, RETRACT); ``layer[i]`` is the 0-based layer (0 = top); ``axis`` (N, 3) is the
    tool axis (+z of T) in I, unit length."""

    points: np.ndarray
    axis: np.ndarray
    kind: np.ndarray
    layer: np.ndarray

    def __post_init__(self) -> None:
        p = np.asarray(self.points, dtype=float)
        n = len(p)
        if p.ndim != 2 or p.shape[1] != 3 or n < 2:
            raise RonafValueError(f"Path.points must be (N>=2, 3), got {p.shape}")
        if not np.all(np.isfinite(p)):
            raise RonafValueError("Path.points contain NaN or inf")
        a = np.asarray(self.axis, dtype=float)
        if a.shape != (n, 3) or np.abs(np.linalg.norm(a, axis=1) - 1).max() > 1e-9:
            raise RonafValueError("Path.axis must be (N, 3) unit vectors")
        k = np.asarray(self.kind, dtype=np.int8)
        if k.shape != (n,) or k.min() < 0 or k.max() >= len(KINDS):
            raise RonafValueError("Path.kind must be (N,) indices into KINDS")
        lay = np.asarray(self.layer, dtype=np.int32)
        if lay.shape != (n,) or lay.min() < 0:
            raise RonafValueError("Path.layer must be (N,) non-negative")
        for name, v in (("points", p), ("axis", a), ("kind", k), ("layer", lay)):
            v.setflags(write=False)
            object.__setattr__(self, name, v)

    def __len__(self) -> int:
        return len(self.points)

    @property
    def n_layers(self) -> int:
        return int(self.layer.max()) + 1

    @property
    def segment_lengths(self) -> np.ndarray:
        """Length (m) of the motion arriving at each point (0 for the first)."""
        return np.concatenate([[0.0], np.linalg.norm(np.diff(self.points, axis=0), axis=1)])

    def length(self, kinds: tuple[int, ...] = (PLUNGE, CUT, LINK, RETRACT)) -> float:
        """Total length (m) of the motions of the given kinds."""
        return float(self.segment_lengths[np.isin(self.kind, kinds)].sum())

    def densify(self, step: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points sampled along the polyline at most ``step`` (m) apart, with kind and layer of the
        segment each sample lies on."""
        if step <= 0:
            raise RonafValueError("densify step must be > 0")
        pts, kinds, layers = [self.points[:1]], [self.kind[:1]], [self.layer[:1]]
        seg = self.segment_lengths
        for i in range(1, len(self)):
            n = max(1, int(np.ceil(seg[i] / step)))
            s = np.arange(1, n + 1)[:, None] / n
            pts.append(self.points[i - 1] + s * (self.points[i] - self.points[i - 1]))
            kinds.append(np.full(n, self.kind[i]))
            layers.append(np.full(n, self.layer[i]))
        return np.vstack(pts), np.concatenate(kinds), np.concatenate(layers)

    def kind_names(self) -> list[str]:
        return [KINDS[k] for k in self.kind]
