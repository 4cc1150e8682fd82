"""The Depth Anything 3 teacher: stored-convention frames -> DA3 targets, all views of a frame at once.

Targets (cache_schemas.format.CHANNELS):
- ray_x, ray_y: from the frame's known K (cache_schemas.camera.ray_map), as the sim_depth teacher:
  DA3 predicts depth along the optical axis, not points, and the stored image's K is exact;
- log_z: the depth head's pre-activation (upstream's depth is its exp);
- conf_logit: the confidence head's pre-activation (upstream's depth_conf is exp(x) + 1), taken
  from the head itself, never recovered as log(conf - 1).

Every view of a frame goes into one network call (multi-view attention); with 3 or more views the
network reorders them around its chosen reference view, as upstream. Frames never share a call
on the CPU, so a frame's targets are the same bytes whatever frames share its batch.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from cache_schemas.camera import ray_map, scale_intrinsics
from cache_schemas.errors import TeacherError
from cache_schemas.format import CHANNELS, CONF_LOGIT, LOG_Z, RAY_X, RAY_Y
from teacher.weights import spread_init_

from ..base import TeacherBatch, TeacherInfo
from ..learned import INVALID_CONF_LOGIT, check_batch_size, compute_dtype, learned_info
from .camera import normalise_extrinsics
from .checkpoint import load_checkpoint
from .config import DEFAULT_RESOLUTION, DA3Config, check_resolution
from .model import DA3Net

# Bump when a change here would change the numbers a cache holds for the same checkpoint.
IMPLEMENTATION_VERSION = "1"
UPSTREAM = "ByteDance-Seed/Depth-Anything-3, pip depth-anything-3 0.1.1"


def network_size(height: int, width: int, resolution: int, patch: int = 14) -> tuple[int, int]:
    """The size the network runs at for an input of `height` x `width`: upstream's
    upper_bound_resize (the longer side to `resolution`, the aspect kept, each side then rounded to
    the nearest multiple of the patch size); a square input runs at resolution x resolution."""
    scale = resolution / max(height, width)

    def side(n: int) -> int:
        n = max(1, round(n * scale))
        down = n // patch * patch
        up = down + patch
        return max(patch, up if abs(up - n) <= abs(n - down) else down)

    return side(height), side(width)


def resize(x: Tensor, size: tuple[int, int]) -> Tensor:
    """Bilinear resize of (N, C, h, w) with align_corners=False: output pixel centres map to input
    pixel centres, (j + 0.5) * w / W - 0.5, the camera contract's pixel-centre rule and what
    scale_intrinsics assumes, so K scaled by the size ratio stays the resized image's K (a map
    linear in the continuous pixel coordinate stays exactly linear). No antialiasing: torch's
    antialiased filter shifts such a map by up to a tenth of a pixel. The cache's 224 frames are
    enlarged to the default 504; a resolution below the input size would alias the input a little,
    while the outputs, bilinear upsamplings of a coarser feature map, have little to alias."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=False)


