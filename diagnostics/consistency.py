"""Cross-view depth agreement: the end-to-end test of the camera contract (docs/design.md, camera contract rule 5).

Back-project one view's targets (ray * z, z) to world points with its c2w, project them into another
view of the same frame with that view's K and c2w, and compare with that view's own depth. Where
both see the same surface the depths agree; a point that lands *nearer* than the other camera's
surface would be floating in free space, which no correct calibration produces (a point farther
away is merely occluded).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cache_schemas.camera import project
from cache_schemas.format import LOG_Z, RAY_X, RAY_Y


@dataclass(frozen=True)
class Agreement:
    points: int  # points of view a that land inside view b with valid depth there
    agree: float  # fraction with |z_b - depth_b| / depth_b < rel_tol
    nearer: float  # fraction nearer than view b's surface by more than rel_tol (free-space violations)

    # Thresholds measured on the analytic test scene: correct conventions give agree 0.70-0.79 and
    # nearer <= 0.022 (nearest-neighbour depth at depth edges and grazing planes costs the rest);
    # each single missing flip or K update gives nearer >= 0.12 or agree <= 0.05.
    MIN_AGREE = 0.6
    MAX_NEARER = 0.03

    @property
    def consistent(self) -> bool:
        return self.points > 0 and self.agree >= self.MIN_AGREE and self.nearer <= self.MAX_NEARER


def cross_view_agreement(
    targets_a: np.ndarray,
    gate_a: np.ndarray,
    c2w_a: np.ndarray,
    targets_b: np.ndarray,
    gate_b: np.ndarray,
    K_b: np.ndarray,
    c2w_b: np.ndarray,
    rel_tol: float = 0.02,
) -> Agreement:
    """targets_*: (4, H, W) in cache channel order with metric log z; gate_*: (H, W) bool."""
    z_a = np.exp(targets_a[LOG_Z].astype(np.float64))
    cam = np.stack([targets_a[RAY_X] * z_a, targets_a[RAY_Y] * z_a, z_a], -1)[gate_a]
    world = cam @ np.asarray(c2w_a, np.float64)[:3, :3].T + np.asarray(c2w_a, np.float64)[:3, 3]
    uv, z = project(K_b, c2w_b, world)
    h, w = gate_b.shape
    col, row = np.floor(uv[:, 0]).astype(np.int64, copy=False), np.floor(uv[:, 1]).astype(np.int64, copy=False)
    inside = (z > 0) & (col >= 0) & (col < w) & (row >= 0) & (row < h)
    col, row, z = col[inside], row[inside], z[inside]
    seen = gate_b[row, col]
    depth_b = np.exp(targets_b[LOG_Z].astype(np.float64))[row[seen], col[seen]]
    z = z[seen]
    if z.size == 0:
        return Agreement(points=0, agree=0.0, nearer=0.0)
    rel = (z - depth_b) / depth_b
    return Agreement(points=int(z.size), agree=float(np.mean(np.abs(rel) < rel_tol)), nearer=float(np.mean(rel < -rel_tol)))
