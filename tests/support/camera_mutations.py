"""The camera conversion with one of its updates left out (docs/design.md rule 3): each mutation
replaces one function of `cache_schemas.frames`, and the camera-contract tests (the analytic scene
and the simulator's frames) check that cross-view agreement then breaks."""

from __future__ import annotations

import numpy as np

from cache_schemas import camera
from cache_schemas.camera import ImageTransform


def _flip_without_pose_update(K, c2w, transform, width, height):
    K2, _ = camera.transform_camera(K, c2w, transform, width, height)
    return K2, np.array(c2w, dtype=np.float64)


def _flip_without_cx_update(K, c2w, transform, width, height):
    _, c2w2 = camera.transform_camera(K, c2w, transform, width, height)
    return np.array(K, dtype=np.float64), c2w2


def _flip_x_only(K, c2w, transform, width, height):  # forgets the vertical half of rot180
    fx, _ = transform.flips
    return camera.transform_camera(K, c2w, ImageTransform.from_flips(fx, False), width, height)


def _no_resize_update(K, sx, sy):
    return np.array(K, dtype=np.float64)


MUTATIONS = {
    "flip without pose update (mirrored)": ("transform_camera", _flip_without_pose_update, ImageTransform.FLIP_X),
    "flip without cx update (mirrored)": ("transform_camera", _flip_without_cx_update, ImageTransform.FLIP_X),
    "flip without cy update (rot180)": ("transform_camera", _flip_without_cx_update, ImageTransform.ROT180),
    "rot180 treated as a mirror": ("transform_camera", _flip_x_only, ImageTransform.ROT180),
    "vertical flip without pose update": ("transform_camera", _flip_without_pose_update, ImageTransform.FLIP_Y),
    "resize without K update": ("scale_intrinsics", _no_resize_update, ImageTransform.NONE),
}
