"""An analytic test scene: a checkered ground plane and a sphere, seen by two off-centre pinhole
cameras, rendered by ray casting. Depth is exact, so camera-convention errors cannot hide in noise,
and the principal points are off-centre so that a missing cx/cy update on a flip shows.

Also writes the scene as a LeRobot v3 dataset in the recorder's feature layout (with LeRobot's own
writer), with frames stored under any of the four image transforms.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cache_schemas.camera import ImageTransform, transform_image

# Spheres (centre, radius) placed asymmetrically, a ground plane and a wall: no mirror symmetry that
# could hide a flipped axis (a bare ground plane maps onto itself under a mirror about a vertical
# plane through the camera).
SPHERES = [
    (np.array([0.0, 0.05, 0.12]), 0.12),
    (np.array([-0.15, 0.35, 0.2]), 0.2),
    (np.array([0.25, -0.3, 0.07]), 0.07),
]
SPHERE_CENTRE = SPHERES[0][0]
PLANES = [  # (unit normal n, offset c): points with n . X = c, facing along n
    (np.array([0.0, 0.0, 1.0]), 0.0),  # ground
    (np.array([1.0, 0.0, 0.0]), -0.5),  # wall at x = -0.5
]


@dataclass(frozen=True)
class PinholeCamera:
    name: str
    K: np.ndarray  # (3, 3), +0.5 pixel-centre convention
    c2w: np.ndarray  # (4, 4), OpenCV axes
    size: int


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """OpenCV camera-to-world looking from `eye` at `target`: z forward, x right, y down."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c2w = np.eye(4)
    c2w[:3, :3] = np.stack([x, y, z], axis=1)
    c2w[:3, 3] = eye
    return c2w


def default_cameras(size: int = 128, t: float = 0.0) -> list[PinholeCamera]:
    """Two cameras; `t` moves them a little so frames differ."""
    K_a = np.array([[0.85 * size, 0, 0.55 * size], [0, 0.87 * size, 0.43 * size], [0, 0, 1]])
    K_b = np.array([[0.75 * size, 0, 0.42 * size], [0, 0.75 * size, 0.58 * size], [0, 0, 1]])
    eye_a = np.array([0.9, 0.1 + 0.05 * t, 0.6])
    eye_b = np.array([0.1 * t, -0.8, 0.55])
    return [
        PinholeCamera("front", K_a, look_at(eye_a, np.array([0.0, 0.0, 0.1])), size),
        PinholeCamera("side", K_b, look_at(eye_b, np.array([0.05, 0.0, 0.05])), size),
    ]


def render(cam: PinholeCamera) -> tuple[np.ndarray, np.ndarray]:
    """(H, W, 3) uint8 image and (H, W) planar depth of the upright pinhole view."""
    n = cam.size
    j, i = np.meshgrid(np.arange(n) + 0.5, np.arange(n) + 0.5)
    q = np.stack([(j - cam.K[0, 2]) / cam.K[0, 0], (i - cam.K[1, 2]) / cam.K[1, 1], np.ones_like(j)], -1)
    R, o = cam.c2w[:3, :3], cam.c2w[:3, 3]
    d = q @ R.T  # world direction per unit of planar depth, so the hit parameter *is* the depth z
    depth = np.full(d.shape[:2], np.inf)
    colour = np.zeros((n, n, 3))
    for k, (normal, offset) in enumerate(PLANES):
        denom = d @ normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(denom < 0, (offset - o @ normal) / denom, np.inf)
        t = np.where(t > 0, t, np.inf)
        hit = o + d * np.where(np.isfinite(t), t, 0)[..., None]
        checker = (np.floor(hit[..., 0] / 0.1) + np.floor(hit[..., 1] / 0.1) + np.floor(hit[..., 2] / 0.1)) % 2
        grey = 40 + 170 * checker if k == 0 else 90 + 60 * checker
        closer = t < depth
        depth = np.where(closer, t, depth)
        colour[closer] = np.stack([grey, grey, grey + 20 * k], -1)[closer]
    for k, (centre, radius) in enumerate(SPHERES):
        oc = o - centre
        a, b, c = (d * d).sum(-1), 2 * (d @ oc), oc @ oc - radius**2
        disc = b * b - 4 * a * c
        t = np.where(disc >= 0, (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a), np.inf)
        t = np.where(t > 0, t, np.inf)
        closer = t < depth
        hit = o + d * np.where(np.isfinite(t), t, 0)[..., None]
        shade = np.clip(((hit - centre) / radius) @ np.array([0.3, -0.4, 0.86]), 0.1, 1.0)
        # The first sphere alone is red and unshaded: the projection test finds its silhouette by colour.
        base = (220, 60, 40) if k == 0 else (40, 90 + 60 * k, 200)
        shade = np.ones_like(shade) if k == 0 else shade
        depth = np.where(closer, t, depth)
        colour[closer] = np.stack([base[0] * shade, base[1] * shade, base[2] * shade], -1)[closer]
    rgb = colour
    depth = np.where(np.isfinite(depth), depth, np.nan).astype(np.float32)
    return rgb.astype(np.uint8), depth


