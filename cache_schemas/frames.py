"""Turn one camera's stored dataset frame into the cache's frame (docs/design.md rule 3).

Shared by the pipeline's convert step and by the trainer when it decodes frames itself, so the two
can never drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cache_schemas.camera import (
    ImageTransform,
    resize_nearest,
    resize_rgb,
    scale_intrinsics,
    transform_camera,
    transform_image,
)
from cache_schemas.format import RESOLUTION


@dataclass(frozen=True)
class StoredView:
    """One camera's frame in the cache's convention."""

    rgb: np.ndarray  # (size, size, 3) uint8
    depth: np.ndarray | None  # (size, size) float32 metres, or None
    K: np.ndarray  # (3, 3) float64, of the stored image
    c2w: np.ndarray  # (4, 4) float64, of the stored image


def convert_view(
    rgb: np.ndarray,
    depth: np.ndarray | None,
    K_pinhole: np.ndarray,
    c2w_pinhole: np.ndarray,
    stored_from_pinhole: ImageTransform,
    output_transform: ImageTransform = ImageTransform.NONE,
    size: int = RESOLUTION,
) -> StoredView:
    """Convert a frame as the dataset stores it into the cache's frame.

    `K_pinhole` and `c2w_pinhole` describe the physical (upright pinhole) camera; the dataset stores
    its images transformed by `stored_from_pinhole`. The cache image is the dataset's image, further
    transformed by `output_transform` (to match the convention of an existing policy), resized to
    `size`; K and c2w are updated to describe exactly that image. Flips and resizes commute (both
    are centred on the pixel grid), so the order below is a choice, not a constraint.
    """
    h, w = rgb.shape[:2]
    if depth is not None and depth.shape[:2] != (h, w):
        raise ValueError(f"depth is {depth.shape[:2]} but rgb is {(h, w)}")
    K, c2w = transform_camera(K_pinhole, c2w_pinhole, stored_from_pinhole.then(output_transform), w, h)
    K = scale_intrinsics(K, size / w, size / h)
    out_rgb = convert_image(rgb, output_transform, size)
    out_depth = None
    if depth is not None:
        out_depth = resize_nearest(transform_image(depth, output_transform), size).astype(np.float32)
    return StoredView(rgb=out_rgb, depth=out_depth, K=K, c2w=c2w)


def convert_image(rgb: np.ndarray, output_transform: ImageTransform = ImageTransform.NONE, size: int = RESOLUTION) -> np.ndarray:
    """The image half of `convert_view`: the dataset's frame, transformed and resized to the cache's
    (for a reader that takes K and c2w from the cache)."""
    return resize_rgb(transform_image(rgb, output_transform), size)
