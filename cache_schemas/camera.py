"""The camera contract of docs/design.md, written once: every component calls these functions.

Conventions (docs/design.md, "The camera contract"):
- pixel (row i, column j) covers [j, j+1) x [i, i+1); its centre is (j + 0.5, i + 0.5), and K is
  expressed in these continuous coordinates, so a centred camera of width W has cx = W / 2;
- camera frame OpenCV (x right, y down, z forward); poses are camera-to-world 4x4 (`c2w`);
- K and c2w always describe the virtual pinhole camera of the image *as stored* (rule 3), so a
  mirrored image has det(R) = -1.

Images are arrays whose first two axes are (rows, columns): (H, W) or (H, W, C).
"""

from __future__ import annotations

import enum

import cv2
import numpy as np

# MuJoCo / OpenGL cameras look down -z with y up; OpenCV looks down +z with y down.
GL_TO_CV = np.diag([1.0, -1.0, -1.0, 1.0])
_FLIP_X_AXES = np.diag([-1.0, 1.0, 1.0, 1.0])
_FLIP_Y_AXES = np.diag([1.0, -1.0, 1.0, 1.0])


class ImageTransform(enum.Enum):
    """A transform from one image orientation to another, as a pair of flips.

    rot180 is both flips; composing two transforms XORs their flips, so the four values form a group.
    """

    NONE = "none"
    FLIP_X = "flip_x"  # left-right mirror: column j -> W - 1 - j
    FLIP_Y = "flip_y"  # top-bottom mirror: row i -> H - 1 - i
    ROT180 = "rot180"

    @property
    def flips(self) -> tuple[bool, bool]:
        return {
            ImageTransform.NONE: (False, False),
            ImageTransform.FLIP_X: (True, False),
            ImageTransform.FLIP_Y: (False, True),
            ImageTransform.ROT180: (True, True),
        }[self]

    @classmethod
    def from_flips(cls, flip_x: bool, flip_y: bool) -> ImageTransform:
        for t in cls:
            if t.flips == (flip_x, flip_y):
                return t
        raise AssertionError("unreachable")

    @classmethod
    def parse(cls, name: str) -> ImageTransform:
        try:
            return cls(name)
        except ValueError:
            names = ", ".join(t.value for t in cls)
            raise ValueError(f"unknown image transform {name!r}; expected one of {names}") from None

    def then(self, other: ImageTransform) -> ImageTransform:
        """The transform that applies `self` first and `other` second."""
        (ax, ay), (bx, by) = self.flips, other.flips
        return ImageTransform.from_flips(ax != bx, ay != by)

    def inverse(self) -> ImageTransform:
        return self  # every flip is its own inverse

    @property
    def handedness(self) -> int:
        """+1 when the stored camera is right-handed (det R = +1), -1 when it is mirrored."""
        fx, fy = self.flips
        return -1 if fx != fy else 1


def transform_image(image: np.ndarray, transform: ImageTransform) -> np.ndarray:
    """Apply `transform` to an (H, W[, C]) image; returns a contiguous copy."""
    flip_x, flip_y = transform.flips
    out = image
    if flip_y:
        out = out[::-1]
    if flip_x:
        out = out[:, ::-1]
    return np.ascontiguousarray(out)


def transform_camera(K: np.ndarray, c2w: np.ndarray, transform: ImageTransform, width: int, height: int) -> tuple[np.ndarray, np.ndarray]:
    """K and c2w of the image after `transform` (docs/design.md rule 3).

    A horizontal flip maps x -> W - x, so cx' = W - cx and the camera's x axis reverses:
    c2w' = c2w . diag(-1, 1, 1, 1). Likewise for a vertical flip with cy and the y axis.
    Works on single cameras (3x3, 4x4) and on stacks (..., 3, 3), (..., 4, 4).
    """
    K = np.array(K, dtype=np.float64, copy=True)
    c2w = np.array(c2w, dtype=np.float64, copy=True)
    flip_x, flip_y = transform.flips
    if flip_x:
        K[..., 0, 2] = width - K[..., 0, 2]
        c2w = c2w @ _FLIP_X_AXES
    if flip_y:
        K[..., 1, 2] = height - K[..., 1, 2]
        c2w = c2w @ _FLIP_Y_AXES
    return K, c2w


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """K after resizing the image by (sx, sy): fx, cx scale by sx and fy, cy by sy (pixel centres at
    +0.5 make this exact, with no half-pixel terms)."""
    K = np.array(K, dtype=np.float64, copy=True)
    K[..., 0, :] *= sx
    K[..., 1, :] *= sy
    return K


