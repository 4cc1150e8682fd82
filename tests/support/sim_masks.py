"""Object silhouettes in the LIBERO simulator, for the tests that project meshes onto them."""

from __future__ import annotations

import numpy as np

from libero_sim import simulator


def mesh_objects(env) -> list[str]:
    """Objects drawn by meshes only, so their vertices are their exact rendered shape."""
    import mujoco

    model = env.sim.model._model
    return [
        name for name in env.env.objects_dict if np.all(model.geom_type[simulator.object_geom_ids(env, name)] == mujoco.mjtGeom.mjGEOM_MESH)
    ]


def isolated_silhouette(env, camera: str, name: str, size: int) -> np.ndarray:
    """(size, size) bool pinhole-upright mask of an object rendered with all else hidden."""
    model = env.sim.model._model
    keep = simulator.object_geom_ids(env, name)
    saved = model.geom_rgba.copy()
    try:
        hidden = np.ones(model.ngeom, dtype=bool)
        hidden[keep] = False
        model.geom_rgba[hidden, 3] = 0.0  # MuJoCo skips fully transparent geoms
        return np.isin(simulator.segmentation(env, camera, size), keep)
    finally:
        model.geom_rgba[:] = saved


def pixel_box(mask: np.ndarray) -> np.ndarray:
    """(x0, y0, x1, y1) of a mask in continuous coordinates: pixel j covers [j, j + 1)."""
    rows, cols = np.nonzero(mask)
    return np.array([cols.min(), rows.min(), cols.max() + 1, rows.max() + 1], dtype=np.float64)