def write_lerobot_dataset(
    root: Path,
    stored: ImageTransform,
    episodes: int = 2,
    frames: int = 6,
    size: int = 128,
    fps: int = 10,
    depth_edit: Callable[[np.ndarray], np.ndarray] | None = None,
) -> None:
    """The scene as a LeRobot v3 dataset in the recorder's layout, frames stored under `stored`;
    `depth_edit` changes each rendered pinhole depth map (metres, NaN = no hit) before it is stored."""
    from lerobot.datasets import LeRobotDataset

    names = [c.name for c in default_cameras(size)]
    features = {
        "observation.state": {"dtype": "float32", "shape": (8,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": None},
    }
    for name in names:
        features[f"observation.images.{name}"] = {"dtype": "video", "shape": (size, size, 3), "names": ["height", "width", "channels"]}
        features[f"observation.depth.{name}"] = {
            "dtype": "video",
            "shape": (size, size, 1),
            "names": ["height", "width", "channels"],
            "info": {"is_depth_map": True},
        }
        features[f"observation.calib.{name}.intrinsics"] = {"dtype": "float32", "shape": (9,), "names": None}
        features[f"observation.calib.{name}.extrinsics"] = {"dtype": "float32", "shape": (16,), "names": None}
    ds = LeRobotDataset.create("g3vla/synthetic", fps=fps, features=features, root=root, use_videos=True)
    for ep in range(episodes):
        for f in range(frames):
            frame: dict = {
                "task": "look at the sphere",
                "observation.state": np.zeros(8, np.float32),
                "action": np.full(7, f / frames, np.float32),
            }
            for cam in default_cameras(size, t=ep + f / frames):
                rgb, depth = render(cam)
                depth = depth if depth_edit is None else depth_edit(depth)
                frame[f"observation.images.{cam.name}"] = transform_image(rgb, stored)
                frame[f"observation.depth.{cam.name}"] = np.nan_to_num(transform_image(depth, stored), nan=0.0)[..., None]
                frame[f"observation.calib.{cam.name}.intrinsics"] = cam.K.astype(np.float32).reshape(9)
                frame[f"observation.calib.{cam.name}.extrinsics"] = cam.c2w.astype(np.float32).reshape(16)
            ds.add_frame(frame)
        ds.save_episode()
    ds.finalize()


def profile_json(stored: ImageTransform, size: int = 128) -> dict:
    """A --profile file for the dataset above (the recorder layout, but stored under `stored`)."""
    return {
        "name": f"synthetic_{stored.value}",
        "cameras": [
            {
                "name": c.name,
                "rgb_key": f"observation.images.{c.name}",
                "depth_key": f"observation.depth.{c.name}",
                "intrinsics_key": f"observation.calib.{c.name}.intrinsics",
                "extrinsics_key": f"observation.calib.{c.name}.extrinsics",
                "stored_from_pinhole": stored.value,
            }
            for c in default_cameras(size)
        ],
    }