class DA3Teacher:
    def __init__(
        self,
        net: DA3Net,
        *,
        checkpoint_sha256: str | None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype | None = None,
        batch_size: int = 32,
        resolution: int = DEFAULT_RESOLUTION,
        condition_on_cameras: bool = False,
        repo_id: str | None = None,
    ) -> None:
        """`dtype` is the autocast dtype of the backbone; None means bf16 on CUDA, fp32 elsewhere.
        Weights stay fp32; the camera encoder, heads and camera decoder always run in fp32.
        `batch_size` is view-images per network call on an accelerator (whole frames; at least one)."""
        self.device = torch.device(device)
        self.dtype = compute_dtype(self.device, dtype)
        self.batch_size = check_batch_size(batch_size)
        self.resolution = check_resolution(resolution)
        self.condition_on_cameras = bool(condition_on_cameras)
        self.net = net.to(self.device).eval().requires_grad_(False)
        self.info = self.describe(
            net.config, checkpoint_sha256, self.device, self.dtype, self.resolution, self.condition_on_cameras, repo_id
        )

    @staticmethod
    def describe(
        config: DA3Config,
        checkpoint_sha256: str | None,
        device: str | torch.device = "cpu",
        dtype: torch.dtype | None = None,
        resolution: int = DEFAULT_RESOLUTION,
        condition_on_cameras: bool = False,
        repo_id: str | None = None,
    ) -> TeacherInfo:
        """The info of a teacher built with these arguments, without building it (a Ray driver
        describes the teacher that its GPU workers load)."""
        config_attrs = {
            **config.as_dict(),
            "model_name": config.model_name,
            "resolution": check_resolution(resolution),
            "condition_on_cameras": bool(condition_on_cameras),
            "reference_view_strategy": "saddle_balanced",
            "rays": "known_K",
        }
        return learned_info(
            "da3",
            f"g3vla-da3 {IMPLEMENTATION_VERSION} ({UPSTREAM})",
            checkpoint_sha256,
            config_attrs,
            compute_dtype(device, dtype),
            config.licence,
            repo_id,
        )

    @classmethod
    def from_checkpoint(
        cls,
        folder: str | Path,
        device: str | torch.device = "cpu",
        dtype: torch.dtype | None = None,
        *,
        preset: str | None = None,
        resolution: int = DEFAULT_RESOLUTION,
        condition_on_cameras: bool = False,
        batch_size: int = 32,
        repo_id: str | None = None,
    ) -> DA3Teacher:
        """A released checkpoint folder (config.json, model.safetensors); `preset`, when given, must
        be the one config.json names. Raises CheckpointError when the checkpoint does not fit."""
        from .checkpoint import checkpoint_files, read_preset

        check_resolution(resolution)
        found = read_preset(checkpoint_files(folder)[0], preset)
        with torch.device("meta"):  # the checkpoint supplies every tensor; allocate nothing twice
            net = DA3Net(DA3Config.from_preset(found))
        report = load_checkpoint(net, folder, found)
        return cls(
            net, checkpoint_sha256=report.sha256, device=device, dtype=dtype, batch_size=batch_size, resolution=resolution,
            condition_on_cameras=condition_on_cameras, repo_id=repo_id,
        )  # fmt: skip

    @classmethod
    def random_init(
        cls,
        config: DA3Config,
        device: str | torch.device = "cpu",
        seed: int = 0,
        dtype: torch.dtype | None = None,
        *,
        resolution: int = DEFAULT_RESOLUTION,
        condition_on_cameras: bool = False,
        batch_size: int = 32,
    ) -> DA3Teacher:
        """Seeded random weights (teacher.weights.spread_init_, on the CPU, so they do not depend
        on the device), for tests and benchmarks; info.random_init says so."""
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            net = spread_init_(DA3Net(config), seed)
        return cls(
            net, checkpoint_sha256=None, device=device, dtype=dtype, batch_size=batch_size, resolution=resolution,
            condition_on_cameras=condition_on_cameras,
        )  # fmt: skip

    # -- running the network ------------------------------------------------------------------

    def predict_raw(self, images: Tensor, K: np.ndarray | Tensor | None = None, c2w: np.ndarray | Tensor | None = None) -> Tensor:
        """images (B, V, 3, H, W) float in [0, 1], the V views of each of B frames; K (B, V, 3, 3)
        intrinsics of the images (the camera contract: continuous pixel coordinates); c2w
        (B, V, 4, 4) camera-to-world, OpenCV axes (used, and needed, with camera conditioning).
        Returns (B, V, 4, H, W) float32 on the device, in CHANNELS order.

        The network runs at `resolution` (images resized, K scaled with scale_intrinsics) and its
        outputs are resized back to H x W, bilinear with align_corners=False: both resizes keep
        pixel centres registered, so the targets stay in the camera of the input image.

        Without K, the ray channels come from the intrinsics the network predicts (its camera
        decoder's field of view, principal point at the image centre), scaled back to H x W.
        """
        if images.ndim != 5 or images.shape[2] != 3:
            raise ValueError(f"expected images (B, V, 3, H, W), got {tuple(images.shape)}")
        B, V, _, H, W = images.shape
        size = network_size(H, W, self.resolution, self.net.config.patch_size)
        K_np = None if K is None else _as_numpy(K, (B, V, 3, 3), "K")
        net_K = None if K_np is None else scale_intrinsics(K_np, size[1] / W, size[0] / H)
        w2c = None
        if self.condition_on_cameras:
            if K_np is None or c2w is None:
                raise TeacherError("--da3-condition-on-cameras needs each view's K and camera-to-world pose (c2w)")
            w2c = _world_to_camera(_as_numpy(c2w, (B, V, 4, 4), "c2w"))
        x = images.to(self.device, torch.float32).flatten(0, 1)
        x = self.net.normalise(resize(x, size)).unflatten(0, (B, V))
        use_autocast = self.dtype != torch.float32
        with torch.inference_mode(), torch.autocast(self.device.type, self.dtype, enabled=use_autocast):
            out = self.net(
                x,
                w2c=None if w2c is None else normalise_extrinsics(torch.from_numpy(w2c).to(self.device, torch.float32)),
                intrinsics=None if w2c is None else torch.from_numpy(net_K).to(self.device, torch.float32),
                predict_intrinsics=K_np is None,
            )
            maps = torch.stack([out.log_depth, out.conf_logit], dim=2).float().flatten(0, 1)
            maps = resize(maps, (H, W)).unflatten(0, (B, V))
        if K_np is None:  # the network's own intrinsics, from its resolution to the input's
            K_np = scale_intrinsics(out.intrinsics.double().cpu().numpy(), W / size[1], H / size[0])
        result = torch.empty((B, V, len(CHANNELS), H, W), dtype=torch.float32, device=self.device)
        result[:, :, LOG_Z], result[:, :, CONF_LOGIT] = maps[:, :, 0], maps[:, :, 1]
        result[:, :, [RAY_X, RAY_Y]] = torch.from_numpy(_rays(K_np, H, W)).to(self.device)
        return result

    def predict(self, batch: TeacherBatch) -> np.ndarray:
        """(B, V, 4, H, W) float32 targets. Each frame's valid views are one network call (its
        invalid views are left out of it and get INVALID_CONF_LOGIT); on an accelerator, frames
        with the same valid views share a call up to `batch_size` view-images."""
        if batch.rgb.dtype != np.uint8 or batch.rgb.ndim != 5 or batch.rgb.shape[-1] != 3:
            raise ValueError(f"expected (B, V, H, W, 3) uint8 frames, got {batch.rgb.dtype} {batch.rgb.shape}")
        if self.condition_on_cameras and batch.c2w is None:
            raise TeacherError("--da3-condition-on-cameras needs the frames' camera poses, and this batch has none (TeacherBatch.c2w)")
        frames, views, height, width, _ = batch.rgb.shape
        out = np.zeros((frames, views, len(CHANNELS), height, width), dtype=np.float32)
        out[:, :, CONF_LOGIT] = INVALID_CONF_LOGIT
        valid = np.asarray(batch.valid, dtype=bool)
        groups: dict[tuple[int, ...], list[int]] = {}
        for b in range(frames):
            present = tuple(int(v) for v in np.flatnonzero(valid[b]))
            if present:
                groups.setdefault(present, []).append(b)
        for present, rows in groups.items():
            per_call = 1 if self.device.type == "cpu" else max(1, self.batch_size // len(present))
            for start in range(0, len(rows), per_call):
                idx = np.ix_(rows[start : start + per_call], present)
                images = torch.from_numpy(np.ascontiguousarray(batch.rgb[idx])).to(self.device)
                images = images.permute(0, 1, 4, 2, 3).float() / 255.0
                c2w = None if batch.c2w is None or not self.condition_on_cameras else batch.c2w[idx]
                out[idx] = self.predict_raw(images, K=batch.K[idx], c2w=c2w).cpu().numpy()
        return out


def _as_numpy(x: np.ndarray | Tensor, shape: tuple[int, ...], what: str) -> np.ndarray:
    array = x.detach().cpu().double().numpy() if isinstance(x, Tensor) else np.asarray(x, dtype=np.float64)
    if array.shape != shape:
        raise ValueError(f"expected {what} of shape {shape}, got {array.shape}")
    if not np.isfinite(array).all():
        raise TeacherError(f"{what} holds non-finite values")
    return array


def _world_to_camera(c2w: np.ndarray) -> np.ndarray:
    """OpenCV camera-to-world -> world-to-camera, the `extrinsics` upstream's forward takes (its
    camera encoder inverts them back; api.py's inference passes world-to-camera, OpenCV axes).
    A mirrored stored camera (det R < 0) has no quaternion, so the encoder cannot take it."""
    det = np.linalg.det(c2w[..., :3, :3])
    if (det <= 0).any():
        raise TeacherError(
            "--da3-condition-on-cameras needs proper rotations; a view's c2w is mirrored (det R < 0), e.g. a flipped stored image"
        )
    R, t = c2w[..., :3, :3], c2w[..., :3, 3:]
    w2c = np.zeros_like(c2w)
    w2c[..., :3, :3] = np.swapaxes(R, -1, -2)
    w2c[..., :3, 3:] = -np.swapaxes(R, -1, -2) @ t
    w2c[..., 3, 3] = 1.0
    return w2c


def _rays(K: np.ndarray, height: int, width: int) -> np.ndarray:
    """(B, V, 2, H, W) ray_map of each view's K; intrinsics rarely change between views."""
    B, V = K.shape[:2]
    out = np.empty((B, V, 2, height, width), dtype=np.float32)
    cache: dict[bytes, np.ndarray] = {}
    for b in range(B):
        for v in range(V):
            key = K[b, v].tobytes()
            if key not in cache:
                cache[key] = ray_map(K[b, v], height, width)
            out[b, v] = cache[key]
    return out