def resize_rgb(image: np.ndarray, size: int) -> np.ndarray:
    """Resize an (H, W, 3) uint8 image to (size, size); area filter when shrinking, bilinear when
    growing. Both filters are pixel-centre consistent with `scale_intrinsics`."""
    h, w = image.shape[:2]
    if (h, w) == (size, size):
        return np.ascontiguousarray(image)
    interp = cv2.INTER_AREA if size < min(h, w) else cv2.INTER_LINEAR
    return cv2.resize(image, (size, size), interpolation=interp)


def nearest_indices(src: int, dst: int) -> np.ndarray:
    """Source index whose pixel contains the centre of each destination pixel.

    Destination pixel k has centre (k + 0.5) * src / dst in source coordinates (rule 1); note that
    cv2.INTER_NEAREST uses floor(k * src / dst) instead, which shifts by up to half a source pixel.
    """
    return np.minimum(((np.arange(dst) + 0.5) * src / dst).astype(np.int64), src - 1)


def resize_nearest(image: np.ndarray, size: int) -> np.ndarray:
    """Nearest-neighbour resize to (size, size): a depth map must not average across depth edges,
    which would invent points on no surface."""
    h, w = image.shape[:2]
    if (h, w) == (size, size):
        return np.ascontiguousarray(image)
    return np.ascontiguousarray(image[nearest_indices(h, size)][:, nearest_indices(w, size)])


def gl_to_cv_pose(c2w_gl: np.ndarray) -> np.ndarray:
    """Camera-to-world of an OpenGL/MuJoCo camera (looks down -z, y up) in OpenCV axes."""
    return np.asarray(c2w_gl, dtype=np.float64) @ GL_TO_CV


def integer_centre_to_half(K: np.ndarray) -> np.ndarray:
    """K written with OpenCV's integer pixel centres, moved to the contract's +0.5 centres."""
    K = np.array(K, dtype=np.float64, copy=True)
    K[..., 0, 2] += 0.5
    K[..., 1, 2] += 0.5
    return K


def ray_map(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """(2, H, W) ray coordinates q(i, j) = ((j + 0.5 - cx) / fx, (i + 0.5 - cy) / fy) (rule 4).

    Assumes zero skew, which every source of this project has; `check_intrinsics` enforces it.
    """
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    qx = (np.arange(width, dtype=np.float64) + 0.5 - cx) / fx
    qy = (np.arange(height, dtype=np.float64) + 0.5 - cy) / fy
    return np.stack(np.broadcast_arrays(qx[None, :], qy[:, None])).astype(np.float32)


def project(K: np.ndarray, c2w: np.ndarray, points_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project (N, 3) world points: returns (N, 2) continuous pixel coordinates (x, y) and (N,) depth z."""
    w2c = np.linalg.inv(np.asarray(c2w, dtype=np.float64))
    pts = np.asarray(points_world, dtype=np.float64)
    cam = pts @ w2c[:3, :3].T + w2c[:3, 3]
    z = cam[:, 2]
    uvw = cam @ np.asarray(K, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, z


def backproject(K: np.ndarray, c2w: np.ndarray, depth: np.ndarray) -> np.ndarray:
    """World points (H, W, 3) of every pixel centre of a planar depth map (H, W)."""
    h, w = depth.shape
    q = ray_map(K, h, w).astype(np.float64)
    cam = np.stack([q[0] * depth, q[1] * depth, depth], axis=-1)
    c2w = np.asarray(c2w, dtype=np.float64)
    return cam @ c2w[:3, :3].T + c2w[:3, 3]


# A focal length outside [FOCAL_RANGE[0], FOCAL_RANGE[1]] times the image side is no lens (a field
# of view from about 180 to 0.6 degrees): a unit or typo error, and rays of inf or 0 downstream.
FOCAL_RANGE = (0.01, 100.0)


def check_intrinsics(K: np.ndarray, what: str, image_size: tuple[int, int] | None = None, first_row: int | None = None) -> None:
    """Raise ValueError unless K (one, or a stack) is a finite pinhole matrix with no skew and fx,
    fy > 0; given the image's (height, width), also focal lengths within FOCAL_RANGE of its sides
    and the principal point inside it. For a stack of frames from dataset row `first_row`, the
    message names the first bad row."""
    K = np.asarray(K)
    if K.shape[-2:] != (3, 3):
        raise ValueError(f"{what}: intrinsics must be 3x3, got shape {K.shape}")
    _refuse(~np.isfinite(K).all(axis=(-2, -1)), first_row, what, "intrinsics contain non-finite values")
    _refuse((K[..., 0, 0] <= 0) | (K[..., 1, 1] <= 0), first_row, what, "intrinsics must have fx > 0 and fy > 0 (singular or flipped K)")
    skewed = (K[..., 0, 1] != 0) | (K[..., 1, 0] != 0) | (K[..., 2, 0] != 0) | (K[..., 2, 1] != 0) | (K[..., 2, 2] != 1)
    _refuse(skewed, first_row, what, "intrinsics must be [[fx,0,cx],[0,fy,cy],[0,0,1]]")
    if image_size is None:
        return
    height, width = image_size
    lo, hi = FOCAL_RANGE
    fx, fy, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]
    _refuse(
        (fx < lo * width) | (fx > hi * width) | (fy < lo * height) | (fy > hi * height),
        first_row,
        what,
        f"focal lengths (fx {np.min(fx):.4g}, fy {np.min(fy):.4g}) are outside {lo:g}-{hi:g} times the {width}x{height} image's sides: "
        "not a camera (wrong units?)",
    )
    _refuse((cx < 0) | (cx > width) | (cy < 0) | (cy > height), first_row, what, f"principal point is outside the {width}x{height} image")


def check_pose(c2w: np.ndarray, what: str, tol: float = 1e-3, first_row: int | None = None) -> None:
    """Raise ValueError unless c2w (one, or a stack) is a finite proper rigid transform (det R =
    +1). Calibration always describes the upright pinhole camera; the mirrored pose of a flipped
    stored image is derived from it (transform_camera), never read."""
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.shape[-2:] != (4, 4):
        raise ValueError(f"{what}: pose must be 4x4, got shape {c2w.shape}")
    _refuse(~np.isfinite(c2w).all(axis=(-2, -1)), first_row, what, "pose contains non-finite values")
    R = c2w[..., :3, :3]
    orthonormal = np.abs(R @ np.swapaxes(R, -1, -2) - np.eye(3)).max(axis=(-2, -1)) <= tol
    _refuse(~orthonormal, first_row, what, "pose rotation is not orthonormal (not a rigid transform)")
    _refuse(np.linalg.det(R) < 0, first_row, what, "pose rotation has det -1 (a reflection, not a rotation: a flipped axis)")
    bottom = np.abs(c2w[..., 3, :] - np.array([0.0, 0.0, 0.0, 1.0])).max(axis=-1)
    _refuse(bottom > tol, first_row, what, "pose bottom row must be [0, 0, 0, 1]")


def _refuse(mask: np.ndarray, first_row: int | None, what: str, problem: str) -> None:
    """ValueError `what: problem` where `mask` has a bad entry, naming the first bad dataset row
    of a stack read from row `first_row`."""
    mask = np.asarray(mask)
    if not mask.any():
        return
    row = "" if mask.ndim == 0 or first_row is None else f" (dataset row {first_row + int(np.flatnonzero(mask.reshape(-1))[0])})"
    raise ValueError(f"{what}{row}: {problem}")
